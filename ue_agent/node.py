"""The UE as one sans-IO node: its core, the controller, its devices and its timers.

The node runs the UE core's actions in order, each step after an exchange a continuation:

- ``MoveTo``: a ``Move`` to the channel emulator (an ``emulator`` positioner), else a
  :class:`~ris_core.node.commands.MoveUe` for the shell's positioner;
- ``TakeMeasurement``: a ``Measure`` to the emulator (an ``emulator`` power sensor: the request
  names the measurement, so its noise is keyed by it), else a ``ReadPower`` for the shell's sensor;
  how the measurement is timed is the scan's :class:`Pacing`;
- ``RequestAdaptation`` / ``ReportBit``: a ``Trigger`` / ``Feedback`` to the controller, one
  persistent transaction until ``network.peer_timeout_s`` (a retransmitted Feedback the controller
  already acted on is answered from its reply cache: a bit is credited exactly once), with a
  warning while it is silent; then a :class:`~ris_core.errors.DeviceError` naming it stops the node;
- ``RecordTrial``, ``RecordPosition``, ``RecordSample``: commands for the run's recorder.

Before the first action it starts the run at the controller (``StartRun``: the controller ends an
adaptation a crashed predecessor left running and answers once the RIS shows the run's initial
configuration, or the one kept after the last recorded position of a resumed run). When the
emulator restarts (a larger boot id) the UE may have lost its place: it moves there again before
it measures. A peer that restarts mid-scan is a run.json event.
"""

from __future__ import annotations

import enum
from collections import deque
from dataclasses import replace

from ris_core.errors import DeviceError, WrongExperiment
from ris_core.net.protocol import (
    Arrived, FinishReason, Invite, InviteReply, Measure, Move, Nack, NackCode, Readings, Role, RunStarted, StartRun,
    StatusReply, StatusRequest,
)
from ris_core.net.telemetry import endpoint_summary, num, states_text
from ris_core.node import loop
from ris_core.node.base import Node, device_error
from ris_core.node.commands import (
    KeptConfiguration, Log, MoveUe, PathDone, PositionAt, ReadPower, RecordPeerRestart, StartPath, Telemetry,
)
from ris_core.node.emulated import EmulatorDevice
from ris_core.node.translate import bits_per_element, ue_event, ue_request

from .core import Step

__all__ = ["UeNode", "Pacing", "PEER_NAMES"]

PEER_NAMES = {Role.EMULATOR: "channel-emulator", Role.CONTROLLER: "ris-controller"}
_PLACE_BATCH = 1000  # a table's rows waiting for its position reports, placed together


class Pacing(enum.Enum):
    """How a measurement is timed (the daemon picks it from the config and the drivers)."""

    STOP_AND_GO = "stop-and-go"  # at each position once the UE is there
    SENSOR = "sensor"  # continuous: the emulated sounder's clock paces the hold ticks and stamps them
    WALL = "wall"  # continuous, a real sensor: hold ticks on the shell's clock from the first measurement
    TABLE = "table"  # continuous on a table that follows its path: from the path's start, placed by its reports


