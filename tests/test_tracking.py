"""Tracking a UE at walking and AGV speed (issue 29): the UE's options, predict, the outage causes
and the sweep's table."""

from __future__ import annotations

import copy
import re
from pathlib import Path

import numpy as np
import pytest

from ris_core.config import DEFAULTS, validate_config
from ris_core.model.mobility import Trajectory, timeline_metrics
from ris_core.model.outage_causes import outage_causes, per_adaptation
from ris_core.node import loop
from ue_agent.mobile import MovingUeCore

ROOT = Path(__file__).resolve().parent.parent
TRAJ = Trajectory.along([[0.5, 0.0, 0.0], [0.5, 1.0, 0.0]], 0.5)  # 2 s


def test_sequential_test_decides_on_one_reading_when_clear_and_reads_the_rest_when_close():
    core = MovingUeCore(TRAJ, -60.0, 5, 0.01, sequential_readings=1, sequential_margin_db=0.5)
    assert core.start() == [loop.TakeMeasurement(0, 0, 1)]  # the first look: one reading
    # -50 dBm is 10 dB above the trigger level: decided, back on the hold grid with one reading
    out = core.handle(loop.PowerMeasured(0, 0, (-50.0,), -50.0, 0.0))
    assert out[0].phase == "hold" and out[1] == loop.TakeMeasurement(1, 0, 1)
    # -60.2 dBm is within 0.5 dB of P_TS: the other four readings of the same tick, then a decision
    out = core.handle(loop.PowerMeasured(1, 0, (-60.2,), -60.2, 0.01))
    assert out == [loop.TakeMeasurement(1, 1, 4)]
    out = core.handle(loop.PowerMeasured(1, 1, (-59.0, -59.0, -59.0, -59.0), -59.0, 0.015))
    # the mean of all five (linear) is above P_TS: no trigger
    assert out[0].phase == "hold" and out[0].measured_dbm > -60.0 and out[1] == loop.TakeMeasurement(2, 0, 1)
    # the paper's UE (off): every measurement is the whole of repeats
    paper = MovingUeCore(TRAJ, -60.0, 5, 0.01)
    assert paper.start() == [loop.TakeMeasurement(0, 0, 5)]
    assert paper.handle(loop.PowerMeasured(0, 0, (-60.2,) * 5, -60.2, 0.0))[1] == loop.RequestAdaptation(1)


def test_the_lookahead_triggers_above_the_level_when_the_power_falls_fast():
    ahead = MovingUeCore(TRAJ, -60.0, 1, 0.01, trigger_lookahead_s=0.05)
    plain = MovingUeCore(TRAJ, -60.0, 1, 0.01)
    for core in (ahead, plain):
        core.start()
        assert core.handle(loop.PowerMeasured(0, 0, (-50.0,), -50.0, 0.0))[1] == loop.TakeMeasurement(1, 0, 1)
    # 4 dB in 10 ms: 400 dB/s, below -60 dBm within 50 ms although still 6 dB above it
    assert ahead.handle(loop.PowerMeasured(1, 0, (-54.0,), -54.0, 0.01))[1] == loop.RequestAdaptation(1)
    assert plain.handle(loop.PowerMeasured(1, 0, (-54.0,), -54.0, 0.01))[1] == loop.TakeMeasurement(2, 0, 1)


def test_outage_causes_add_up_to_the_outage():
    # hold above, hold below (before the trigger), a losing trial below, a winning trial below,
    # the adaptation's final measurement below, a winning trial above, final above
    arrays = {"t_s": np.arange(7.0), "power_dbm": np.array([-50, -65, -70, -62, -61, -55, -55.0]),
              "measured_dbm": np.full(7, np.nan),
              "phase": np.array(["hold", "hold", "trial", "trial", "hold", "trial", "hold"]),
              "trial": np.array([0, 0, 1, 2, 0, 1, 0.0]), "worse": np.array([True, False, False]), "end_s": 7.0}
    c = outage_causes(arrays, -60.0)
    assert c["before_trigger"] == pytest.approx(1 / 7)
    assert c["worse_candidate"] == pytest.approx(1 / 7)
    assert c["until_link_back"] == pytest.approx(2 / 7)
    assert c["outage"] == pytest.approx(timeline_metrics(arrays["t_s"], arrays["power_dbm"], -60.0, end_s=7.0)["outage"])
    per = per_adaptation(arrays, -60.0)
    assert [p["trials"] for p in per] == [2, 1]
    assert per[0]["before_trigger"] == 1.0 and per[0]["until_link_back"] == 2.0 and per[1]["until_link_back"] == 0.0
    with pytest.raises(ValueError, match="trial bits"):
        outage_causes({**arrays, "worse": np.array([True])}, -60.0)


def _predict(lead=4):
    from ris_controller.algorithms import AlgorithmContext, create_algorithm
    from ris_core.model.signal_model import layout_from_config

    cfg = copy.deepcopy(DEFAULTS)
    cfg["controller"]["predict"]["lead_codewords"] = lead
    cfg = validate_config(cfg, "<test>")
    layout = layout_from_config(cfg)
    return create_algorithm("predict", AlgorithmContext(layout, 2, np.random.default_rng(0), cfg), cfg["controller"])


