"""The emulator-backed drivers: the RIS, the power sensor and the positioner as UDP requests to
``channel-emulator``. They share the daemon's socket (replies come back to the daemon's configured
address, never to an ephemeral one), and retry a silent emulator with a warning naming its address
until ``network.peer_timeout_s`` has passed, as one transaction (so nothing is executed twice). A
``Nack(BUSY)`` (the emulator restarted and its RIS is not configured again yet) is retried too.

The daemons' own nodes do not use these: they ask the emulator themselves
(:class:`ris_core.node.emulated.EmulatorDevice`). These serve a lab's driver that wraps an
emulated device (its ``endpoint`` is the daemon's node link, ``Interpreter.port``).
"""

from __future__ import annotations

import asyncio

import numpy as np

from ris_core.errors import DeviceError
from ris_core.log import get_logger
from ris_core.net.protocol import Applied, Apply, Arrived, Measure, Move, Nack, NackCode, Readings, Role
from ris_core.node.translate import bits_per_element
from ris_core.shell.udp import PeerTimeout

__all__ = ["EmulatorRis", "EmulatorPowerSensor", "EmulatorPositioner"]


class _EmulatorClient:
    name = "emulator"

    def __init__(self, endpoint, emulator_address, network) -> None:
        self._ep = endpoint
        self._addr = tuple(emulator_address)
        self._net = network
        self._log = get_logger("emulator-driver", peer=f"{self._addr[0]}:{self._addr[1]}")
        self._on_silent: dict[str, object] = {}  # one warning callback per request type

    def _silent_logger(self, request_name: str):
        on_silent = self._on_silent.get(request_name)
        if on_silent is None:
            def on_silent(waited_s: float) -> None:
                self._log.warning("peer_silent", request=request_name, waited_s=round(waited_s, 1), retrying=True)

            self._on_silent[request_name] = on_silent
        return on_silent

    def _verdict(self, message, reply_type, msg):
        """The reply ``msg`` if it is the ``reply_type`` asked for; None for a ``Nack(BUSY)`` (retry);
        otherwise the DeviceError to raise."""
        if type(msg) is reply_type:
            return msg
        if isinstance(msg, Nack) and msg.code == NackCode.BUSY:
            return None
        if isinstance(msg, Nack):
            return DeviceError(f"channel-emulator at {self._addr[0]}:{self._addr[1]} refused "
                               f"{type(message).__name__}: {msg.text}")
        return DeviceError(f"channel-emulator answered {type(msg).__name__} to {type(message).__name__}")

    def _timed_out(self) -> DeviceError:
        return DeviceError(f"channel-emulator at {self._addr[0]}:{self._addr[1]} did not answer for "
                           f"{self._net.peer_timeout_s:g} s")

    def _send(self, message, timeout_s: float):
        # One transaction however long the emulator is silent: a retransmission it has
        # already served is answered from its reply cache, never executed twice.
        return self._ep.request(self._addr, message, persist=True, timeout_s=timeout_s, peer_role=Role.EMULATOR,
                                on_silent=self._silent_logger(type(message).__name__))

    async def _request(self, message, reply_type):
        loop = asyncio.get_running_loop()
        timeout_s = self._net.peer_timeout_s
        deadline = loop.time() + timeout_s
        busy_wait_s = self._net.rto_s
        while True:
            try:
                reply = await self._send(message, timeout_s)
            except PeerTimeout:
                raise self._timed_out() from None
            verdict = self._verdict(message, reply_type, reply.message)
            if verdict is None and loop.time() < deadline:
                # e.g. a restarted emulator whose RIS the controller has not configured again yet
                self._log.info("peer_busy", request=type(message).__name__, reason=reply.message.text)
                await asyncio.sleep(min(busy_wait_s, max(deadline - loop.time(), 0.0)))
                busy_wait_s = min(busy_wait_s * 2.0, 1.0)
                timeout_s = max(deadline - loop.time(), 1e-3)
                continue
            if verdict is None:
                raise DeviceError(f"channel-emulator at {self._addr[0]}:{self._addr[1]} refused "
                                  f"{type(message).__name__}: {reply.message.text}")
            if isinstance(verdict, DeviceError):
                raise verdict
            return verdict

    async def close(self) -> None:
        """The socket belongs to the daemon; nothing to release."""


class EmulatorRis(_EmulatorClient):
    def __init__(self, endpoint, emulator_address, network, layout, config) -> None:
        super().__init__(endpoint, emulator_address, network)
        self._bits = bits_per_element(len(config["scenario"]["ris"]["alphabet"]))
        self._n = layout.num_elements
        self._config_id = 0

    def _apply_request(self, states) -> Apply:
        s = np.asarray(states)
        if s.shape != (self._n,):
            raise DeviceError(f"the RIS has {self._n} elements, asked to show {s.size} states")
        self._config_id = (self._config_id + 1) & 0xFFFFFFFF
        try:
            return Apply(self._config_id, s, self._bits)
        except (TypeError, ValueError) as exc:
            raise DeviceError(f"cannot show this configuration: {exc}") from None

    def _check_echo(self, request: Apply, reply) -> DeviceError | None:
        # compared as packed on the wire: the echo need not be unpacked at all
        if reply.config_id != request.config_id or reply.packed_states != request.packed_states:
            return DeviceError("channel-emulator echoed another configuration than the one applied")
        return None

    async def apply(self, states) -> None:
        request = self._apply_request(states)
        error = self._check_echo(request, await self._request(request, Applied))
        if error is not None:
            raise error


class EmulatorPowerSensor(_EmulatorClient):
    """Readings of the emulated sounder. ``measure`` also names the measurement, so the emulator's
    noise is keyed by it (a retransmission or a restart never draws new noise), and returns the
    emulator's ground truth; ``read_dbm`` is the plain interface."""

    def __init__(self, endpoint, emulator_address, network) -> None:
        super().__init__(endpoint, emulator_address, network)
        self._auto = 0

    async def measure(self, n: int, position_index: int, measurement_index: int) -> tuple[tuple[float, ...], float]:
        reply = await self._request(Measure(position_index, measurement_index, n), Readings)
        if reply.position_index != position_index or reply.measurement_index != measurement_index:
            raise DeviceError("channel-emulator answered another measurement")
        return reply.readings_dbm, reply.truth_dbm  # a decoded Readings holds a tuple and a float

    async def measure_timed(self, n: int, position_index: int,
                            measurement_index: int) -> tuple[tuple[float, ...], float, float]:
        """``measure`` with the instant the readings were taken on the emulator's clock (scan time
        of a continuous scan), which a moving UE needs to know where it was."""
        reply = await self._request(Measure(position_index, measurement_index, n), Readings)
        if reply.position_index != position_index or reply.measurement_index != measurement_index:
            raise DeviceError("channel-emulator answered another measurement")
        return reply.readings_dbm, reply.truth_dbm, reply.time_s

    async def read_dbm(self, n: int) -> list[float]:
        self._auto += 1
        readings, _ = await self.measure(n, 0xFFFFFFFF, self._auto & 0xFFFFFFFF)
        return list(readings)


class EmulatorPositioner(_EmulatorClient):
    async def move_to(self, position_m, position_index: int = 0) -> None:
        p = tuple(float(v) for v in position_m)
        reply = await self._request(Move(position_index, p), Arrived)
        if reply.position_index != position_index or not np.allclose(reply.position_m, p):
            raise DeviceError("channel-emulator arrived somewhere else")
