"""EmulatorCore alone, on a hand-stepped clock; and the daemon shell and simulate driving it alike."""

import copy
import math

import numpy as np
import pytest

from channel_emulator.core import (
    EmulatorCore, EmulatorTimings, Measured, Reached, Refusal, Refused, Shown,
)
from channel_emulator.node import EmulatorNode
from ris_core.node.local import LocalNet
from channel_emulator.sounder import EmulatedSounder
from ris_controller.core import build_controller
from ris_core.config import DEFAULTS, load_config, validate_config
from ris_core.net.endpoint import RequestReceived
from ris_core.net.protocol import (
    Applied, Apply, Arrived, Datagram, Measure, Move, Nack, NackCode, Readings, Role,
)
from ris_core.model.scan import scan_positions
from ris_core.model.signal_model import SignalModel, layout_from_config
from ris_testbed.simulate import make_sounder, run_closed_loop
from ue_agent import core as ue


def _node(cfg) -> EmulatorNode:
    """The emulator's node, its link in process (these tests call its request path directly)."""
    return EmulatorNode.from_config(LocalNet().link(Role.EMULATOR, ("emulator", 1)), cfg)


ALPHABET_4 = [{"amplitude": 1.0, "phase_deg": p} for p in (0.0, 90.0, 180.0, 270.0)]
A = (0.6, 0.45, 0.0)
B = (0.9, 0.05, 0.0)  # 0.5 m from A


def _cfg(**emulator):
    cfg = copy.deepcopy(DEFAULTS)
    cfg["emulator"].update(emulator)
    return validate_config(cfg)


def _core(timings=EmulatorTimings(), cfg=None):
    cfg = cfg or _cfg()
    model = SignalModel.from_config(cfg, layout=layout_from_config(cfg))
    return EmulatorCore(model, make_sounder(cfg, model), timings)


def _states(core, seed=0):
    return np.random.default_rng(seed).integers(0, core.num_states, core.model.m).astype(np.uint8)


# --- durations and serialisation ---------------------------------------------------------------------


def test_each_request_holds_the_hardware_for_its_duration_and_the_next_starts_after_it():
    core = _core(EmulatorTimings(switching_time_s=0.01, measurement_time_s=0.002, positioner_speed_m_s=0.5))
    first = core.move(0, A, now=1.0)
    assert type(first) is Reached and first.done_at == 1.0  # the first move: where the table was is unknown
    shown = core.apply(1, _states(core), now=1.0)
    assert type(shown) is Shown and shown.done_at == pytest.approx(1.01)
    # asked during the switch: starts when the switch is done, never sees half of it
    m = core.measure(0, 0, 5, now=1.001)
    assert type(m) is Measured
    assert m.time_s == pytest.approx(1.01) and m.done_at == pytest.approx(1.02)
    assert core.busy_until == m.done_at
    # asked while the sounder still measures: the table starts moving after it, 0.5 m at 0.5 m/s
    moved = core.move(1, B, now=1.015)
    assert moved.done_at == pytest.approx(1.02 + 1.0)
    # a request on idle hardware starts when it is asked
    later = core.measure(1, 0, 3, now=10.0)
    assert later.time_s == 10.0 and later.done_at == pytest.approx(10.006)
    assert np.array_equal(later.position_m, B) and np.array_equal(m.position_m, A)


def test_zero_timings_finish_every_request_when_it_is_asked():
    core = _core()
    for now in (0.0, 0.5, 0.5, 3.25):
        assert core.move(0, A, now).done_at == now
        assert core.apply(1, _states(core), now).done_at == now
        out = core.measure(0, 0, 5, now)
        assert out.done_at == out.time_s == now


def test_timings_come_from_the_emulator_section_and_must_be_finite_and_not_negative():
    cfg = _cfg(switching_time_s=0.003, measurement_time_s=0.001, positioner_speed_m_s=0.25)
    assert EmulatorTimings.from_config(cfg) == EmulatorTimings(0.003, 0.001, 0.25)
    assert EmulatorCore.from_config(cfg).timings == EmulatorTimings(0.003, 0.001, 0.25)
    for bad in (-0.1, math.nan, math.inf):
        with pytest.raises(ValueError, match="switching_time_s"):
            EmulatorTimings(switching_time_s=bad)


# --- refusals ------------------------------------------------------------------------------------------


def test_measure_is_refused_without_a_position_then_until_the_first_apply():
    core = _core(EmulatorTimings(switching_time_s=0.01))
    out = core.measure(0, 0, 5, now=2.0)
    assert type(out) is Refused and out.refusal is Refusal.NO_POSITION and out.done_at == 2.0
    core.move(0, A, now=2.0)
    out = core.measure(0, 0, 5, now=2.0)
    assert out.refusal is Refusal.NOT_CONFIGURED and "not configured" in out.text
    assert core.counters["rejected"] == 1 and core.counters["busy"] == 1 and core.counters["measurements"] == 0
    core.apply(1, _states(core), now=2.0)
    assert type(core.measure(0, 0, 5, now=2.0)) is Measured


