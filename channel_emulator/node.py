"""The channel emulator as one sans-IO node: the RIS board, the sounder and the xy table behind
one endpoint.

A request becomes a core call at ``now``; the core's outcome becomes the reply, due when the
modelled hardware is done (``done_at``): at once with ``emulator.clock: emulated`` or when
nothing takes time, else from a timer at ``done_at``. The core serialises requests behind every
earlier one (``busy_until``), so replies leave in the order their requests were served.

- RIS endpoint: ``Apply`` -> (switching time) -> the configuration is shown -> ``Applied`` echoing it.
- Sounder endpoint: ``Measure`` -> (measurement time per reading) -> ``Readings`` from the signal
  model through the emulated sounder (noise keyed by position and measurement index, so a
  retransmitted request is answered from the reply cache and a repeated one gets the same noise),
  with the noise-free model power as ground truth.
- Positioner endpoint: ``Move`` -> (distance / speed) -> ``Arrived``.

After a start (or a crash and restart) the emulated RIS shows nothing the controller chose, so
``Measure`` is answered ``Nack(BUSY)`` until the first ``Apply``; :meth:`EmulatorNode.start`
greets the controller until it answers, so a controller that knew an earlier emulator pushes
its configuration again at once. Which peer may ask what (the controller drives the RIS, the UE
moves and measures) is the endpoint's ``SENDERS`` table, not the core's: it is about peers, not
physics.
"""

from __future__ import annotations

from ris_core.net.protocol import (
    Applied, Apply, Arrived, Hello, Measure, Move, Nack, NackCode, Readings, Role, RunStarted, StartRun, StatusReply,
    StatusRequest,
)
from ris_core.net.telemetry import endpoint_summary
from ris_core.node.base import Node
from ris_core.records.rundir import experiment_mismatch

from .core import EmulatorCore, Refusal, Refused
from .lanes import apply_everywhere, measure_at

__all__ = ["EmulatorNode", "NACK_OF_REFUSAL"]

# The Nack that answers each refusal of the core (at once: a refusal touches no hardware).
NACK_OF_REFUSAL = {
    Refusal.WRONG_ELEMENT_COUNT: NackCode.BAD_REQUEST,
    Refusal.STATE_OUT_OF_ALPHABET: NackCode.BAD_REQUEST,
    Refusal.NO_POSITION: NackCode.BAD_REQUEST,
    Refusal.NOT_CONFIGURED: NackCode.BUSY,  # the controller is on its way: retry later
    Refusal.OUT_OF_RANGE: NackCode.OUT_OF_RANGE,
}


