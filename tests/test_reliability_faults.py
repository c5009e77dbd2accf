"""A scan through a lossy, duplicating, reordering, jittery network between all three daemons.

The reference is the in-process simulator for the same config (tests/test_daemons.py shows a clean
daemon run equals it row for row). Noise is keyed by (position, measurement) and a retransmitted
request is one transaction answered from the peer's reply cache, so faults may cost time but must
not change one row: no trial applied twice, no bit credited to another trial.
"""

from __future__ import annotations

from test_reliability_support import (
    CHAOS, NAMES, ChaosThread, DaemonSet, addresses, fast_config, reference_rows, rows, run_config, start_three,
    status,
)


def test_scan_under_loss_duplication_reordering_and_jitter_equals_the_lossless_run(tmp_path):
    cfg = fast_config(points=(2, 3), max_trials=10)
    path = run_config(cfg, tmp_path / "run.yaml")
    out = tmp_path / "out"
    with ChaosThread(addresses(path), CHAOS, seed=7) as chaos, DaemonSet(path, tmp_path / "logs") as d:
        start_three(d, out, -50.0, extra={n: chaos.args_for(n) for n in NAMES})
        assert d.wait("ue_agent", 90) == 0, d.tail("ue_agent")
        st = status(path, ("emulator", "controller"))
        links = chaos.counters()
        codes = d.stop()
    assert codes == {"emulator": 0, "controller": 0, "ue_agent": 0}

    # the faults really happened, on every link, and the endpoints had to work for it
    for name, c in links.items():
        assert c.dropped > 0, name
    assert sum(c.duplicated for c in links.values()) > 0
    assert sum(c.reordered for c in links.values()) > 0
    emu, ctl = st["emulator"], st["controller"]
    assert ctl["counters"]["retransmissions"] > 0 and emu["counters"]["duplicates"] > 0

    # row for row what a lossless run records
    want_results, want_trace = reference_rows(path, tmp_path / "sim")
    got_results, got_trace = rows(out / "results.csv"), rows(out / "trace.csv")
    assert got_results == want_results
    assert got_trace == want_trace
    assert any(r["worse"] == "1" for r in got_trace) and any(r["worse"] == "0" for r in got_trace)

    # every trial counted once: trials = kept + reverted = trace rows; nothing refused as stale
    assert ctl["trials"] == ctl["kept_flips"] + ctl["reverted"] == len(got_trace)
    assert ctl["stale_feedback"] == 0 and ctl["aborted"] == 0 and ctl["ue_timeouts"] == 0
    assert ctl["state"] == "idle"
    # every configuration the controller chose reached the RIS exactly once
    assert emu["applied"] == ctl["config_id"]
    # and the RIS ends with exactly what the controller kept
    assert emu["configuration"] == ctl["kept"]