def test_a_refused_request_changes_nothing_and_finishes_when_asked():
    core = _core(EmulatorTimings(switching_time_s=0.01))
    core.move(0, A, 0.0)
    good = _states(core)
    core.apply(7, good, 0.0)
    before = (core.channel.h, core.busy_until, core.config_id, core.channel.states.copy())
    bad_state = good.copy()
    bad_state[3] = 2  # a 1-bit RIS has states 0 and 1 (a 2-bit bitmap can say 2)
    cases = [
        (core.apply(8, good[:-1], 0.001), Refusal.WRONG_ELEMENT_COUNT),
        (core.apply(9, bad_state, 0.001), Refusal.STATE_OUT_OF_ALPHABET),
        (core.measure(0, 32 << 20, 5, 0.001), Refusal.OUT_OF_RANGE),  # beyond the noise key space
        (core.move(1, (0.1, math.nan, 0.0), 0.001), Refusal.OUT_OF_RANGE),
        (core.move(1, (0.1, 0.2), 0.001), Refusal.OUT_OF_RANGE),
    ]
    for out, refusal in cases:
        assert type(out) is Refused and out.refusal is refusal and out.done_at == 0.001 and out.text
    assert (core.channel.h, core.busy_until, core.config_id) == before[:3]
    assert np.array_equal(core.channel.states, before[3]) and np.array_equal(core.channel.position_m, A)
    assert core.counters == {"applied": 1, "measurements": 0, "moves": 1, "rejected": 5, "busy": 0}


# --- noise keyed by index, physics ---------------------------------------------------------------------


def test_readings_depend_on_what_is_measured_and_where_not_on_when_or_how_often():
    one, two = _core(EmulatorTimings(measurement_time_s=0.001)), _core()
    states = _states(one, 3)
    for core in (one, two):
        core.move(4, A, 0.0)
        core.apply(1, states, 0.0)
    first = one.measure(4, 10, 5, now=0.0)
    again = one.measure(4, 10, 5, now=50.0)  # the same request later: the same noise
    assert first.readings_dbm == again.readings_dbm and first.time_s != again.time_s
    other = one.measure(4, 11, 5, now=50.0)
    assert other.readings_dbm != first.readings_dbm  # another measurement: fresh noise
    # a fresh core asked in another order, on another clock, gives the same numbers
    assert two.measure(4, 11, 5, now=7.0).readings_dbm == other.readings_dbm
    assert two.measure(4, 10, 5, now=8.0).readings_dbm == first.readings_dbm
    # and they are the sounder's for this configuration's signal, with the model power as truth
    sounder = EmulatedSounder(one.model.noise_mw, DEFAULTS["sounder"]["samples"], DEFAULTS["sounder"]["seed"])
    assert first.readings_dbm == sounder.readings_dbm_tuple(one.channel.signal_mw, 4, 10, 5)
    want = one.model.power_dbm(np.array([A]), states[None, :])[0, 0]
    assert first.truth_dbm == one.channel.power_dbm
    assert math.isclose(first.truth_dbm, float(want), rel_tol=0, abs_tol=1e-9)


def test_a_four_state_alphabet_is_shown_measured_and_reported_one_byte_per_element():
    cfg = copy.deepcopy(DEFAULTS)
    cfg["scenario"]["ris"]["alphabet"] = ALPHABET_4
    cfg = validate_config(cfg)
    core = _core(cfg=cfg)
    assert core.num_states == 4
    states = _states(core, 9)
    assert states.max() == 3
    core.move(0, A, 0.0)
    assert type(core.apply(5, states, 0.0)) is Shown
    out = core.measure(0, 0, 5, 0.0)
    want = core.model.power_dbm(np.array([A]), states[None, :])[0, 0]
    assert math.isclose(out.truth_dbm, float(want), rel_tol=0, abs_tol=1e-9)
    assert core.status()["configuration"] == bytes(states).hex()
    bad = states.copy()
    bad[0] = 4
    assert core.apply(6, bad, 0.0).refusal is Refusal.STATE_OUT_OF_ALPHABET


def test_status_reports_the_state_the_configuration_the_position_and_the_counters():
    core = _core()
    s = core.status()
    assert s["state"] == "unconfigured" and s["position_m"] is None and s["config_id"] == 0
    states = _states(core, 1)
    core.apply(42, states, 0.0)
    s = core.status()
    assert s["state"] == "no-position" and s["config_id"] == 42
    assert s["configuration"] == bytes(np.packbits(states.astype(bool))).hex()
    core.move(3, A, 0.0)
    core.measure(3, 0, 5, 0.0)
    s = core.status()
    assert s["state"] == "ready" and s["position_m"] == list(A)
    assert (s["applied"], s["measurements"], s["moves"], s["rejected"], s["busy"]) == (1, 1, 1, 0, 0)


# --- the daemon shell and simulate drive the same core alike ---------------------------------------------


