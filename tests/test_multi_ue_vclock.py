"""Several UEs over UDP on the shared virtual clock (issue 30's bar): three ``ue-agent --ue ID``
processes, the controller and the emulator on the emulated clock write ``simulate``'s rows, row
for row, in both sharing modes (ris_core/node/vclock.py)."""

from __future__ import annotations

import csv

import pytest

from ris_testbed import procs
from ris_testbed.procs import DaemonSet
from ris_testbed.simulate_multi import MULTI_TIMELINE_COLUMNS, run_multi_simulation
from test_multi_ue_daemons import multi_config


def _rows(path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _daemon_rows(tmp_path, path, cfg) -> dict[str, list[dict]]:
    names = {u["id"]: f"ue_{u['id']}" for u in cfg["ues"]}
    for name in names.values():
        procs.DAEMONS.setdefault(name, "ue_agent.daemon")
    with DaemonSet(path, tmp_path / "logs") as d:
        d.start("emulator")
        d.start("controller")
        for ue, name in names.items():
            d.start(name, "--ue", ue, "--out", str(tmp_path / ue))
        codes = {ue: d.wait(name, 120) for ue, name in names.items()}
    logs = {ue: (tmp_path / "logs" / f"{name}.log").read_text() for ue, name in names.items()}
    assert codes == dict.fromkeys(names, 0), logs
    return {ue: _rows(tmp_path / ue / "timeline.csv") for ue in names}


@pytest.mark.parametrize("sharing", ["joint", "time_shared"])
def test_three_ue_agents_on_the_emulated_clock_write_simulates_rows(tmp_path, sharing):
    path, cfg = multi_config(tmp_path, sharing=sharing, clock="emulated", share=0.3)
    alg = cfg["controller"]["algorithm"]
    run_multi_simulation(cfg, tmp_path / "sim", algorithms=[alg])
    simulated = [r for r in _rows(tmp_path / "sim" / "timeline.csv") if r["strategy"] == alg]
    got = _daemon_rows(tmp_path, path, cfg)
    for ue, mine in got.items():
        theirs = [r for r in simulated if r["ue_id"] == ue]
        assert tuple(mine[0]) == MULTI_TIMELINE_COLUMNS
        assert len(theirs) > 10 and any(r["phase"] == "trial" for r in theirs)  # the UE adapted
        assert mine == theirs, (ue, next((a, b) for a, b in zip(mine, theirs) if a != b) if len(mine) == len(theirs)
                                else (len(mine), len(theirs)))
