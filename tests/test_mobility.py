"""Continuous mobility (issue 18): the UE moves while the loop runs."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from channel_emulator.core import Clock, EmulatorCore, EmulatorTimings, Motion
from channel_emulator.sounder import EmulatedSounder
from daemon_harness import rows, start_all
from ris_core.config import DEFAULTS, validate_config
from ris_core.errors import ConfigError
from ris_core.model.mobility import Trajectory, resolve_timings, timeline_metrics, trackable_speed
from ris_core.records.rundir import run_hash
from ris_core.model.signal_model import SignalModel, layout_from_config
from ris_testbed.simulate import run_simulation


def mobile_config(**scan) -> dict:
    """A short continuous scan: one 30 cm row and back, P_TS high enough to trigger often."""
    cfg = copy.deepcopy(DEFAULTS)
    cfg["scan"].update(points=[2, 7], step_m=0.05, origin_m=[0.6, 0.2, 0.0], mode="continuous", speed_m_s=0.5)
    cfg["scan"].update(scan)
    cfg["experiment"].update(thresholds_dbm=[-50.0], algorithms=["algorithm1"])
    cfg["controller"]["max_trials"] = 10
    cfg["network"]["peer_timeout_s"] = 20.0
    return validate_config(cfg, "<test>")


# --- the trajectory and the time model ------------------------------------------------------------


def test_serpentine_trajectory_is_the_path_at_the_speed():
    cfg = mobile_config(speed_m_s=0.25)
    traj = Trajectory.from_config(cfg)
    # 2 rows of 30 cm and a 5 cm step between them
    assert traj.length_m == pytest.approx(0.65)
    assert traj.duration_s == pytest.approx(0.65 / 0.25)
    assert traj.position_at(0.0) == pytest.approx((0.6, 0.2, 0.0))
    assert traj.position_at(0.1) == pytest.approx((0.6, 0.225, 0.0))  # 2.5 cm along the first row
    assert traj.position_at(1.3) == pytest.approx((0.625, 0.5, 0.0))  # half-way along the x step
    assert traj.position_at(99.0) == pytest.approx((0.65, 0.2, 0.0))  # clamped at the end
    t = np.array([0.05, 0.7, 2.0])
    assert traj.positions_at(t) == pytest.approx(np.array([traj.position_at(v) for v in t]))


def test_trajectory_file_rules_and_bad_files_are_one_line(tmp_path):
    good = tmp_path / "path.csv"
    good.write_text("t_s,x_m,y_m,z_m\n1.0,0.5,0.0,0.0\n3.0,0.5,0.4,0.0\n")
    cfg = mobile_config(trajectory_file=str(good), speed_m_s=7.0)
    traj = Trajectory.from_config(cfg)
    assert traj.duration_s == 2.0 and traj.position_at(1.0) == pytest.approx((0.5, 0.2, 0.0))
    for text, what in (("t,x,y,z\n0,0,0,0\n1,0,0,0\n", "header"), ("t_s,x_m,y_m,z_m\n0,0,0,0\n0,1,0,0\n", "increase"),
                       ("t_s,x_m,y_m,z_m\n0,0,0,0\n1,nan,0,0\n", "finite"), ("t_s,x_m,y_m,z_m\n0,0,a,0\n", "line 2")):
        bad = tmp_path / "bad.csv"
        bad.write_text(text)
        with pytest.raises(ConfigError, match=what):
            Trajectory.from_file(bad)


def test_timing_defaults_follow_the_mode_and_keys_win():
    stop = validate_config({}, "<t>")
    assert resolve_timings(stop).switching_time_s == 0.0 and resolve_timings(stop).link_latency_s == 0.0
    moving = mobile_config()
    lab = resolve_timings(moving)
    assert lab.switching_time_s == pytest.approx(72 * 10 / 115200)  # the OpenSourceRIS frame and #OK
    assert lab.measurement_time_s > 0 and lab.link_latency_s > 0
    moving["emulator"]["timing_profile"] = "fast"
    assert resolve_timings(moving).switching_time_s < lab.switching_time_s / 100
    moving["emulator"]["link_latency_s"] = 0.0
    assert resolve_timings(moving).link_latency_s == 0.0


def test_stop_and_go_run_identity_ignores_mobility_keys():
    a = validate_config({}, "<t>")
    b = validate_config({"scan": {"speed_m_s": 3.0, "hold_period_s": 0.5}, "emulator": {"timing_profile": "fast"}}, "<t>")
    assert run_hash(a, -60.0, "algorithm1") == run_hash(b, -60.0, "algorithm1")
    c, d = mobile_config(), mobile_config(speed_m_s=0.3)
    assert run_hash(c, -60.0, "algorithm1") != run_hash(d, -60.0, "algorithm1")


def _emulator(cfg, clock=Clock.EMULATED):
    layout = layout_from_config(cfg)
    model = SignalModel.from_config(cfg, layout=layout)
    sounder = EmulatedSounder(model.noise_mw, 16, 2)
    timings = EmulatorTimings(0.006, 0.001, 0.0, 0.002)
    return model, EmulatorCore(model, sounder, timings, Motion(Trajectory.from_config(cfg), 0.01, clock))


def test_measurement_sees_the_channel_where_the_ue_is_at_its_instant():
    cfg = mobile_config()
    model, core = _emulator(cfg)
    states = np.zeros(model.m, dtype=np.uint8)
    core.apply(1, states, 0.0)
    first = core.measure(0, 0, 5, 123.0)  # the scan starts: scan time 0, wherever `now` is
    assert first.time_s == 0.0
    t0 = first.done_at - 0.005  # scan time 0 on the core's own clock (after the first switch)
    later = core.measure(37, 0, 5, 0.0)  # hold tick 37: not before 0.37 s
    assert later.time_s == pytest.approx(0.37)
    where = Trajectory.from_config(cfg).position_at(0.37)
    assert later.position_m == pytest.approx(where)
    truth = model.power_dbm(np.array([where]), states[None, :])[0, 0]
    assert later.truth_dbm == pytest.approx(truth, abs=1e-9)
    # the feedback link: a trial's Apply after a Measure waits one latency, its Measure one more
    shown = core.apply(2, states ^ 1, 0.0)
    assert shown.done_at == pytest.approx(later.done_at + 0.002 + 0.006)
    trial = core.measure(37, 1, 5, 0.0)
    assert trial.time_s == pytest.approx(shown.done_at + 0.002 - t0)
    # the end of an adaptation without a switch: a bit and the Finished, two latencies
    final = core.measure(37, 2, 5, 0.0)
    assert final.time_s == pytest.approx(trial.done_at + 0.004 - t0)


def test_wall_clock_starts_no_earlier_than_now():
    cfg = mobile_config()
    model, core = _emulator(cfg, Clock.WALL)
    core.apply(1, np.zeros(model.m, dtype=np.uint8), 100.0)
    first = core.measure(0, 0, 5, 100.5)
    assert first.time_s == 0.0 and first.done_at == pytest.approx(100.505)
    slow = core.measure(1, 0, 5, 100.9)  # the request came late: the UE moved on meanwhile
    assert slow.time_s == pytest.approx(0.4)


def test_timeline_metrics_outage_and_recovery():
    t = [0.0, 1.0, 2.0, 3.0, 4.0]
    p = [-50.0, -70.0, -70.0, -50.0, -70.0]
    m = timeline_metrics(t, p, -60.0, end_s=5.0)
    assert m["outage"] == pytest.approx(3 / 5)
    assert m["drops"] == 2 and m["unrecovered_drops"] == 1 and m["median_recover_s"] == pytest.approx(2.0)
    assert trackable_speed({0.1: 0.01, 0.2: 0.04, 0.5: 0.2, 1.0: 0.03}) == 0.2
    assert trackable_speed({0.1: 0.3}) is None


# --- the daemons over UDP ------------------------------------------------------------------------------


def _timeline(path, strategy=None):
    return [r for r in rows(path) if strategy is None or r["strategy"] == strategy]


def test_emulated_time_ue_agent_writes_the_simulated_timeline_row_for_row(tmp_path):
    cfg = mobile_config()
    cfg["network"]["require_auth"] = False
    cfg["network"]["key_file"] = None
    path, d = start_all(tmp_path, cfg, threshold=-50.0)
    with d:
        assert d.wait("ue_agent", 120) == 0
    from ris_core.config import load_config

    sim_cfg = load_config(path)
    run_simulation(sim_cfg, tmp_path / "sim", plots=False, workers=1)
    agent_rows = _timeline(tmp_path / "out" / "timeline.csv")
    sim_rows = _timeline(tmp_path / "sim" / "timeline.csv", "algorithm1")
    assert agent_rows == sim_rows
    assert sum(r["phase"] == "trial" for r in agent_rows) > 20  # the loop adapted while moving
    assert len({(r["x_m"], r["y_m"]) for r in agent_rows}) > 50  # and the UE moved
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    sim = json.loads((tmp_path / "sim" / "summary.json").read_text())
    assert summary["mobility"]["algorithms"]["algorithm1"] == sim["mobility"]["algorithms"]["algorithm1"]


def test_wall_clock_scan_completes_with_the_emulated_outage(tmp_path):
    # 45 cm at 0.1 m/s: 4.5 s of wall time, about 40 adaptations of 5 trials (emulated)
    cfg = mobile_config(speed_m_s=0.1, points=[2, 5])
    cfg["controller"]["max_trials"] = 5
    cfg["network"]["require_auth"] = False
    cfg["network"]["key_file"] = None
    emulated = run_simulation(copy.deepcopy(cfg), tmp_path / "sim", plots=False, workers=1)
    cfg["emulator"]["clock"] = "wall"
    path, d = start_all(tmp_path, cfg, threshold=-50.0)
    with d:
        assert d.wait("ue_agent", 120) == 0
    wall = json.loads((tmp_path / "out" / "summary.json").read_text())
    e = emulated["mobility"]["algorithms"]["algorithm1"]["-50"]["0.1"]
    w = wall["mobility"]["algorithms"]["algorithm1"]["-50"]["0.1"]
    assert e["adaptations"] >= 20 and w["adaptations"] >= 20
    assert abs(w["outage"] - e["outage"]) <= 0.05, (w["outage"], e["outage"])
    timeline = _timeline(tmp_path / "out" / "timeline.csv")
    t = [float(r["t_s"]) for r in timeline]
    assert t == sorted(t) and t[-1] >= 4.5  # the UE went the whole path, in time order


# --- the sweep ----------------------------------------------------------------------------------------

SPEEDS = [0.1, 0.3, 1.0]


def _sweep(seed: int, tmp_path, algorithms=("algorithm1", "track")) -> dict:
    cfg = mobile_config(points=[3, 8])
    cfg["experiment"].update(speeds_m_s=SPEEDS, algorithms=list(algorithms), thresholds_dbm=[-55.0])
    cfg["controller"]["max_trials"] = 20
    cfg["controller"]["seed"] = seed
    cfg["sounder"]["seed"] = 100 + seed
    return run_simulation(cfg, tmp_path / f"seed{seed}", plots=False, workers=1)["mobility"]


def test_no_algorithm_beats_the_oracle_and_outage_does_not_fall_with_speed(tmp_path):
    blocks = [_sweep(seed, tmp_path) for seed in range(4)]
    for block in blocks:
        oracle = block["baselines"]["oracle"]["-55"]
        for alg, per in block["algorithms"].items():
            for v, e in per["-55"].items():
                assert e["outage"] >= oracle[v]["outage"], (alg, v)
                assert e["samples"] > 0 and e["duration_s"] > 0
    for alg in blocks[0]["algorithms"]:
        mean = [np.mean([b["algorithms"][alg]["-55"][f"{v:g}"]["outage"] for b in blocks]) for v in SPEEDS]
        assert all(later >= earlier - 0.01 for earlier, later in zip(mean, mean[1:])), (alg, mean)
        assert mean[-1] > mean[0]  # the loop does fall behind a fast UE
    # the trackable speed is the highest swept speed up to which the outage stays <= 5 %
    for block in blocks:
        for alg, per in block["algorithms"].items():
            outages = [per["-55"][f"{v:g}"]["outage"] for v in SPEEDS]
            ok = [v for v, o in zip(SPEEDS, outages) if o <= 0.05]
            expected = None
            for v, o in zip(SPEEDS, outages):
                if o > 0.05:
                    break
                expected = v
            assert block["trackable_speed_m_s"][alg]["-55"] == expected and (expected is None or expected in ok)


def test_the_trigger_margin_triggers_above_p_ts_and_the_hold_grid_paces_the_ue():
    from ris_core.node import loop
    from ue_agent.mobile import MovingUeCore

    traj = Trajectory.along([[0.5, 0.0, 0.0], [0.5, 1.0, 0.0]], 0.5)  # 2 s
    paper = MovingUeCore(traj, -60.0, 1, 0.01)
    early = MovingUeCore(traj, -60.0, 1, 0.01, trigger_margin_db=3.0)
    for core in (paper, early):
        assert core.start() == [loop.TakeMeasurement(0, 0, 1)]
    # -58 dBm: above P_TS, below P_TS + 3 dB
    out = paper.handle(loop.PowerMeasured(0, 0, (-58.0,), -58.0, 0.0))
    assert isinstance(out[0], loop.RecordSample) and out[0].phase == "hold"
    assert out[1] == loop.TakeMeasurement(1, 0, 1)  # the next hold tick
    out = early.handle(loop.PowerMeasured(0, 0, (-58.0,), -58.0, 0.0))
    assert out[1] == loop.RequestAdaptation(1)
    # a late reading (the UE was busy): the next tick is the first after it, not the one after 0
    out = paper.handle(loop.PowerMeasured(1, 0, (-50.0,), -50.0, 0.1234))
    assert out[1] == loop.TakeMeasurement(13, 0, 1)
    assert out[0].position_m == pytest.approx(traj.position_at(0.1234))
    # the end of the path ends the scan
    out = paper.handle(loop.PowerMeasured(13, 0, (-50.0,), -50.0, 2.0))
    assert isinstance(out[-1], loop.ScanComplete)
