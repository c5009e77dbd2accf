"""Simulations several test files only read, computed once per test session.

The paper's default scenario (1380 positions, Algorithm 1 at the four thresholds) costs seconds of
CPU per run; tests/test_simulate.py and tests/test_algorithms.py both read it. A session-scoped
fixture would still run it once per xdist worker that needs it (the suite runs `--dist
worksteal`, so the files land on any worker), so the run is kept on disk in the session's own
temporary directory, keyed by its configuration: the first worker to ask runs it under a lock,
the others wait on that lock (no CPU) and read the files. Each scan starts from its own seeded
state, so a scan's rows and summary entry do not depend on which other scans share its run.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

from ris_core.config import load_config
from ris_testbed.simulate import run_simulation


def paper_config() -> dict:
    """The paper's experiment on the default scenario: Algorithm 1 at every default threshold."""
    cfg = load_config(None)
    cfg["experiment"]["algorithms"] = ["algorithm1"]  # tests/test_algorithms.py compares the rest
    return cfg


def _session_root(tmp_path_factory) -> Path:
    base = tmp_path_factory.getbasetemp()
    # under xdist each worker's basetemp is <the run's basetemp>/popen-gwN: the parent is the run's
    root = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    root = root / "shared-runs"
    root.mkdir(exist_ok=True)
    return root


def cached_simulation(cfg: dict, tmp_path_factory) -> tuple[Path, dict]:
    """``run_simulation(cfg, DIR, plots=False)`` once per session: (DIR, its summary.json)."""
    key = hashlib.sha256(json.dumps(cfg, sort_keys=True, default=str).encode()).hexdigest()[:20]
    root = _session_root(tmp_path_factory)
    out, done = root / key / "run", root / key / "done"
    try:
        import fcntl
    except ImportError:  # no flock (Windows): this process's own copy
        out, done = tmp_path_factory.mktemp(key) / "run", None
        run_simulation(cfg, out, plots=False)
        return out, json.loads((out / "summary.json").read_text())
    with open(root / f"{key}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, or the process dies
        if not done.exists():
            if out.exists():  # a worker that died half-way: start again
                shutil.rmtree(out)
            run_simulation(cfg, out, plots=False)
            done.touch()
    return out, json.loads((out / "summary.json").read_text())


def paper_run(tmp_path_factory) -> tuple[Path, dict]:
    """The paper's default run (``paper_config``), shared by the whole session."""
    return cached_simulation(paper_config(), tmp_path_factory)