class EmulatorNode(Node):
    role = Role.EMULATOR

    # what the emulator's rows depend on (a StartRun whose digests differ here is refused)
    EXPERIMENT = ("scenario", "scan", "sounder", "emulator")

    def __init__(self, link, core: EmulatorCore, *, controller_address=None, experiment: tuple | None = None,
                 lanes: dict | None = None, windows=None) -> None:
        """``lanes``: with several UEs, one core per UE instance (its position, its trajectory and
        time, its sounder), all showing the one RIS's configuration; None: ``core`` is UE 0's."""
        super().__init__(link)
        self.core = core
        self.lanes = lanes if lanes else {0: core}
        self.lanes_mode = bool(lanes)
        self.windows = windows  # time sharing: when each UE's sounder may measure
        self.controller_address = controller_address
        self.experiment = experiment  # this daemon's StartRun digests (None: nothing compared)
        self._due = 0  # replies waiting for their done_at, each on a timer of its own
        self._run_begun = False  # a UE's StartRun was accepted (time sharing's frame starts after it)

    @classmethod
    def from_config(cls, link, cfg, **kwargs) -> "EmulatorNode":
        return cls(link, EmulatorCore.from_config(cfg), **kwargs)

    # --- start: greet the controller -------------------------------------------------------------

    def start(self, now: float) -> None:
        """Say hello to the controller until it answers or has configured the RIS: a controller
        that knew an earlier emulator sees the new boot id and pushes its configuration again at
        once (without it, it would notice only on its next Apply)."""
        if self.controller_address is not None and not self.core.configured:
            self.request(self.controller_address, Hello(), now, self._greeted, peer_role=Role.CONTROLLER)

    def _greeted(self, reply, failure, now: float) -> None:
        if failure is not None:
            self.start(now)  # not up yet (its start configures the RIS), or still silent: again

    # --- serving ---------------------------------------------------------------------------------

    def on_request(self, request, now: float) -> None:
        msg = request.message
        if self.lanes_mode and type(msg) is Measure and request.instance in self.lanes:
            at = measure_at(self.lanes[request.instance], msg, now, self.windows, request.instance)
            if at > now:  # served when it starts, seeing what the RIS shows then (channel_emulator/lanes.py)
                self._due += 1
                self.set_timer(f"measure {self._due}", at, lambda t: self._serve(request, t))
                return
        self._serve(request, now)

    def _serve(self, request, now: float) -> None:
        reply, done_at = self.serve(request.message, now, request.instance)
        if done_at <= now or self.core.emulated_clock:
            # a continuous scan in emulated time: the core owns the clock, its done_at is its own
            # time; the reply goes at once and carries that time (Readings.time_s)
            self.link.send_reply(request, reply, now)
            return
        self._due += 1
        self.set_timer(f"reply {self._due}", done_at, lambda t: self.link.send_reply(request, reply, t))
        # the emulator knows when its hardware will be done: it says so at once (an Ack with the
        # service time), so the requester waits instead of resending (docs/protocol.md §7)
        self.link.acknowledge(request, done_at - request.received_at, now)

    def serve(self, msg, now: float, instance: int = 0):
        """``(reply, done_at)`` for one request: the core serves it at once, at ``now``, and the
        reply is due when the modelled hardware is done (``done_at``; ``now`` for a refusal).
        A UE's ``Measure`` and ``Move`` go to its own lane (``instance``)."""
        kind = type(msg)
        if kind is StatusRequest:
            return StatusReply(self.status()), now
        if kind is StartRun:
            differ = experiment_mismatch(self.experiment, msg.experiment, self.EXPERIMENT) if self.experiment else []
            if differ:
                return Nack(NackCode.WRONG_EXPERIMENT, f"its config differs from the ue-agent's in {', '.join(differ)}: "
                            "start every daemon with the same config"), now
            self._run_begun = True
            return RunStarted(msg.run_id, 0), now
        if kind is not Apply and kind is not Measure and kind is not Move:
            return Nack(NackCode.UNSUPPORTED, f"{kind.__name__} is not served here"), now
        core = self.core
        if kind is Apply and self.lanes_mode:
            return self._apply_everywhere(msg, now)
        if kind is not Apply and instance:
            core = self.lanes.get(instance)
            if core is None:
                return Nack(NackCode.BAD_REQUEST, f"no UE {instance} on this emulator"), now
        if kind is Apply:
            out = core.apply(msg.config_id, msg.states, now)
            if type(out) is Refused:
                return Nack(NACK_OF_REFUSAL[out.refusal], out.text), now
            # what the RIS now shows is what it was told: echo the Apply's states, packed as they came
            return Applied.echo(msg), out.done_at
        if kind is Measure:
            out = core.measure(msg.position_index, msg.measurement_index, msg.n_readings, now)
            if type(out) is Refused:
                return Nack(NACK_OF_REFUSAL[out.refusal], out.text), now
            return Readings(out.position_index, out.measurement_index, out.readings_dbm, out.truth_dbm,
                            out.time_s), out.done_at
        out = core.move(msg.position_index, msg.position_m, now)
        if type(out) is Refused:
            return Nack(NACK_OF_REFUSAL[out.refusal], out.text), now
        return Arrived(out.position_index, tuple(out.position_m.tolist()), out.done_at), out.done_at

    def _apply_everywhere(self, msg, now: float):
        refused, done = apply_everywhere(self.lanes, msg, now)
        if refused is not None:
            return Nack(NACK_OF_REFUSAL[refused.refusal], refused.text), now
        if self.windows is not None and self.windows.origin is None and self._run_begun:
            # the run's first configuration shows: the frame starts, as the controller's does (not at
            # the controller's own start, which shows its kept configuration before any UE is up)
            self.windows.origin = done
        return Applied.echo(msg), done

    # --- what it shows ---------------------------------------------------------------------------

    def status(self) -> dict:
        return {"daemon": "channel-emulator", **self.core.status(), "counters": dict(self.link.counters)}

    def telemetry_state(self) -> dict:
        st = self.core.status()
        return {"phase": st["state"], "config_id": st["config_id"], "position_m": st["position_m"],
                "counters": endpoint_summary(self.link.counters)}
