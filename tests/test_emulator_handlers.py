"""channel-emulator's request handler (no sockets): what a measurement sees right after an Apply,
and when each reply is due."""

import math

import numpy as np

from ris_core.config import load_config
from ris_core.net.endpoint import RequestReceived
from ris_core.net.protocol import Applied, Apply, Arrived, Measure, Move, Nack, Readings, Role, StatusRequest
from channel_emulator.node import EmulatorNode
from ris_core.node.local import LocalNet


def _node(cfg) -> EmulatorNode:
    """The emulator's node, its link in process (these tests call its request path directly)."""
    return EmulatorNode.from_config(LocalNet().link(Role.EMULATOR, ("emulator", 1)), cfg)



def _dg(msg, role: Role, seq: int) -> RequestReceived:
    return RequestReceived(role, 7, seq, msg, False, ("127.0.0.1", 9), 0.0)


def _emulator() -> EmulatorNode:
    cfg = load_config(None)
    for key in ("switching_time_s", "measurement_time_s", "positioner_speed_m_s"):
        cfg["emulator"][key] = 0.0
    return _node(cfg)


def test_a_measure_right_after_an_apply_sees_the_new_configuration():
    em = _emulator()
    m = em.core.model.m
    em.serve(Move(0, (0.6, 0.45, 0.0)), 0.0)
    rng = np.random.default_rng(5)
    for i in range(20):
        states = rng.integers(0, 2, m).astype(np.uint8)
        applied, due = em.serve(_dg(Apply(i + 1, states, 1), Role.CONTROLLER, 10 + 2 * i).message, 1.0)
        assert isinstance(applied, Applied) and np.array_equal(applied.states, states) and due == 1.0
        # no turn of the event loop in between: as when both datagrams are read in one go
        readings, due = em.serve(_dg(Measure(0, i, 5), Role.UE, 11 + 2 * i).message, 1.0)
        assert isinstance(readings, Readings) and due == 1.0
        want = em.core.model.power_dbm(np.array([[0.6, 0.45, 0.0]]), states[None, :])[0, 0]
        assert math.isclose(readings.truth_dbm, float(want), rel_tol=0, abs_tol=1e-6)
        assert np.array_equal(em.core.channel.states, states)
    # status right after an Apply reports it too
    last = rng.integers(0, 2, m).astype(np.uint8)
    em.serve(_dg(Apply(99, last, 1), Role.CONTROLLER, 99).message, 2.0)
    status = em.serve(_dg(StatusRequest(), Role.TOOL, 100).message, 2.0)[0].json
    assert status["config_id"] == 99 and status["configuration"] == bytes(np.packbits(last.astype(bool))).hex()
    assert np.array_equal(em.core.channel.states, last)


def test_with_modelled_durations_each_reply_is_due_when_its_hardware_is_done_in_order():
    cfg = load_config(None)
    cfg["emulator"].update(switching_time_s=0.05, measurement_time_s=0.004, positioner_speed_m_s=0.0)
    em = _node(cfg)
    m = em.core.model.m
    arrived, due = em.serve(Move(0, (0.6, 0.45, 0.0)), 10.0)
    assert type(arrived) is Arrived and due == 10.0  # no travel: at once
    states = np.random.default_rng(2).integers(0, 2, m).astype(np.uint8)
    (applied, t_apply), (readings, t_read) = (em.serve(_dg(Apply(1, states, 1), Role.CONTROLLER, 2).message, 10.0),
                                              em.serve(_dg(Measure(0, 0, 5), Role.UE, 3).message, 10.0))  # during the switch
    assert type(applied) is Applied and type(readings) is Readings
    assert t_apply == 10.05 and math.isclose(t_read, 10.05 + 5 * 0.004)  # the measurement waits for the switch
    assert readings.time_s == t_apply  # its first reading starts when the switch is done
    # ... and saw the new configuration
    want = em.core.model.power_dbm(np.array([[0.6, 0.45, 0.0]]), states[None, :])[0, 0]
    assert math.isclose(readings.truth_dbm, float(want), rel_tol=0, abs_tol=1e-6)
    # a refusal does not wait: an Apply the board cannot show (one of the wrong role never gets
    # here: the endpoint core drops it, test_endpoint_core)
    nack, due = em.serve(_dg(Apply(2, states[:-1], 1), Role.CONTROLLER, 5).message, 10.0)
    assert type(nack) is Nack and due == 10.0
    assert em.core.counters["rejected"] == 1 and em.core.counters["applied"] == 1
