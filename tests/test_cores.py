"""The controller and UE cores with no sockets: Algorithm 1's behaviour, driven in process."""

import copy

import numpy as np
import pytest

from channel_emulator.core import EmulatorCore
from channel_emulator.sounder import EmulatedSounder
from ris_controller import core as ctl
from ris_controller.core import build_controller
from ris_core.config import DEFAULTS, validate_config
from ris_core.model.scan import scan_positions
from ris_core.model.signal_model import SignalModel, layout_from_config
from ris_testbed.simulate import run_closed_loop
from ue_agent import core as ue


class NoiseFreeSounder:
    """Readings equal to the model power: every bit is right."""

    def __init__(self, noise_mw):
        self.noise_mw = noise_mw

    def readings_dbm(self, signal_mw, position_index, measurement_index, n):
        return np.full(n, 10 * np.log10(signal_mw + self.noise_mw))


def small_cfg(**over):
    cfg = copy.deepcopy(DEFAULTS)
    cfg["scan"].update(points=[3, 4], step_m=0.15)
    for section, values in over.items():
        cfg[section].update(values)
    return validate_config(cfg)


def run(cfg, threshold, sounder=None, algorithm=None):
    layout = layout_from_config(cfg)
    model = SignalModel.from_config(cfg, layout=layout)
    positions = scan_positions(cfg)
    v = model.element_phasors(positions)
    controller = build_controller(cfg, layout, algorithm=algorithm)
    ue_core = ue.UeCore(positions, threshold, cfg["scan"]["repeats"])
    trials, records = [], []
    sounder = sounder or NoiseFreeSounder(model.noise_mw)
    emulator = EmulatorCore(model, sounder)
    run_closed_loop(controller, ue_core, emulator, v, on_trial=trials.append, on_position=records.append)
    return trials, records, controller, emulator.channel


def test_noise_free_flips_that_lower_power_are_reverted_and_others_kept():
    trials, records, _, _ = run(small_cfg(), -45.0)
    assert trials, "the threshold must trigger adaptations"
    by_pos = {}
    for t in trials:
        by_pos.setdefault(t.position_index, []).append(t)
    for pos, ts in by_pos.items():
        kept_truth = ts[0].reference_dbm  # noise-free: the trigger reading is the model power
        for t in ts:
            assert t.worse == (t.truth_dbm < kept_truth)
            assert t.kept == (not t.worse)
            if t.kept:
                kept_truth = t.truth_dbm
        final = next(r for r in records if r.position_index == pos)
        assert final.truth_dbm == pytest.approx(kept_truth)  # the RIS ends on the kept configuration
        assert final.truth_dbm >= ts[0].reference_dbm - 1e-9  # never worse than where it started


def test_trials_never_exceed_max_trials_and_no_trial_above_threshold():
    cfg = small_cfg(controller={"max_trials": 7})
    trials, records, _, _ = run(cfg, -45.0)
    per_pos = {}
    for t in trials:
        per_pos[t.position_index] = per_pos.get(t.position_index, 0) + 1
    assert max(per_pos.values()) <= 7
    for r in records:
        assert r.trials == per_pos.get(r.position_index, 0)
    # a position whose first measurement is above the threshold gets no trial
    cfg2 = small_cfg()
    trials2, records2, _, _ = run(cfg2, -60.0)
    for r in records2:
        first = [t for t in trials2 if t.position_index == r.position_index]
        if not first:
            assert r.trials == 0 and r.measured_dbm >= -60.0
        else:
            assert first[0].reference_dbm < -60.0


def test_subgroup_order_cycles_G1_then_G2():
    cfg = small_cfg(controller={"max_trials": 30})
    trials, _, _, _ = run(cfg, -30.0)  # everything triggers
    first = [t.label for t in trials if t.position_index == 0]
    assert first == [f"G1_{l}" for l in range(1, 14)] + [f"G2_{l}" for l in range(1, 14)] + ["G1_1", "G1_2", "G1_3", "G1_4"]
    second = [t.label for t in trials if t.position_index == 1]
    assert second[0] == "G1_1"  # restarts at G^1_1 by default


def test_resume_order_option():
    cfg = small_cfg(controller={"max_trials": 5, "resume_order": True})
    trials, _, _, _ = run(cfg, -30.0)
    assert [t.label for t in trials[:10]] == [f"G1_{l}" for l in range(1, 11)]


def test_same_seed_same_trace_and_other_seed_differs():
    cfg = small_cfg()
    layout = layout_from_config(cfg)
    model = SignalModel.from_config(cfg, layout=layout)
    noisy = EmulatedSounder(model.noise_mw, cfg["sounder"]["samples"], cfg["sounder"]["seed"])
    a, ra, _, _ = run(cfg, -50.0, noisy)
    b, rb, _, _ = run(cfg, -50.0, EmulatedSounder(model.noise_mw, 16, cfg["sounder"]["seed"]))
    assert a == b and ra == rb
    c, _, _, _ = run(small_cfg(controller={"seed": 9}), -50.0, noisy)
    assert [t.measured_dbm for t in c] != [t.measured_dbm for t in a]


