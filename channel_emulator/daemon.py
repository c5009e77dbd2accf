"""``channel-emulator``: the RIS board, the channel sounder and the xy table, emulated on one UDP port.

- RIS endpoint: ``Apply`` -> (switching time) -> the configuration is shown -> ``Applied`` echoing it.
- Sounder endpoint: ``Measure`` -> (measurement time per reading) -> ``Readings`` from the signal model
  through the emulated sounder (noise keyed by position and measurement index, so a retransmitted
  request is answered from the reply cache and a repeated one gets the same noise), with the
  noise-free model power as ground truth.
- Positioner endpoint: ``Move`` -> (distance / speed) -> ``Arrived``.

After a start (or a crash and restart) the emulated RIS shows nothing the controller chose, so
``Measure`` is answered ``Nack(BUSY)`` until the first ``Apply``; the emulator greets the controller
at start so a controller that knew an earlier emulator pushes its configuration again at once.

The true impairments live here; the controller never sees them.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import sys

import numpy as np

from ris_core.daemon import Network, common_arguments, run_daemon, running_loop_name
from ris_core.log import get_logger
from ris_core.protocol import (
    Applied, Apply, Arrived, Measure, Move, MsgType, Nack, NackCode, Readings, Role, StatusReply, StatusRequest,
)
from ris_core.signal_model import SignalModel, layout_from_config
from ris_core.udp import PeerTimeout, UdpEndpoint

from .channel import EmulatedChannel
from .sounder import EmulatedSounder

log = get_logger("channel-emulator")


_SERVED_FOR = {Apply: Role.CONTROLLER, Measure: Role.UE, Move: Role.UE}


class Emulator:
    """The request handlers around one emulated channel."""

    def __init__(self, cfg: dict) -> None:
        layout = layout_from_config(cfg)
        self.model = SignalModel.from_config(cfg, layout=layout)
        self.channel = EmulatedChannel(self.model)
        self.sounder = EmulatedSounder(self.model.noise_mw, cfg["sounder"]["samples"], cfg["sounder"]["seed"])
        em = cfg["emulator"]
        self.switching_time_s = em["switching_time_s"]
        self.measurement_time_s = em["measurement_time_s"]
        self.speed_m_s = em["positioner_speed_m_s"]
        self.num_states = len(self.model.alphabet)
        self.counters = {"applied": 0, "measurements": 0, "moves": 0, "rejected": 0, "busy": 0}
        self.config_id = 0
        # Until the controller has shown a configuration since this process started, what the RIS
        # shows is not what anyone chose (after a crash: not what the controller believes), so a
        # measurement would credit a bit to the wrong configuration: Measure is answered BUSY.
        self.configured = False
        # One request at a time touches the channel: a measurement never sees half a switch.
        self._lock = asyncio.Lock()
        self._deferred: Apply | None = None  # answered, to be shown on the channel next (_apply)

    def handle(self, dg):
        """The reply to one request, or a coroutine that produces it.

        With zero latencies and nothing else in progress a request is served synchronously (the
        endpoint then answers it without a task); an emulated switching, measurement or travel
        time, or a request arriving while such a wait holds the channel, goes through the lock.
        """
        if self._deferred is not None:
            self._flush()
        msg = dg.message
        kind = type(msg)
        wanted = _SERVED_FOR.get(kind)
        if wanted is not None and dg.peer_role != wanted:
            # Only the controller drives the RIS and only the UE moves and measures: a request from
            # another role is a mistake or a forgery, and must not touch the channel.
            self.counters["rejected"] += 1
            return Nack(NackCode.BAD_REQUEST, f"{kind.__name__} is served for the {wanted.name} only")
        if kind is Apply:
            if msg.n_elements != self.model.m:
                return self._bad_states()
            if self.switching_time_s or self._lock.locked():
                return self._locked(self.switching_time_s, self._apply, msg)
            return self._apply(msg)
        if kind is Measure:
            if self.channel.position_m is None:
                self.counters["rejected"] += 1
                return Nack(NackCode.BAD_REQUEST, "no position yet: send Move first")
            if not self.configured:
                self.counters["busy"] += 1
                return Nack(NackCode.BUSY, "RIS not configured since the emulator started; waiting for the controller")
            if self.measurement_time_s or self._lock.locked():
                return self._locked(self.measurement_time_s * msg.n_readings, self._measure, msg)
            return self._measure(msg)
        if kind is Move:
            target = np.asarray(msg.position_m, dtype=float)
            travel_s = 0.0
            if self.speed_m_s and self.channel.position_m is not None:
                travel_s = float(np.linalg.norm(target - self.channel.position_m)) / self.speed_m_s
            if travel_s or self._lock.locked():
                return self._locked(travel_s, self._move, msg)
            return self._move(msg)
        if kind is StatusRequest:
            return StatusReply(self.status())
        return Nack(NackCode.UNSUPPORTED, f"{kind.__name__} is not served here")

    async def _locked(self, wait_s: float, serve, msg):
        # One request at a time touches the channel: a measurement never sees half a switch.
        async with self._lock:
            if wait_s:
                await asyncio.sleep(wait_s)
            self._flush()
            return serve(msg)

    def _every_state_valid(self, msg: Apply) -> bool:
        # a 1-bit bitmap can only hold 0 and 1: both are states of a two-state RIS
        return msg.bits_per_element == 1 and self.num_states == 2

    def _flush(self) -> None:
        """Show the configuration of an Apply already answered, if any (see _apply)."""
        msg, self._deferred = self._deferred, None
        if msg is not None:
            self.channel.apply(msg.states)

    def _bad_states(self):
        self.counters["rejected"] += 1
        return Nack(NackCode.BAD_REQUEST, f"RIS has {self.model.m} elements with {self.num_states} states")

    def _apply(self, msg: Apply):
        if not self._show(msg):
            return self._bad_states()
        # what the RIS now shows is what it was told: echo the Apply's states, packed as they came
        return Applied.echo(msg)

    def _show(self, msg: Apply) -> bool:
        """Show ``msg``'s configuration; False if a state is outside the alphabet."""
        if self._every_state_valid(msg):
            # Nothing can make it fail: answer first and switch the emulated channel right after,
            # in the next turn of the loop (the controller is already on its way). Whatever reads
            # the channel flushes it first (handle, status), so a measurement never sees the old
            # configuration, however the event loop batches datagrams.
            self._flush()
            self._deferred = msg
            asyncio.get_running_loop().call_soon(self._flush)
        else:
            try:
                self.channel.apply(msg.states)
            except IndexError:  # a state outside the alphabet (the wire allows 2**bits)
                return False
        self.config_id = msg.config_id
        self.configured = True
        self.counters["applied"] += 1
        return True

    def _measure(self, msg: Measure):
        readings, truth = self._read(msg)
        self.counters["measurements"] += 1
        return Readings(msg.position_index, msg.measurement_index, readings, truth)

    def _read(self, msg: Measure) -> tuple[tuple[float, ...], float]:
        channel = self.channel
        readings = self.sounder.readings_dbm_tuple(
            channel.signal_mw, msg.position_index, msg.measurement_index, msg.n_readings
        )
        return readings, channel.power_dbm

    # --- a trial's two requests from their bytes (UdpEndpoint.serve_raw) --------------------------
    # The plain case only, with the same state changes as handle(); anything else returns None
    # having changed nothing (but showing an answered configuration, which handle() does first
    # too), and handle() serves it: a Nack or a wait. A payload that does not decode raises
    # ProtocolError, and the endpoint's general path counts it as malformed.

    def raw_apply(self, sender_role: Role, payload: bytes):
        if sender_role is not Role.CONTROLLER or self.switching_time_s or self._lock.locked():
            return None
        msg = Apply.decode_payload(payload)  # ProtocolError: the endpoint's general path counts it
        if msg.n_elements != self.model.m or not self._every_state_valid(msg):
            return None
        self._show(msg)  # cannot fail: every state of the bitmap is one of the two
        return MsgType.APPLIED, payload  # an Applied's payload is the Apply's it echoes

    def raw_measure(self, sender_role: Role, payload: bytes):
        if (sender_role is not Role.UE or self.measurement_time_s or self._lock.locked()
                or not self.configured or self.channel.position_m is None):
            return None
        msg = Measure.decode_payload(payload)
        if self._deferred is not None:
            self._flush()
        readings, truth = self._read(msg)
        if not all(map(math.isfinite, readings)) or math.isinf(truth):
            return None  # what Readings() refuses: handle() answers it (Nack INTERNAL)
        self.counters["measurements"] += 1
        return MsgType.READINGS, Readings.pack_payload(msg.position_index, msg.measurement_index, readings, truth)

    def _move(self, msg: Move):
        target = np.asarray(msg.position_m, dtype=float)
        self.channel.move(target)
        self.counters["moves"] += 1
        return Arrived(msg.position_index, tuple(target.tolist()))

    def status(self) -> dict:
        self._flush()
        packed = np.packbits(self.channel.states.astype(bool)) if self.num_states == 2 else self.channel.states
        return {
            "daemon": "channel-emulator",
            "state": ("unconfigured" if not self.configured else
                      "ready" if self.channel.position_m is not None else "no-position"),
            "config_id": self.config_id,
            "configuration": bytes(packed).hex(),
            "position_m": None if self.channel.position_m is None else self.channel.position_m.tolist(),
            **self.counters,
        }


