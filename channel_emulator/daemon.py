"""``channel-emulator``: the RIS board, the channel sounder and the xy table, emulated on one UDP port.

A thin asyncio shell around :class:`~channel_emulator.core.EmulatorCore` (the physics and the
modelled durations, sans-IO): a wire message becomes a core call at the loop's time, the core's
outcome becomes the wire reply, sent when the modelled hardware is done (``done_at``).

- RIS endpoint: ``Apply`` -> (switching time) -> the configuration is shown -> ``Applied`` echoing it.
- Sounder endpoint: ``Measure`` -> (measurement time per reading) -> ``Readings`` from the signal model
  through the emulated sounder (noise keyed by position and measurement index, so a retransmitted
  request is answered from the reply cache and a repeated one gets the same noise), with the
  noise-free model power as ground truth.
- Positioner endpoint: ``Move`` -> (distance / speed) -> ``Arrived``.
- A continuous scan (``scan.mode: continuous``): the core knows the UE's trajectory and evaluates
  the channel where the UE is at each measurement's instant; with ``emulator.clock: emulated`` it
  owns the clock and every reply goes at once (the modelled durations advance its clock, not the
  wall's), with ``wall`` the replies are paced in real time as above.

After a start (or a crash and restart) the emulated RIS shows nothing the controller chose, so
``Measure`` is answered ``Nack(BUSY)`` until the first ``Apply``; the emulator greets the controller
at start so a controller that knew an earlier emulator pushes its configuration again at once.
Which peer may ask what (the controller drives the RIS, the UE moves and measures) is checked here,
not in the core: it is about peers, not physics.

The true impairments live here; the controller never sees them.
"""

from __future__ import annotations

import argparse
import asyncio
import sys

from ris_core.shell.daemon import Network, common_arguments, run_daemon, running_loop_name
from ris_core.log import get_logger
from ris_core.net.protocol import (
    Applied, Apply, Arrived, Measure, Move, Nack, NackCode, Readings, Role, StatusReply, StatusRequest,
)
from ris_core.shell.udp import ANSWER_LATER, PeerTimeout, UdpEndpoint
from ris_core.shell.telemetry_link import endpoint_summary, telemetry_link

from .core import EmulatorCore, Refusal, Refused

log = get_logger("channel-emulator")


# The Nack that answers each refusal of the core.
NACK_OF_REFUSAL = {
    Refusal.WRONG_ELEMENT_COUNT: NackCode.BAD_REQUEST,
    Refusal.STATE_OUT_OF_ALPHABET: NackCode.BAD_REQUEST,
    Refusal.NO_POSITION: NackCode.BAD_REQUEST,
    Refusal.NOT_CONFIGURED: NackCode.BUSY,  # the controller is on its way: retry later
    Refusal.OUT_OF_RANGE: NackCode.OUT_OF_RANGE,
}


def _nack(out: Refused) -> Nack:
    # answered at once: a refusal touches no hardware
    return Nack(NACK_OF_REFUSAL[out.refusal], out.text)


class Emulator:
    """The request handler around one :class:`EmulatorCore`."""

    def __init__(self, cfg: dict) -> None:
        self.core = EmulatorCore.from_config(cfg)

    # the core's parts, for status and tests
    @property
    def model(self):
        return self.core.model

    @property
    def channel(self):
        return self.core.channel

    @property
    def sounder(self):
        return self.core.sounder

    @property
    def counters(self) -> dict:
        return self.core.counters

    def handle(self, request, now: float):
        """``(reply, done_at)`` for one request: the core serves it at once, at ``now``, and the
        reply is due when the modelled hardware is done (``done_at``; ``now`` for a refusal)."""
        # Only the controller drives the RIS and only the UE moves and measures: the endpoint core
        # drops a request of another role (protocol.SENDERS) before it gets here.
        msg = request.message
        kind = type(msg)
        if kind is StatusRequest:
            return StatusReply(self.status()), now
        if kind is not Apply and kind is not Measure and kind is not Move:
            return Nack(NackCode.UNSUPPORTED, f"{kind.__name__} is not served here"), now
        core = self.core
        if kind is Apply:
            out = core.apply(msg.config_id, msg.states, now)
            if type(out) is Refused:
                return _nack(out), now
            # what the RIS now shows is what it was told: echo the Apply's states, packed as they came
            reply = Applied.echo(msg)
        elif kind is Measure:
            out = core.measure(msg.position_index, msg.measurement_index, msg.n_readings, now)
            if type(out) is Refused:
                return _nack(out), now
            reply = Readings(out.position_index, out.measurement_index, out.readings_dbm, out.truth_dbm, out.time_s)
        else:  # Move
            out = core.move(msg.position_index, msg.position_m, now)
            if type(out) is Refused:
                return _nack(out), now
            reply = Arrived(out.position_index, tuple(out.position_m.tolist()), out.done_at)
        return reply, out.done_at

    def status(self) -> dict:
        return {"daemon": "channel-emulator", **self.core.status()}


async def serve(args, cfg, stop: asyncio.Event, *, ready=None) -> int:
    net = Network.from_config(cfg, "emulator", args.peer)
    emulator = Emulator(cfg)
    ep = await UdpEndpoint.create(*net.bind, Role.EMULATOR, key=net.key, require_auth=net.require_auth,
                                  policy=net.policy)
    loop = asyncio.get_running_loop()
    emulated_clock = emulator.core.emulated_clock

    def handler(request):
        if type(request.message) is StatusRequest:
            return StatusReply(emulator.status() | {"counters": ep.counters})
        now = loop.time()
        reply, done_at = emulator.handle(request, now)
        if done_at <= now or emulated_clock:
            # a continuous scan in emulated time: the core owns the clock, its done_at is its own
            # time; the reply goes at once and carries that time (Readings.time_s)
            return reply
        # The loop's clock is the core's: answer when the modelled hardware is done. The core has
        # serialised the request behind every earlier one (busy_until), so replies leave in the
        # order their requests were served, with no lock and no task.
        loop.call_at(done_at, ep.reply, request, reply)
        ep.acknowledge(request, done_at - request.received_at)  # it knows: say so now, not after the ack delay
        return ANSWER_LATER

    ep.serve(handler, net.reply_address)

    def telemetry_state() -> dict:
        st = emulator.core.status()
        return {"phase": st["state"], "config_id": st["config_id"], "position_m": st["position_m"],
                "counters": endpoint_summary(ep.counters)}

    # no loop events of its own: its state (and counters) once a second is enough for the view
    telemetry = telemetry_link(ep, net, "emulator", telemetry_state, interval_s=max(net.telemetry_interval_s, 1.0))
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
        if telemetry is not None:
            await telemetry.close()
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
    while not emulator.core.configured:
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