class Recorder:
    """The core's three requests, forwarded to a real core and written down with their outcomes."""

    def __init__(self, core: EmulatorCore) -> None:
        self.core = core
        self.log: list = []

    def __getattr__(self, name):  # the rest of the core (its clock, its state) as it is
        return getattr(self.core, name)

    def apply(self, config_id, states, now):
        out = self.core.apply(config_id, states, now)
        self.log.append((Apply(config_id, np.array(states, np.uint8), 1), out))
        return out

    def measure(self, position_index, measurement_index, n, now):
        out = self.core.measure(position_index, measurement_index, n, now)
        self.log.append((Measure(position_index, measurement_index, n), out))
        return out

    def move(self, position_index, position_m, now, *, phasors=None):
        out = self.core.move(position_index, position_m, now, phasors=phasors)
        self.log.append((Move(position_index, tuple(position_m)), out))
        return out


def _wire(msg, role: Role, seq: int) -> Datagram:
    return RequestReceived(role, 3, seq, msg, False, ("127.0.0.1", 9), 0.0)


async def test_the_daemon_answers_the_requests_of_a_simulated_scan_with_its_readings_bit_for_bit():
    cfg = load_config(None)
    cfg["scan"].update(points=[3, 4], step_m=0.15)
    layout = layout_from_config(cfg)
    model = SignalModel.from_config(cfg, layout=layout)
    positions = scan_positions(cfg)
    rec = Recorder(EmulatorCore(model, make_sounder(cfg, model), EmulatorTimings.from_config(cfg)))
    run_closed_loop(build_controller(cfg, layout), ue.UeCore(positions, -45.0, cfg["scan"]["repeats"]), rec,
                    model.element_phasors(positions), on_trial=lambda r: None, on_position=lambda r: None)
    assert sum(type(out) is Measured for _, out in rec.log) > 2 * len(positions)  # the scan adapted
    em = _node(cfg)
    for seq, (msg, out) in enumerate(rec.log, 1):
        role = Role.CONTROLLER if type(msg) is Apply else Role.UE
        reply = em.serve(_wire(msg, role, seq).message, 0.0)[0]
        if type(out) is Measured:
            assert type(reply) is Readings
            assert reply.readings_dbm == out.readings_dbm and reply.truth_dbm == out.truth_dbm
        elif type(out) is Shown:
            assert type(reply) is Applied and np.array_equal(reply.states, out.states)
        else:
            assert type(reply) is Arrived and reply.position_m == tuple(out.position_m.tolist())
    assert em.core.counters == rec.core.counters


async def test_the_daemon_nacks_each_refusal_with_its_code():
    em = _node(_cfg())
    m = em.core.model.m
    measure = _wire(Measure(0, 0, 5), Role.UE, 1)
    reply = em.serve(measure.message, 0.0)[0]
    assert type(reply) is Nack and reply.code == NackCode.BAD_REQUEST and "Move" in reply.text
    em.serve(_wire(Move(0, A), Role.UE, 2).message, 0.0)[0]
    assert em.serve(_wire(Measure(0, 0, 5), Role.UE, 3).message, 0.0)[0].code == NackCode.BUSY
    bad = em.serve(Apply(1, np.zeros(m - 1, np.uint8), 1), 0.0)[0]
    assert bad.code == NackCode.BAD_REQUEST
    twos = np.full(m, 2, np.uint8)  # a 2-bit bitmap to a 1-bit RIS
    assert em.serve(_wire(Apply(2, twos, 2), Role.CONTROLLER, 5).message, 0.0)[0].code == NackCode.BAD_REQUEST
    em.serve(Apply(3, np.zeros(m, np.uint8), 1), 0.0)
    assert em.serve(_wire(Measure(0, 32 << 20, 5), Role.UE, 7).message, 0.0)[0].code == NackCode.OUT_OF_RANGE
    assert em.core.counters["rejected"] == 4 and em.core.counters["busy"] == 1 and em.core.counters["applied"] == 1


def test_simulate_advances_its_virtual_clock_by_every_modelled_duration():
    cfg = load_config(None)
    cfg["scan"].update(points=[2, 3], step_m=0.15)
    layout = layout_from_config(cfg)
    model = SignalModel.from_config(cfg, layout=layout)
    positions = scan_positions(cfg)
    timings = EmulatorTimings(switching_time_s=0.006, measurement_time_s=0.001, positioner_speed_m_s=0.5)
    rec = Recorder(EmulatorCore(model, make_sounder(cfg, model), timings))
    end = run_closed_loop(build_controller(cfg, layout), ue.UeCore(positions, -45.0, cfg["scan"]["repeats"]), rec,
                          model.element_phasors(positions), on_trial=lambda r: None, on_position=lambda r: None)
    # each request starts when the one before is done (nothing else waits in process), so the
    # clock ends at the sum of the durations
    want = 0.0
    for msg, out in rec.log:
        if type(out) is Shown:
            want += 0.006
        elif type(out) is Measured:
            want += 0.001 * msg.n_readings
    path_m = np.linalg.norm(np.diff(positions, axis=0), axis=1).sum()  # the serpentine, first point at once
    want += path_m / 0.5
    assert end == rec.log[-1][1].done_at and end == pytest.approx(want, rel=1e-9)
