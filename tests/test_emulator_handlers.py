"""channel-emulator's request handlers (no sockets): what a measurement sees right after an Apply."""

import asyncio
import math

import numpy as np

from ris_core.config import load_config
from ris_core.protocol import (
    Applied, Apply, Arrived, Datagram, Measure, Move, Nack, Readings, Role, StatusRequest, decode, encode,
)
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
    assert np.array_equal(em.channel.states, last)


async def test_with_modelled_durations_each_reply_waits_until_its_hardware_is_done_in_order():
    cfg = load_config(None)
    cfg["emulator"].update(switching_time_s=0.05, measurement_time_s=0.004, positioner_speed_m_s=0.0)
    em = Emulator(cfg)
    m = em.model.m
    loop = asyncio.get_running_loop()
    assert type(em.handle(_dg(Move(0, (0.6, 0.45, 0.0)), Role.UE, 1), None)) is Arrived  # no travel: at once
    states = np.random.default_rng(2).integers(0, 2, m).astype(np.uint8)
    t0 = loop.time()
    pending = [em.handle(_dg(Apply(1, states, 1), Role.CONTROLLER, 2), None),
               em.handle(_dg(Measure(0, 0, 5), Role.UE, 3), None)]  # asked during the switch
    assert all(asyncio.iscoroutine(p) for p in pending)
    finished = []

    async def wait(coro):
        reply = await coro
        finished.append((type(reply), loop.time() - t0))
        return reply

    applied, readings = await asyncio.gather(*map(wait, pending))
    assert [kind for kind, _ in finished] == [Applied, Readings]
    assert finished[0][1] >= 0.05 - 1e-3 and finished[1][1] >= 0.05 + 5 * 0.004 - 1e-3
    # the measurement waited for the switch and saw the new configuration
    want = em.model.power_dbm(np.array([[0.6, 0.45, 0.0]]), states[None, :])[0, 0]
    assert math.isclose(readings.truth_dbm, float(want), rel_tol=0, abs_tol=1e-6)
    # a refusal does not wait: a request of the wrong role, or an Apply the board cannot show
    assert type(em.handle(_dg(Apply(2, states, 1), Role.UE, 4), None)) is Nack
    assert type(em.handle(_dg(Apply(2, states[:-1], 1), Role.CONTROLLER, 5), None)) is Nack
    assert em.counters["rejected"] == 2 and em.counters["applied"] == 1