def test_predict_tries_the_codeword_ahead_in_the_kept_sequence_direction_first():
    alg = _predict(lead=4)
    r, a, e = alg.default_center
    alg.center = (r, a, e)
    alg.direction = {1: -1, 2: 1}  # the kept codewords have been moving to lower azimuth
    kept = alg.codebook.states[(r, a, e)].copy()
    alg.begin(kept)
    alg.propose(kept, 1)
    assert alg.last_index == (r, a - 4, e)
    alg.observe(False)  # it won: the centre moved and the direction stays
    assert alg.center == (r, a - 4, e) and alg.direction[1] == -1
    kept = alg.codebook.states[alg.center].copy()
    alg.begin(kept)
    alg.propose(kept, 1)
    assert alg.last_index == (r, a - 8, e)
    alg.observe(True)  # lost: the next candidate is the same distance behind
    alg.propose(kept, 2)
    assert alg.last_index == (r, a, e)
    # then twice as far ahead and behind, then range; never elevation (a path in one plane)
    tried = []
    for trial in range(3, 7):
        alg.observe(True)
        alg.propose(kept, trial)
        tried.append(alg.last_index)
    assert tried == [(r, a - 12, e), (r, a + 4, e), (r + 1, a - 4, e), (r - 1, a - 4, e)]


# --- the sweep's table (README) -----------------------------------------------------------------------


ROWS = ROOT / "docs" / "data" / "tracking_sweep_rows.csv"


def _readme_rows() -> dict[tuple, str]:
    """The README's tracking table: (scenario, timings, options, algorithm) -> trackable speed cell."""
    text = (ROOT / "README.md").read_text()
    out = {}
    for line in text.splitlines():
        m = re.match(r"\| (default|oblique) \| (lab|fast) \| ([a-z-]+) \| ([a-z_0-9]+) \|(.*)\| ([^|]+) \|$", line)
        if m:
            out[m.group(1, 2, 3, 4)] = m.group(6).strip()
    return out


def test_no_swept_outage_is_below_the_oracles_and_the_trackable_speeds_come_from_the_rows():
    from ris_testbed.tracking_sweep import mean_outages, read_rows, table, trackable

    rows = read_rows(ROWS)
    assert rows, "the sweep's rows are committed with the README table"
    oracle = {(r["scenario"], float(r["speed_m_s"])): float(r["outage"]) for r in rows if r["algorithm"] == "oracle"}
    for r in rows:
        assert float(r["outage"]) >= oracle[(r["scenario"], float(r["speed_m_s"]))], r
        causes = sum(float(r[k]) for k in ("before_trigger", "worse_candidate", "until_link_back"))
        assert causes == pytest.approx(float(r["outage"]), abs=3e-6), r  # the causes add up to the outage
    means = mean_outages(rows)
    speeds = sorted({float(r["speed_m_s"]) for r in rows})
    shown = _readme_rows()
    assert len(shown) == len(means)  # every swept row is in the README
    expected = {}
    for line in table(means, speeds).splitlines()[2:]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        expected[tuple(cells[:4])] = cells[-1]
    assert shown == expected
    # and the cell is the highest speed up to which every mean outage is <= 5 %
    for key, v in trackable(means).items():
        by_speed = means[key]
        if v is not None:
            assert all(by_speed[s]["outage"] <= 0.05 for s in by_speed if s <= v)
        higher = [s for s in sorted(by_speed) if v is None or s > v]
        assert not higher or by_speed[higher[0]]["outage"] > 0.05


def test_one_swept_scan_is_not_below_the_oracle():
    from ris_testbed.tracking_sweep import oracle_row, scan_row

    row = scan_row("oblique", "lab", "tracker", "predict", 1, 3.0)
    assert row["outage"] >= oracle_row("oblique", 3.0)["outage"]
    assert row["trials"] > 0 and row["adaptations"] > 0


def test_the_daemons_run_the_tracker_as_simulate_does(tmp_path):
    """deploy/mobility-tracking.yaml's UE options and predict, over UDP on the emulated clock: the
    agent's timeline is simulate's row for row (the sequential test's extra readings included)."""
    from daemon_harness import rows, start_all
    from ris_core.config import load_config
    from ris_testbed.simulate import run_simulation

    cfg = copy.deepcopy(DEFAULTS)
    cfg["scan"].update(points=[2, 7], step_m=0.05, origin_m=[0.6, 0.2, 0.0], mode="continuous", speed_m_s=1.0,
                       trigger_margin_db=3.0, trigger_lookahead_s=0.05, sequential_readings=1,
                       sequential_margin_db=0.5)
    cfg["experiment"].update(thresholds_dbm=[-50.0], algorithms=["predict"])
    cfg["controller"].update(algorithm="predict", early_stop=True, max_trials=10)
    cfg["controller"]["predict"]["lead_codewords"] = 4
    cfg["network"].update(peer_timeout_s=20.0, require_auth=False, key_file=None)
    cfg = validate_config(cfg, "<test>")
    path, d = start_all(tmp_path, cfg, threshold=-50.0)
    with d:
        assert d.wait("ue_agent", 120) == 0
    run_simulation(load_config(path), tmp_path / "sim", plots=False, workers=1)
    agent_rows = rows(tmp_path / "out" / "timeline.csv")
    sim_rows = [r for r in rows(tmp_path / "sim" / "timeline.csv") if r["strategy"] == "predict"]
    assert agent_rows == sim_rows
    assert sum(r["phase"] == "trial" for r in agent_rows) > 10