class UeNode(Node):
    role = Role.UE

    def __init__(self, link, core, *, controller_address, peer_timeout_s: float, rto_s: float, run_id: int,
                 num_states: int, pacing: Pacing = Pacing.STOP_AND_GO, hold_period_s: float = 0.0,
                 emulator_address=None, sensor_emulated: bool = False, positioner_emulated: bool = False,
                 resume_states=None, path=None, telemetry: bool = False, experiment: tuple | None = None) -> None:
        super().__init__(link)
        self.core = core
        self.pacing = pacing
        self.hold_period_s = float(hold_period_s)
        self.controller_address = tuple(controller_address)
        self.peer_timeout_s = peer_timeout_s
        self.emulator = (EmulatorDevice(self, emulator_address, peer_timeout_s=peer_timeout_s, rto_s=rto_s)
                         if sensor_emulated or positioner_emulated else None)
        self.sensor_emulated, self.positioner_emulated = sensor_emulated, positioner_emulated
        self.run_id, self.num_states, self.resume_states = run_id, num_states, resume_states
        self.experiment = experiment  # StartRun's digests of this config's sections (None: not compared)
        self.path = path  # (waypoints_m, speed_m_s) of a table that follows it (Pacing.TABLE)
        self.path_plan = None
        self.telemetry = telemetry
        self.threshold = core.threshold_dbm
        self.counters = {"positions": 0, "controller_nacks": 0, "controller_silent": 0, "re_moves": 0,
                         "rows_without_position": 0}
        self.run_telemetry = {"kept_flips": 0, "reverted": 0}
        self.started_at = 0.0
        self.done = False  # the scan completed
        self._todo: deque = deque()
        self._waiting = False
        self._device_restarted = False
        self._last_move: loop.MoveTo | None = None
        self._silent: dict[type, object] = {}
        self._last_sample_t_s = 0.0
        self.last_sample_xy: tuple[float, float] | None = None
        self.unplaced: deque = deque()  # a table's samples (and kept rows after them) waiting for a position
        # several UEs on one RIS: which UE this is (the link's instance, the wire header's), and the
        # controller's invitation into a joint adaptation, answered once this UE has joined or ended
        self.instance = getattr(link, "instance", 0)
        self._invitation = None

    # --- start and end ---------------------------------------------------------------------------

    def start(self, now: float) -> None:
        """Start the run at the emulator (if it emulates a device here) and at the controller, each of
        which refuses a run whose experiment is not its own; then the table's path (if any), then
        the scan."""
        states = self.resume_states
        digests = {} if self.experiment is None else {"experiment": self.experiment}
        message = (StartRun(self.run_id, states, bits_per_element(self.num_states), **digests) if states is not None
                   else StartRun(self.run_id, **digests))
        self._waiting = True

        def at_controller(t: float) -> None:
            self._ask_controller(message, t, self._run_started)

        if self.emulator is None:
            at_controller(now)
            return

        def accepted(_reply, error, t: float) -> None:
            if error is not None:
                self._abort(error)
            else:
                at_controller(t)

        self.emulator.ask(StartRun(self.run_id, **digests), RunStarted, now, accepted)

    def _run_started(self, reply, now: float) -> None:
        if isinstance(reply, Nack) and reply.code == NackCode.WRONG_EXPERIMENT:  # a usage error: exit 2
            addr = self.controller_address
            self._abort(WrongExperiment(f"ris-controller at {addr[0]}:{addr[1]}: {reply.text}"))
            return
        if not isinstance(reply, RunStarted):
            self._abort(DeviceError(f"ris-controller refused the run: {reply!r}"))
            return
        self._keep(reply.states, now, initial=True)
        self.started_at = now
        if self.path is None:
            self._continue(self.core.start(), now)
            return
        waypoints, speed = self.path
        # the driver refuses (DeviceError, one line, before anything moves) a speed beyond the
        # table's maximum feed or one it never reaches between the corners with its acceleration
        self.command(lambda cid: StartPath(cid, waypoints, speed), self._path_started)

    def _path_started(self, result, error, now: float) -> None:
        if error is not None:
            self._abort(error)
            return
        plan, started_s = result
        self.path_plan, self.started_at = plan, started_s  # scan time 0 is when the path started
        self.emit(Log("info", "path_started", {
            "speed_m_s": self.path[1], "feed_mm_min": round(plan.feed_mm_min, 3),
            "planned_s": round(plan.duration_s, 3), "length_m": round(plan.length_mm / 1000.0, 4),
            "at_speed_share": round(plan.at_speed_share, 3)}))
        self._continue(self.core.start(), now)

    def _abort(self, error: BaseException) -> None:
        self._todo.clear()
        if isinstance(error, WrongExperiment):  # the daemons disagree on the experiment: one line, exit 2
            self.stop(2, error)
        else:
            self.stop(1, device_error(error))

    # --- the core's actions ----------------------------------------------------------------------

    def _continue(self, actions, now: float) -> None:
        self._waiting = False
        self._todo.extend(actions)
        self._step(now)

    def _step(self, now: float) -> None:
        todo, core = self._todo, self.core
        while todo and not self._waiting and self.stopped is None:
            act = todo.popleft()
            kind = type(act)
            # most frequent first: two measurements, a bit and a trace row per trial
            if kind is loop.TakeMeasurement:
                self._waiting = True
                self._measure(act, now)
            elif kind is loop.RecordSample:
                self._sample(act, now)
            elif kind is loop.ReportBit or kind is loop.RequestAdaptation:
                self._waiting = True
                self._ask_controller(ue_request(act), now, self._controller_reply)
                if self._invitation is not None and kind is loop.RequestAdaptation:
                    self._answer_invitation(now, act.adaptation_id)  # after the Trigger it names
            elif kind is loop.RecordTrial:
                self.emit(act)
                self.run_telemetry["reverted" if act.worse else "kept_flips"] += 1
                if self.telemetry:
                    event = ["trial", act.position_index, act.trial, act.label, 1 if act.worse else 0,
                             num(act.measured_dbm), num(act.reference_dbm)]
                    if self.pacing is not Pacing.STOP_AND_GO:  # a moving UE's trial: at its sample's scan time
                        event.append(self._last_sample_t_s)
                    self.emit(Telemetry(event))
            elif kind is loop.MoveTo:
                self._waiting = True
                self._move(act, now, lambda t, a=act: self._continue(core.handle(loop.PositionReached(a.position_index)), t))
            elif kind is loop.RecordPosition:
                self.emit(act)
                self.counters["positions"] += 1
                if self.telemetry:
                    self.emit(Telemetry(["position", act.position_index, num(act.measured_dbm),
                                         num(act.truth_dbm), act.trials]))
            elif kind is loop.ScanComplete:
                if self.unplaced:
                    self._waiting = True
                    self._place(now, self._complete)
                else:
                    self._complete(now)

    def _complete(self, now: float) -> None:
        self.done = True
        if self._invitation is not None:
            self._answer_invitation(now, 0)  # not joining: the controller stops waiting for this UE
        self.stop(0)

    def _invited(self, request, now: float) -> None:
        """Joint sharing (an ``Invite``, docs/protocol.md §4.7a): another UE asked for an
        adaptation, and every UE answers its trials. A UE that already asked answers at once with
        its Trigger's id, one whose scan is over with 0; else it joins at its next hold
        measurement (that measurement is its reference) and answers once its Trigger is sent."""
        core = self.core
        if self._invitation is not None:  # the controller gave up on the one waiting: it is answered
            self._answer_invitation(now, 0)
        if self.done or not hasattr(core, "invited") or core.step is Step.DONE:
            self.link.send_reply(request, InviteReply(0), now)
            return
        if core.step is Step.TRIGGERED:
            self.link.send_reply(request, InviteReply(core.adaptation_id), now)
            return
        core.invited = True
        self._invitation = request

    def _answer_invitation(self, now: float, adaptation_id: int) -> None:
        request, self._invitation = self._invitation, None
        self.link.send_reply(request, InviteReply(adaptation_id), now)

    # --- the controller --------------------------------------------------------------------------

    def _ask_controller(self, message, now: float, then) -> None:
        addr = self.controller_address

        def replied(ev, failure, t: float) -> None:
            if failure is not None:
                self._abort(DeviceError(f"ris-controller at {addr[0]}:{addr[1]} did not answer for "
                                        f"{self.peer_timeout_s:g} s"))
            else:
                then(ev.message, t)

        self.request(addr, message, now, replied, peer_role=Role.CONTROLLER, persist=True,
                     timeout_s=self.peer_timeout_s, on_silent=self._silent_logger(type(message)))

    def _silent_logger(self, kind: type):
        silent = self._silent.get(kind)
        if silent is None:
            addr, name = self.controller_address, kind.__name__

            def silent(waited_s: float) -> None:
                self.counters["controller_silent"] += 1
                self.emit(Log("warning", "peer_silent", {"peer": f"{addr[0]}:{addr[1]}", "request": name,
                                                         "waited_s": round(waited_s, 1)}))

            self._silent[kind] = silent
        return silent

    def _controller_reply(self, reply, now: float) -> None:
        core = self.core
        if isinstance(reply, Nack):
            # A refusal (stale, device error): the adaptation is over for us; measure what the RIS shows.
            self.counters["controller_nacks"] += 1
            self.emit(Log("warning", "controller_refused", {"reply": repr(reply)}))
            self._continue(core.handle(loop.AdaptationEnded(core.adaptation_id, core.trials, FinishReason.ABORTED)), now)
            return
        event = ue_event(reply)
        if type(event) is loop.AdaptationEnded and event.kept is not None:
            self._keep(event.kept, now)
        self._continue(core.handle(event), now)

    def _keep(self, states, now: float, *, initial: bool = False) -> None:
        cmd = KeptConfiguration(states, initial, self._last_sample_t_s, getattr(self.core, "tick", 0))
        if self.unplaced:
            self.unplaced.append(cmd)  # never ahead of the timeline rows it follows
        else:
            self.emit(cmd)
        if self.telemetry:  # the configuration this position keeps, for the live view
            self.emit(Telemetry(["kept", self.core.index, states_text(states)]))

    # --- moving ----------------------------------------------------------------------------------

    def _move(self, act: loop.MoveTo, now: float, then) -> None:
        self._last_move = act
        self._device_restarted = False
        if self.positioner_emulated:
            def arrived(reply, error, t: float) -> None:
                if error is None and reply.position_index != act.position_index:
                    error = DeviceError("channel-emulator arrived somewhere else")
                self._abort(error) if error is not None else then(t)

            self.emulator.ask(Move(act.position_index, act.position_m), Arrived, now, arrived)
        else:
            self.command(lambda cid: MoveUe(cid, act.position_index, act.position_m),
                         lambda _, error, t: self._abort(error) if error is not None else then(t))

    # --- measuring -------------------------------------------------------------------------------

    def _read(self, act: loop.TakeMeasurement, now: float, then, failed) -> None:
        """One measurement: ``then(readings, truth_dbm, sensor_time_s, issued_at, now)`` or ``failed(error, now)``."""
        if self.sensor_emulated:
            def readings(reply, error, t: float) -> None:
                if error is None and (reply.position_index != act.position_index
                                      or reply.measurement_index != act.measurement_index):
                    error = DeviceError("channel-emulator answered another measurement")
                if error is not None:
                    failed(error, t)
                else:
                    then(reply.readings_dbm, reply.truth_dbm, reply.time_s, now, t)

            self.emulator.ask(Measure(act.position_index, act.measurement_index, act.n), Readings, now, readings)
            return

        def read(result, error, t: float) -> None:
            if error is None and len(result[0]) != act.n:
                error = DeviceError(f"power sensor returned {len(result[0])} readings, asked for {act.n}")
            if error is not None:
                failed(error, t)
            else:
                then(tuple(result[0]), result[1], result[2], now, t)

        self.command(lambda cid: ReadPower(cid, act.n, act.position_index, act.measurement_index), read)

    def _measured(self, act, readings, truth_dbm: float, now: float, time_s: float = float("nan"),
                  path_done: bool | None = None) -> None:
        self._continue(self.core.handle(loop.PowerMeasured(act.position_index, act.measurement_index, tuple(readings),
                                                           truth_dbm, time_s, path_done)), now)

    def _measure(self, act: loop.TakeMeasurement, now: float) -> None:
        pacing = self.pacing
        if pacing is Pacing.STOP_AND_GO:
            self._take(act, now, 0)
        elif pacing is Pacing.SENSOR:
            self._read(act, now, lambda r, truth, time_s, t0, t: self._measured(act, r, truth, t, time_s),
                       lambda error, t: self._abort(error))
        else:
            if act.measurement_index == 0:
                if pacing is Pacing.WALL and act.position_index == 0:
                    self.started_at = now
                due = self.started_at + act.position_index * self.hold_period_s
                if due > now:  # wait for the hold tick
                    self.set_timer("hold", due, lambda t: self._timed(act, t))
                    return
            self._timed(act, now)

    def _timed(self, act: loop.TakeMeasurement, now: float) -> None:
        failed = lambda error, t: self._abort(error)  # noqa: E731
        if self.pacing is Pacing.WALL:
            scan_time_s = now - self.started_at
            self._read(act, now, lambda r, truth, _, t0, t: self._measured(act, r, truth, t, scan_time_s), failed)
            return

        # on the table's path: stamped at the middle of the read (the readings average over it), with
        # whether the table had arrived at the end before the read began
        def done(path_done, error, t: float) -> None:
            if error is not None:
                self._abort(error)
                return
            self._read(act, t, lambda r, truth, _, t0, t1: self._measured(
                act, r, truth, t1, 0.5 * (t0 + t1) - self.started_at, bool(path_done)), failed)

        self.command(PathDone, done)

    def _take(self, act: loop.TakeMeasurement, now: float, tries: int) -> None:
        """A stop-and-go measurement; a restarted emulator may have lost the UE's place: move there
        again before measuring (up to three times while it keeps failing)."""
        def failed(error, t: float) -> None:
            if self._device_restarted and tries < 3:
                self._take(act, t, tries + 1)
            else:
                self._abort(error)

        def read(t: float) -> None:
            self._read(act, t, lambda r, truth, _, t0, t1: self._measured(act, r, truth, t1), failed)

        if self._device_restarted and self._last_move is not None:
            self.counters["re_moves"] += 1
            self.emit(Log("warning", "device_restarted_moving_again", {"position_index": self._last_move.position_index}))
            self._move(self._last_move, now, read)
        else:
            read(now)

    # --- a continuous scan's samples ---------------------------------------------------------------

    def _sample(self, act: loop.RecordSample, now: float) -> None:
        self._last_sample_t_s = act.t_s
        where = act.position_m
        if self.telemetry:
            if where is not None:
                self.last_sample_xy = (where[0], where[1])
            self.emit(Telemetry(["sample", self.core.tick, act.t_s, None if where is None else where[0],
                                 None if where is None else where[1], act.phase, act.trial, num(act.measured_dbm),
                                 num(act.truth_dbm)]))
        if where is not None:
            self.emit(act)
            return
        self.unplaced.append(act)  # on the table's path: placed from its reports
        if len(self.unplaced) >= _PLACE_BATCH:
            self._waiting = True
            self._place(now, lambda t: self._continue((), t))

    def _place(self, now: float, then) -> None:
        """Record the rows waiting for a position, in order: where the table was at each row's
        instant, from its status reports. A failed report stops the node; the rows stay for the
        shell to place once the table is stopped (never at a made-up place)."""
        rows = self.unplaced
        while rows and type(rows[0]) is not loop.RecordSample:
            self.emit(rows.popleft())
        if not rows:
            then(now)
            return
        row = rows[0]

        def placed(where, error, t: float) -> None:
            if error is not None:
                self._abort(error)
                return
            rows.popleft()
            self.emit(replace(row, position_m=tuple(where)))
            self._place(t, then)

        self.command(lambda cid: PositionAt(cid, self.started_at + row.t_s), placed)

    # --- peers -----------------------------------------------------------------------------------

    def on_request(self, request, now: float) -> None:
        msg = request.message
        if type(msg) is Invite:  # only a controller may send one (protocol.SENDERS)
            self._invited(request, now)
        elif isinstance(msg, StatusRequest):
            self.link.send_reply(request, StatusReply(self.status() | {"counters": dict(self.link.counters)}), now)
        else:
            self.link.send_reply(request, Nack(NackCode.UNSUPPORTED, f"{type(msg).__name__} is not served here"), now)

    def on_peer_restarted(self, role: Role, boot_id: int, now: float) -> None:
        peer = PEER_NAMES.get(role)
        if peer is not None:
            # The run goes on, but what it measures after this may differ from an undisturbed run
            # (a controller that lost its kept configuration, an emulator that lost the UE's place):
            # run.json says so, and so does the summary at the end.
            self.emit(Log("warning", "peer_restarted", {"peer": peer, "boot_id": boot_id,
                                                        "position_index": self.core.index}))
            self.emit(RecordPeerRestart(peer, boot_id, self.core.index))
        if role == Role.EMULATOR:
            self._device_restarted = True  # the positioner may have lost the position

    # --- what it shows ---------------------------------------------------------------------------

    def hold_ticks(self) -> int:
        """A continuous scan's hold ticks along the path (its progress' total)."""
        return int(self.core.trajectory.duration_s / self.core.hold_period_s) + 1

    def ticks_done(self) -> int:
        # by scan time, as the progress line: the core's tick stands still while it adapts
        return min(self.hold_ticks(), int(self.core.last_time_s / self.core.hold_period_s))

    def telemetry_state(self) -> dict:
        """What the live view shows of the UE besides its events (each batch carries it)."""
        core, counters = self.core, self.core.counters
        common = {"threshold_dbm": self.threshold, "trial": core.trials, "trials": counters["trials"],
                  "adaptations": counters["triggers"], "controller_silent": self.counters["controller_silent"],
                  "counters": endpoint_summary(self.link.counters)}
        if self.pacing is Pacing.STOP_AND_GO:
            return {"step": core.step.value, "position_index": core.index, "positions_total": len(core.positions_m),
                    **common, "positions_recorded": self.counters["positions"]} | self.run_telemetry
        xy = self.last_sample_xy
        return {"scan_mode": "continuous", "step": core.step.value, "position_index": self.ticks_done(),
                "positions_total": self.hold_ticks(), "scan_time_s": core.last_time_s,
                "path_duration_s": core.trajectory.duration_s, "ue_x_m": None if xy is None else xy[0],
                "ue_y_m": None if xy is None else xy[1], "samples": counters["samples"], **common} | self.run_telemetry

    def status(self) -> dict:
        core = self.core
        return {"daemon": "ue-agent", "state": core.step.value, "position_index": core.index,
                "positions_total": len(core.positions_m), "trial": core.trials, "threshold_dbm": self.threshold,
                **self.counters, **core.counters}
