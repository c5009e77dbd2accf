"""Which code made a run: the git commit of the installed source tree, and whether it was dirty.

``run.json`` records ``git = {"commit": <sha>, "dirty": <bool>}`` at the run's start, so a figure
can be traced to the code that measured it. It is None when the package is not a git checkout
(installed from a wheel), or git is missing or too slow: a run never waits on it for more than
``TIMEOUT_S`` per call (two calls), and never fails because of it.
"""

from __future__ import annotations

import functools
import os
import subprocess
from pathlib import Path

__all__ = ["git_state", "source_root"]

TIMEOUT_S = 2.0


def source_root() -> Path:
    """The directory holding the ``ris_core`` package (the checkout's top for a source install)."""
    return Path(__file__).resolve().parent.parent


def _git(root: Path, *args: str) -> str | None:
    env = dict(os.environ, GIT_OPTIONAL_LOCKS="0")  # `status` must not take the index lock of a live checkout
    try:
        # no fsmonitor hook: asking which commit this is must not run a program the checkout names
        done = subprocess.run(["git", "-C", str(root), "-c", "core.fsmonitor=", *args], capture_output=True,
                              text=True, timeout=TIMEOUT_S,
                              env=env, stdin=subprocess.DEVNULL, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout if done.returncode == 0 else None


@functools.lru_cache(maxsize=4)
def git_state(root: Path | None = None) -> dict | None:
    """``{"commit", "dirty"}`` of the checkout at ``root`` (default: this package's), else None.

    The checkout must be the package's own: a wheel installed into a virtualenv that happens to
    sit inside some other repository is not that repository's commit. Dirty means a tracked file
    differs from the commit; untracked files (run directories, caches) do not count."""
    root = Path(root) if root is not None else source_root()
    where = _git(root, "rev-parse", "--show-toplevel", "HEAD")  # two lines: the top, the commit
    lines = where.splitlines() if where else []  # a path may hold spaces
    if len(lines) != 2 or Path(lines[0]).resolve() != root.resolve():
        return None
    status = _git(root, "status", "--porcelain", "--untracked-files=no")
    if status is None:
        return None
    return {"commit": lines[1], "dirty": bool(status.strip())}
