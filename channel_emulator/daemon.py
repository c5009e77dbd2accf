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
import sys

import numpy as np

from ris_core.daemon import Network, common_arguments, run_daemon
from ris_core.log import get_logger
from ris_core.protocol import (
    Applied, Apply, Arrived, Measure, Move, Nack, NackCode, Readings, Role, StatusReply, StatusRequest,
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

    async def handle(self, dg, addr):
        msg = dg.message
        wanted = _SERVED_FOR.get(type(msg))
        if wanted is not None and dg.sender_role != wanted:
            # Only the controller drives the RIS and only the UE moves and measures: a request from
            # another role is a mistake or a forgery, and must not touch the channel.
            self.counters["rejected"] += 1
            return Nack(NackCode.BAD_REQUEST, f"{type(msg).__name__} is served for the {wanted.name} only")
        if isinstance(msg, Apply):
            if msg.n_elements != self.model.m or np.any(msg.states >= self.num_states):
                self.counters["rejected"] += 1
                return Nack(NackCode.BAD_REQUEST, f"RIS has {self.model.m} elements with {self.num_states} states")
            async with self._lock:
                if self.switching_time_s:
                    await asyncio.sleep(self.switching_time_s)
                self.channel.apply(msg.states)
                self.config_id = msg.config_id
                self.configured = True
                self.counters["applied"] += 1
            return Applied(msg.config_id, self.channel.states, msg.bits_per_element)
        if isinstance(msg, Measure):
            if self.channel.position_m is None:
                self.counters["rejected"] += 1
                return Nack(NackCode.BAD_REQUEST, "no position yet: send Move first")
            if not self.configured:
                self.counters["busy"] += 1
                return Nack(NackCode.BUSY, "RIS not configured since the emulator started; waiting for the controller")
            async with self._lock:
                if self.measurement_time_s:
                    await asyncio.sleep(self.measurement_time_s * msg.n_readings)
                readings = self.sounder.readings_dbm(
                    self.channel.signal_mw, msg.position_index, msg.measurement_index, msg.n_readings
                )
                self.counters["measurements"] += 1
                return Readings(msg.position_index, msg.measurement_index, tuple(readings), self.channel.power_dbm)
        if isinstance(msg, Move):
            target = np.asarray(msg.position_m, dtype=float)
            async with self._lock:
                if self.speed_m_s and self.channel.position_m is not None:
                    await asyncio.sleep(float(np.linalg.norm(target - self.channel.position_m)) / self.speed_m_s)
                self.channel.move(target)
                self.counters["moves"] += 1
            return Arrived(msg.position_index, tuple(target.tolist()))
        if isinstance(msg, StatusRequest):
            return StatusReply(self.status())
        return Nack(NackCode.UNSUPPORTED, f"{type(msg).__name__} is not served here")

    def status(self) -> dict:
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
    ep = await UdpEndpoint.create(*net.bind, Role.EMULATOR, key=net.key, require_auth=net.require_auth)

    async def handler(dg, addr):
        reply = await emulator.handle(dg, addr)
        if isinstance(reply, StatusReply):
            reply = StatusReply(reply.json | {"counters": dict(ep.counters)})
        return reply

    ep.serve(handler, net.reply_address)
    announcer = asyncio.ensure_future(announce(ep, net, emulator))
    host, port = ep.local_address
    log.info("started", bound=f"{host}:{port}", elements=emulator.model.m, boot_id=ep.boot_id,
             impairments=emulator.model.impairments.any)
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
            await ep.ping(addr, rto_s=net.rto_s, max_tries=net.max_tries, max_rto_s=1.0, peer_role=Role.CONTROLLER)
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
