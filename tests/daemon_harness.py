"""Helpers for tests that start the real daemon processes on 127.0.0.1."""

from __future__ import annotations

import asyncio
import copy
import csv
from pathlib import Path

from ris_core.config import DEFAULTS, validate_config
from ris_testbed.procs import DaemonSet, run_config
from ris_testbed.status import query_status


def small_config(**sections) -> dict:
    cfg = copy.deepcopy(DEFAULTS)
    cfg["scan"].update(points=[3, 4], step_m=0.15)
    cfg["experiment"]["thresholds_dbm"] = [-50.0]
    cfg["network"]["peer_timeout_s"] = 20.0
    for name, values in sections.items():
        cfg[name].update(values)
    return validate_config(cfg, "<test>")


def rows(path, strategy=None):
    with open(path, newline="") as f:
        out = list(csv.DictReader(f))
    return [r for r in out if strategy is None or r["strategy"] == strategy]


_LOADED: dict = {}


def loaded_config(config_path) -> dict:
    """``load_config(config_path)``, parsed once per content of the file: the tests poll status
    every few tens of milliseconds while they wait on a condition, and parsing and validating a
    config costs about 17 ms of CPU each time, more than the status query itself. A test that
    rewrites the file (new ports) gets the new content's config. Not to be modified."""
    from ris_core.config import load_config

    text = Path(config_path).read_bytes()
    key = (str(config_path), text)
    if key not in _LOADED:
        if len(_LOADED) > 64:
            _LOADED.clear()
        _LOADED[key] = load_config(config_path)
    return _LOADED[key]


def status(config_path, names=("emulator", "controller", "ue_agent"), peers=()):
    """Each named daemon's status reply (None: no answer); ``peers`` re-addresses a name, e.g.
    ``{"ue_agent": a UE's port}`` for one ue-agent of several."""
    return asyncio.run(query_status(loaded_config(config_path), names, timeout_s=2.0, peers=peers))


def start_all(tmp_path, cfg, *ue_args, threshold=-50.0):
    path = run_config(cfg, tmp_path / "run.yaml")
    d = DaemonSet(path, tmp_path / "logs")
    d.start("emulator")
    d.start("controller")
    d.start("ue_agent", "--threshold-dbm", str(threshold), "--out", str(tmp_path / "out"), *ue_args)
    return path, d


class Ran:
    """What a command run in this process left, as ``subprocess.run``'s result would show it."""

    def __init__(self, returncode: int, stdout: str, stderr: str) -> None:
        self.returncode, self.stdout, self.stderr = returncode, stdout, stderr


def run_main(main, argv: list[str], capsys) -> Ran:
    """``main(argv)`` in this process instead of ``python -m ...`` in a child: its exit status
    (argparse's SystemExit too), stdout and stderr. For commands that end before any signal or
    process matters (refusals, one-line errors, a status query): a Python start-up costs seconds
    on a loaded machine, and a traceback here fails the test as surely as one on a child's stderr."""
    capsys.readouterr()
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    out, err = capsys.readouterr()
    return Ran(int(code or 0), out, err)