def test_rectangular_layout_runs_with_rows_and_columns():
    cfg = small_cfg(controller={"max_trials": 40})
    cfg["scenario"]["ris"]["layout"] = "rectangular-8x8"
    trials, records, controller, _ = run(cfg, -30.0)
    labels = [t.label for t in trials if t.position_index == 0]
    assert labels[:16] == [f"G1_{l}" for l in range(1, 9)] + [f"G2_{l}" for l in range(1, 9)]
    assert controller.kept.shape == (64,)
    assert all(r.trials == 40 for r in records)


def test_controller_ignores_stale_and_duplicate_events():
    cfg = small_cfg(controller={"max_trials": 3})
    layout = layout_from_config(cfg)
    c = build_controller(cfg, layout)
    start = c.start()
    assert isinstance(start[0], ctl.ShowConfiguration)
    kept0 = c.kept.copy()
    acts = c.handle(ctl.AdaptationRequested("a"))
    assert [type(x) for x in acts] == [ctl.ShowConfiguration, ctl.AnnounceTrial]
    assert c.handle(ctl.AdaptationRequested("a")) == []  # duplicate
    assert c.handle(ctl.BitReceived("a", 2, False)) == []  # not the current trial
    assert c.handle(ctl.BitReceived("b", 1, False)) == []  # other adaptation
    acts = c.handle(ctl.BitReceived("a", 1, True))  # worse: revert
    assert np.array_equal(c.kept, kept0)
    acts = c.handle(ctl.BitReceived("a", 2, False))  # better: keep
    assert not np.array_equal(c.kept, kept0)
    kept2 = c.kept.copy()
    acts = c.handle(ctl.BitReceived("a", 3, True))  # last trial worse: revert and finish
    assert isinstance(acts[0], ctl.ShowConfiguration) and np.array_equal(acts[0].states, kept2)
    assert isinstance(acts[-1], ctl.EndAdaptation) and acts[-1].trials == 3
    assert acts[-1].reason == ctl.FinishReason.BUDGET
    assert c.counters.stale_feedback == 2 and c.counters.duplicate_triggers == 1


def test_early_stop_option():
    cfg = small_cfg(controller={"early_stop": True})
    c = build_controller(cfg, layout_from_config(cfg))
    c.start()
    c.handle(ctl.AdaptationRequested(1))
    acts = c.handle(ctl.BitReceived(1, 1, False, above_threshold=True))
    end = acts[-1]
    assert (type(end), end.adaptation, end.trials, end.reason) == (ctl.EndAdaptation, 1, 1, ctl.FinishReason.EARLY_STOP)
    off = build_controller(small_cfg(), layout_from_config(cfg))
    off.start()
    off.handle(ctl.AdaptationRequested(1))
    assert isinstance(off.handle(ctl.BitReceived(1, 1, False, above_threshold=True))[-1], ctl.AnnounceTrial)


def test_ue_core_keeps_its_reference_and_sends_no_power():
    core = ue.UeCore(np.zeros((1, 3)), threshold_dbm=-60.0, repeats=2)
    (move,) = core.start()
    (meas,) = core.handle(ue.PositionReached(0))
    (trig,) = core.handle(ue.PowerMeasured(0, meas.measurement_index, (-70.0, -70.0)))
    assert trig == ue.RequestAdaptation(1)
    (m1,) = core.handle(ue.TrialAnnounced(1, 1))
    rec, fb = core.handle(ue.PowerMeasured(0, m1.measurement_index, (-68.0, -66.0)))
    assert fb == ue.ReportBit(1, 1, worse=False, above_threshold=False)
    assert rec.reference_dbm == -70.0
    # the average is in linear power: mean(-68, -66 dBm) is about -66.88 dBm
    assert core.reference_dbm == pytest.approx(10 * np.log10((10 ** -6.8 + 10 ** -6.6) / 2))
    (m2,) = core.handle(ue.TrialAnnounced(1, 2))
    _, fb2 = core.handle(ue.PowerMeasured(0, m2.measurement_index, (-69.0, -69.0)))
    assert fb2.worse
    assert core.handle(ue.TrialAnnounced(1, 2)) == []  # duplicate
    (m3,) = core.handle(ue.AdaptationEnded(1, 2))
    rec, done = core.handle(ue.PowerMeasured(0, m3.measurement_index, (-67.0, -67.0)))
    assert rec.trials == 2 and rec.measured_dbm == pytest.approx(-67.0) and done == ue.ScanComplete()