async def serve(args, cfg, stop: asyncio.Event, *, ready=None) -> int:
    net = Network.from_config(cfg, "emulator", args.peer)
    emulator = Emulator(cfg)
    ep = await UdpEndpoint.create(*net.bind, Role.EMULATOR, key=net.key, require_auth=net.require_auth,
                                  policy=net.policy)

    def handler(request):
        if type(request.message) is StatusRequest:
            return StatusReply(emulator.status() | {"counters": ep.counters})
        return emulator.handle(request)

    ep.serve(handler, net.reply_address)
    announcer = asyncio.ensure_future(announce(ep, net, emulator))
    host, port = ep.local_address
    log.info("started", bound=f"{host}:{port}", elements=emulator.model.m, boot_id=ep.boot_id,
             impairments=emulator.model.impairments.any, event_loop=running_loop_name())
    print(f"channel-emulator listening on {host}:{port}", file=sys.stderr, flush=True)
    try:
        await stop.wait()
    finally:
        announcer.cancel()
        await asyncio.gather(announcer, return_exceptions=True)
        await ep.close()
        log.info("stopped", **emulator.counters)
    return 0


async def announce(ep: UdpEndpoint, net: Network, emulator: Emulator) -> None:
    """Say hello to the controller until it answers or configures the RIS.

    A controller that knew an earlier emulator process sees the new boot id in this Hello and
    pushes its configuration again at once (``on_peer_restart``); without it the controller would
    only notice on its next Apply, which waits for a measurement the emulator refuses (BUSY).
    """
    addr = net.peers["controller"]
    while not emulator.configured:
        try:
            await ep.ping(addr, peer_role=Role.CONTROLLER)
            return
        except PeerTimeout:
            pass  # the controller is not up yet; its start() will configure the RIS


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="channel-emulator", description="Emulated RIS, channel sounder and xy table.")
    common_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    return run_daemon("channel-emulator", build_parser(), serve, argv, network_name="emulator")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
