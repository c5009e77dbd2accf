"""A run has an identity the controller knows (StartRun), and a tool is not a peer.

Before protocol v2 the controller carried its configuration from one UE run to the next, so a
second -60 dBm scan against the same running daemons differed from the first in 1,010 lines, and
every ``status`` call logged ``peer_restarted ... peer=TOOL`` on all three consoles.
"""

from __future__ import annotations

import json

from ris_core.records.rundir import run_hash, run_id

from test_reliability_support import DaemonSet, fast_config, rows, run_config, status


def test_the_same_run_twice_against_the_same_daemons_gives_the_same_rows(tmp_path):
    cfg = fast_config(points=(3, 4), max_trials=12)
    path = run_config(cfg, tmp_path / "run.yaml")
    with DaemonSet(path, tmp_path / "logs") as d:
        d.start("emulator")
        d.start("controller")
        for name in ("first", "second"):
            d.start("ue_agent", "--threshold-dbm", "-50", "--out", str(tmp_path / name))
            assert d.wait("ue_agent", 60) == 0, d.tail("ue_agent")
        for _ in range(3):  # not the finished ue-agent: each call would wait out its timeout for it
            assert all(status(path, ("emulator", "controller")).get(n) is not None for n in ("emulator", "controller"))
        st = status(path, ("controller", "emulator"))
        d.stop()
    first, second = tmp_path / "first", tmp_path / "second"
    assert rows(first / "results.csv") == rows(second / "results.csv")
    assert rows(first / "trace.csv") == rows(second / "trace.csv")
    assert len(rows(first / "trace.csv")) > 12  # the scan adapted
    # the identity the controller started from is the run directory's hash
    manifest = json.loads((first / "run.json").read_text())
    assert st["controller"]["run_id"] == f"{run_id(manifest['run_hash']):016x}"
    assert manifest["run_hash"] == run_hash(cfg, -50.0, cfg["controller"]["algorithm"])
    # the kept configuration after the last position is recorded for a resume
    kept = json.loads((second / "kept.json").read_text())
    assert kept["after_position"] == 11 and len(kept["kept"]) == 127
    # the tool is no peer: its calls are no restarts, and nothing is logged for them
    logs = "".join((tmp_path / "logs" / f"{n}.log").read_text() for n in ("emulator", "controller"))
    assert "peer=TOOL" not in logs and '"peer": "TOOL"' not in logs
    # (the second UE is a new boot of the UE: that one is a restart, and says so)
    assert st["controller"]["counters"]["peer_restarts"] == 1
