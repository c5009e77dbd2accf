"""The emulator-backed drivers: the RIS, the power sensor and the positioner as UDP requests to
``channel-emulator``. They share the daemon's socket (replies come back to the daemon's configured
address, never to an ephemeral one), and retry a silent emulator with a warning naming its address
until ``network.peer_timeout_s`` has passed, as one transaction (so nothing is executed twice). A
``Nack(BUSY)`` (the emulator restarted and its RIS is not configured again yet) is retried too.
"""

from __future__ import annotations

import asyncio

import numpy as np

from ris_core.errors import DeviceError
from ris_core.log import get_logger
from ris_core.protocol import Applied, Apply, Arrived, Measure, Move, Nack, NackCode, Readings, Role
from ris_core.translate import bits_per_element
from ris_core.udp import PeerTimeout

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

    async def _request(self, message, reply_type):
        net = self._net
        loop = asyncio.get_running_loop()
        timeout_s = net.peer_timeout_s
        deadline = loop.time() + timeout_s
        busy_wait_s = net.rto_s
        while True:
            try:
                # One transaction however long the emulator is silent: a retransmission it has
                # already served is answered from its reply cache, never executed twice.
                reply = await self._ep.request(
                    self._addr, message, persist=True, timeout_s=timeout_s, peer_role=Role.EMULATOR,
                    on_silent=self._silent_logger(type(message).__name__),
                )
            except PeerTimeout:
                raise DeviceError(
                    f"channel-emulator at {self._addr[0]}:{self._addr[1]} did not answer for "
                    f"{net.peer_timeout_s:g} s"
                ) from None
            msg = reply.message
            if type(msg) is reply_type:
                return msg
            if isinstance(msg, Nack) and msg.code == NackCode.BUSY:
                # e.g. a restarted emulator whose RIS the controller has not configured again yet
                if loop.time() < deadline:
                    self._log.info("peer_busy", request=type(message).__name__, reason=msg.text)
                    await asyncio.sleep(min(busy_wait_s, max(deadline - loop.time(), 0.0)))
                    busy_wait_s = min(busy_wait_s * 2.0, 1.0)
                    timeout_s = max(deadline - loop.time(), 1e-3)
                    continue
            if isinstance(msg, Nack):
                raise DeviceError(f"channel-emulator at {self._addr[0]}:{self._addr[1]} refused "
                                  f"{type(message).__name__}: {msg.text}")
            raise DeviceError(f"channel-emulator answered {type(msg).__name__} to {type(message).__name__}")

    async def close(self) -> None:
        """The socket belongs to the daemon; nothing to release."""


class EmulatorRis(_EmulatorClient):
    def __init__(self, endpoint, emulator_address, network, layout, config) -> None:
        super().__init__(endpoint, emulator_address, network)
        self._bits = bits_per_element(len(config["scenario"]["ris"]["alphabet"]))
        self._n = layout.num_elements
        self._config_id = 0

    async def apply(self, states) -> None:
        s = np.asarray(states)
        if s.shape != (self._n,):
            raise DeviceError(f"the RIS has {self._n} elements, asked to show {s.size} states")
        self._config_id = (self._config_id + 1) & 0xFFFFFFFF
        try:
            request = Apply(self._config_id, s, self._bits)
        except (TypeError, ValueError) as exc:
            raise DeviceError(f"cannot show this configuration: {exc}") from None
        reply = await self._request(request, Applied)
        # compared as packed on the wire: the echo need not be unpacked at all
        if reply.config_id != self._config_id or reply.packed_states != request.packed_states:
            raise DeviceError("channel-emulator echoed another configuration than the one applied")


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
