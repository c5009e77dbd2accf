"""One bytecode cache for the suite's hundreds of Python processes, warm from the first run.

The suite starts hundreds of Python processes (daemons, `ris-testbed` runs, Dask workers, its own
workers). With PYTHONDONTWRITEBYTECODE set (some shells, sandboxes and CI images set it), none of
them writes bytecode, so each compiles every module it imports again: about 0.1 s of CPU per
process, a third of a daemon's start. `share()` then has the processes the suite starts (its workers
too: conftest.py runs it before they are spawned) share a cache of their own, a private directory
outside the source tree (PYTHONPYCACHEPREFIX), so the tree still gets no __pycache__, as the
variable asked. Unset, Python's ordinary __pycache__ is left alone; a PYTHONPYCACHEPREFIX the user
chose is kept.

A prefix is where Python looks for *all* bytecode, the standard library's and site-packages' too,
so an empty one hides the bytecode the interpreter and `make install` compiled: on a fresh machine
every process compiled the same standard library and packages at once (the suite took 176 s there
against 135 s with the cache warm, 2 cores). `share()` therefore fills the prefix first with
links to that bytecode, the layout Python's docs give for a prefix (the source's absolute directory
under it, no __pycache__ level). A link is the same bytes Python would have written; it is checked
against its source's mtime and size on import like any other, and a module Python recompiles
replaces its link by rename, leaving the original alone. Where the prefix is on another file
system than that bytecode (a tmpfs /tmp), nothing is linked and the processes compile as before.
"""

from __future__ import annotations

import os
import stat
import sys
import sysconfig
import tempfile

# Parts of the standard library no test process imports: not worth a link each.
_STDLIB_SKIP = frozenset({"test", "idlelib", "site-packages", "dist-packages", "turtledemo", "ensurepip",
                          "lib2to3", "tkinter"})


def share() -> None:
    if not os.environ.get("PYTHONDONTWRITEBYTECODE") or "PYTHONPYCACHEPREFIX" in os.environ:
        return
    path = os.path.join(tempfile.gettempdir(), f"ris-testbed-pycache-{os.getuid()}")
    try:
        os.makedirs(path, mode=0o700, exist_ok=True)
        st = os.lstat(path)
    except OSError:
        return
    # bytecode others could write would be code they could run in our tests: only a directory of ours
    if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o077:
        return
    paths = sysconfig.get_paths()
    roots = {paths["stdlib"]: _STDLIB_SKIP, paths["purelib"]: frozenset(), paths["platlib"]: frozenset()}
    for root, skip in roots.items():
        _link_compiled(root, path, skip)
    os.environ["PYTHONPYCACHEPREFIX"] = path
    del os.environ["PYTHONDONTWRITEBYTECODE"]


def _link_compiled(root: str, prefix: str, skip: frozenset[str]) -> None:
    """Link each `D/__pycache__/M.<tag>.pyc` under root to `prefix/D/M.<tag>.pyc`, once per state of root.

    The stamp names root's mtime, which changes when a package is installed or removed there, so
    an install after the last run is linked on the next (a module left out compiles as before)."""
    root = os.path.abspath(root)
    try:
        mtime_ns = os.stat(root).st_mtime_ns
    except OSError:
        return
    stamp = os.path.join(prefix + root, f".linked-{mtime_ns}")
    if os.path.exists(stamp):
        return
    suffix = f".{sys.implementation.cache_tag}.pyc"
    for d, dirs, files in os.walk(root):
        if d == root:
            dirs[:] = [x for x in dirs if x not in skip]
        if os.path.basename(d) != "__pycache__":
            continue
        dirs.clear()
        target = prefix + os.path.dirname(d)
        made = False
        for name in files:
            if not name.endswith(suffix):  # another Python's, or an -O level's
                continue
            try:
                if not made:
                    os.makedirs(target, mode=0o700, exist_ok=True)
                    made = True
                os.link(os.path.join(d, name), os.path.join(target, name))
            except FileExistsError:
                pass
            except OSError:  # another file system than the prefix's (a tmpfs /tmp), a full disk:
                return  # the processes compile as before
    try:
        os.makedirs(os.path.dirname(stamp), mode=0o700, exist_ok=True)
        open(stamp, "x").close()
    except OSError:
        pass
