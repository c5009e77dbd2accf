"""The suite's private bytecode cache (tests/bytecode_cache.py): a process started with the prefix
imports a module from the link to the bytecode compiled beside its source, writing nothing."""

import os
import subprocess
import sys

import bytecode_cache


def _env(prefix=None) -> dict:
    """The environment without the suite's own bytecode settings; with ``prefix``, that one."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    if prefix is not None:
        env["PYTHONPYCACHEPREFIX"] = str(prefix)
    return env


def test_a_linked_module_is_imported_from_its_link_and_nothing_is_compiled(tmp_path):
    src, prefix = tmp_path / "site", tmp_path / "prefix"
    (src / "pkg").mkdir(parents=True)
    (src / "pkg" / "__init__.py").write_text("")
    (src / "pkg" / "mod.py").write_text("ANSWER = 42\n")
    (src / "skipped").mkdir()
    (src / "skipped" / "other.py").write_text("")
    subprocess.run([sys.executable, "-m", "compileall", "-q", str(src)], check=True,
                   env=_env())
    compiled = src / "pkg" / "__pycache__" / f"mod.{sys.implementation.cache_tag}.pyc"
    assert compiled.exists()
    prefix.mkdir(mode=0o700)

    bytecode_cache._link_compiled(str(src), str(prefix), frozenset({"skipped"}))

    link = prefix / str(src / "pkg").lstrip("/") / compiled.name
    assert os.stat(link).st_ino == os.stat(compiled).st_ino  # the same file, not a copy
    assert not list(prefix.rglob("other.*.pyc"))  # a directory skipped at the root is not linked
    run = subprocess.run([sys.executable, "-v", "-c", "import pkg.mod; print(pkg.mod.ANSWER)"], cwd=src,
                         env=_env(prefix), capture_output=True, text=True, check=True)
    assert run.stdout.strip() == "42"
    assert f"code object from '{link}'" in run.stderr  # Python's own lookup found the link
    assert f"wrote {link}" not in run.stderr
    assert os.stat(link).st_ino == os.stat(compiled).st_ino  # and did not replace it


def test_a_directory_is_linked_once_per_state_and_again_after_an_install(tmp_path):
    src, prefix = tmp_path / "site", tmp_path / "prefix"
    (src / "a").mkdir(parents=True)
    (src / "a" / "m.py").write_text("")
    subprocess.run([sys.executable, "-m", "compileall", "-q", str(src)], check=True,
                   env=_env())
    prefix.mkdir(mode=0o700)
    name = f"m.{sys.implementation.cache_tag}.pyc"
    link = prefix / str(src / "a").lstrip("/") / name
    bytecode_cache._link_compiled(str(src), str(prefix), frozenset())
    assert link.exists()
    link.unlink()
    bytecode_cache._link_compiled(str(src), str(prefix), frozenset())
    assert not link.exists()  # the stamp for this state of the directory: not walked again
    (src / "b").mkdir()  # an install adds a package: the directory's mtime changes
    os.utime(src, ns=(os.stat(src).st_atime_ns, os.stat(src).st_mtime_ns + 1_000_000_000))
    bytecode_cache._link_compiled(str(src), str(prefix), frozenset())
    assert link.exists()
