"""channel-emulator's request handlers (no sockets): what a measurement sees right after an Apply."""

import asyncio
import math

import numpy as np
import pytest

from ris_core.config import load_config
from ris_core.errors import ProtocolError
from ris_core.protocol import Applied, Apply, Datagram, Measure, Move, Readings, Role, StatusRequest, decode, encode
from channel_emulator.daemon import Emulator


def _dg(msg, role: Role, seq: int) -> Datagram:
    return decode(encode(msg, role=role, boot_id=7, seq=seq, txn_id=seq))


def _emulator() -> Emulator:
    cfg = load_config(None)
    for key in ("switching_time_s", "measurement_time_s", "positioner_speed_m_s"):
        cfg["emulator"][key] = 0.0
    return Emulator(cfg)


async def test_a_measure_right_after_an_apply_sees_the_new_configuration():
    em = _emulator()
    m = em.model.m
    em.handle(_dg(Move(0, (0.6, 0.45, 0.0)), Role.UE, 1), None)
    rng = np.random.default_rng(5)
    for i in range(20):
        states = rng.integers(0, 2, m).astype(np.uint8)
        applied = em.handle(_dg(Apply(i + 1, states, 1), Role.CONTROLLER, 10 + 2 * i), None)
        assert isinstance(applied, Applied) and np.array_equal(applied.states, states)
        # no turn of the event loop in between: as when both datagrams are read in one go
        readings = em.handle(_dg(Measure(0, i, 5), Role.UE, 11 + 2 * i), None)
        assert isinstance(readings, Readings)
        want = em.model.power_dbm(np.array([[0.6, 0.45, 0.0]]), states[None, :])[0, 0]
        assert math.isclose(readings.truth_dbm, float(want), rel_tol=0, abs_tol=1e-6)
        assert np.array_equal(em.channel.states, states)
    # status right after an Apply reports it too
    last = rng.integers(0, 2, m).astype(np.uint8)
    em.handle(_dg(Apply(99, last, 1), Role.CONTROLLER, 99), None)
    status = em.handle(_dg(StatusRequest(), Role.TOOL, 100), None).json
    assert status["config_id"] == 99 and status["configuration"] == bytes(np.packbits(last.astype(bool))).hex()
    await asyncio.sleep(0)  # the deferred switch runs and finds nothing left to do
    assert np.array_equal(em.channel.states, last)


def _payload(msg) -> bytes:
    return msg.encode_payload()


async def test_the_raw_handlers_give_the_general_paths_bytes_and_state():
    """Two emulators, one served through handle(), one through raw_apply/raw_measure: the same
    replies byte for byte, the same channel, the same counters."""
    general, raw = _emulator(), _emulator()
    m = general.model.m
    for em in (general, raw):
        em.handle(_dg(Move(0, (0.6, 0.45, 0.0)), Role.UE, 1), None)
    rng = np.random.default_rng(11)
    for i in range(12):
        apply = Apply(i + 1, rng.integers(0, 2, m).astype(np.uint8), 1)
        want = general.handle(_dg(apply, Role.CONTROLLER, 10 + 2 * i), None)
        reply_type, payload = raw.raw_apply(Role.CONTROLLER, _payload(apply))
        assert reply_type == want.MSG_TYPE and payload == _payload(want)
        measure = Measure(0, i, 5)
        want = general.handle(_dg(measure, Role.UE, 11 + 2 * i), None)
        reply_type, payload = raw.raw_measure(Role.UE, _payload(measure))
        assert reply_type == want.MSG_TYPE and payload == _payload(want)
        assert np.array_equal(raw.channel.states, general.channel.states)
    assert raw.counters == general.counters and raw.config_id == general.config_id == 12


async def test_the_raw_handlers_leave_everything_but_the_plain_case_to_handle():
    em = _emulator()
    m = em.model.m
    apply = _payload(Apply(1, np.zeros(m, dtype=np.uint8), 1))
    measure = _payload(Measure(0, 0, 5))
    assert em.raw_measure(Role.UE, measure) is None  # no position yet: handle() refuses it
    em.handle(_dg(Move(0, (0.6, 0.45, 0.0)), Role.UE, 1), None)
    before = dict(em.counters)
    assert em.raw_measure(Role.UE, measure) is None  # not configured since start: BUSY there
    assert em.raw_apply(Role.UE, apply) is None  # only the controller drives the RIS
    assert em.raw_apply(Role.CONTROLLER, _payload(Apply(1, np.zeros(m - 1, dtype=np.uint8), 1))) is None
    with pytest.raises(ProtocolError):  # does not decode: the endpoint's general path counts it
        em.raw_apply(Role.CONTROLLER, apply[:-1])
    em.switching_time_s = 0.01
    assert em.raw_apply(Role.CONTROLLER, apply) is None  # waits: the lock's path
    assert em.counters == before and not em.configured
    em.switching_time_s = 0.0
    assert em.raw_apply(Role.CONTROLLER, apply)[1] == apply and em.configured
    assert em.raw_measure(Role.CONTROLLER, measure) is None  # only the UE measures
    em.measurement_time_s = 0.01
    assert em.raw_measure(Role.UE, measure) is None
    assert em.counters["measurements"] == 0 and em.counters["applied"] == 1
