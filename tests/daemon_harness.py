"""Helpers for tests that start the real daemon processes on 127.0.0.1."""

from __future__ import annotations

import asyncio
import copy
import csv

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


def status(config_path, names=("emulator", "controller", "ue_agent")):
    from ris_core.config import load_config

    return asyncio.run(query_status(load_config(config_path), names, timeout_s=2.0))


def start_all(tmp_path, cfg, *ue_args, threshold=-50.0):
    path = run_config(cfg, tmp_path / "run.yaml")
    d = DaemonSet(path, tmp_path / "logs")
    d.start("emulator")
    d.start("controller")
    d.start("ue_agent", "--threshold-dbm", str(threshold), "--out", str(tmp_path / "out"), *ue_args)
    return path, d
