"""``ue-agent``: the UE core driving the scan through its positioner and power sensor drivers.

It moves the UE, measures, sends the trigger and one bit per trial to the controller, and records
``results.csv`` and ``trace.csv`` into ``--out``, written and fsynced in groups of positions within
100 ms (ue_agent/records.py: a position's trials before it, so the files always end at a complete
position). ``--out`` is a run directory (ris_core/records/rundir.py): locked before anything in
it is touched (a second agent exits 2), with a ``run.json`` manifest. Restarted with the same
``--out`` and the same run (same ``run_hash``), it resumes after the last recorded position, once
every record there is checked (ue_agent/resume.py: a record that does not hold is one line naming
file and line, exit 2, nothing rewritten); another run there is refused in one line, and
``--fresh`` moves it aside. A file that cannot be written is one line naming it (exit 74). It exits
0 when the scan is done; Ctrl-C stops it with 130 and one line saying the same command resumes
(SIGTERM, SIGHUP: 0), run.json ``interrupted``; a peer that restarts mid-scan goes into run.json's
``events`` and the summary.

Requests to the controller and the emulator are retried as one transaction until
``network.peer_timeout_s`` (a warning naming the address while the peer is silent), then the agent
exits 1 with a message naming it. At start it greets the controller, which ends an adaptation a
crashed predecessor left running; when the emulator restarts (a larger boot id) the UE moves to its
position again before measuring.

While it scans it shows positions n/N, trials, adaptations, rate and ETA: a line at the bottom of
a terminal, else a ``progress`` log event every ``--progress-s`` (ris_core/shell/progress.py).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import signal
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ris_core.config import THRESHOLD_DBM, Num, dump_config, option_type, source_of
from ris_core.shell.daemon import Network, common_arguments, run_daemon, running_loop_name
from ris_core.drivers import PathFollower, create_driver
from ris_core.errors import DeviceError
from ris_core.log import get_logger
from ris_core.node import loop
from ris_core.net.protocol import FinishReason, Nack, NackCode, Role, RunStarted, StartRun, StatusReply, StatusRequest
from ris_core.records.results import (
    KEPT_COLUMNS, KEPT_TIMELINE_COLUMNS, RESULT_COLUMNS, TRACE_COLUMNS, CsvAppender, ScanLines, read_rows, write_atomic, write_json_atomic,
)
from ris_core.records.rundir import RunDir, Status, run_id
from ris_core.model.scan import scan_positions
from ris_core.records.summary import add_mobility, format_summary, run_arrays, summarise
from ris_core.net.telemetry import Decimator, encode_states, num, states_text
from ris_core.shell.telemetry_link import endpoint_summary, recorded_positions, telemetry_link
from ris_core.node.translate import bits_per_element, ue_event, ue_request
from ris_core.shell.udp import PeerTimeout, UdpEndpoint

from ris_core.model.mobility import TIMELINE_COLUMNS, TimelineLines, Trajectory, is_continuous

from . import core as ue
from .mobile import MovingUeCore
from .records import PositionRecords
from .shell import _path_follower_class, _progress, _refuse_timed_path, _takes, events_line, timeline_arrays
from .resume import begin_run, prune_trace

log = get_logger("ue-agent")


class NothingRecorded(DeviceError):
    """The scan ended without recording it (run.json: ``failed``, exit 1)."""


_PEER_NAMES = {Role.EMULATOR: "channel-emulator", Role.CONTROLLER: "ris-controller"}


class Agent:
    def __init__(self, cfg, net: Network, ep: UdpEndpoint, sensor, positioner, core: ue.UeCore, out: Path,
                 strategy: str, append: bool, *, continuous: bool = False) -> None:
        self.cfg, self.net, self.ep = cfg, net, ep
        self.sensor, self.positioner = sensor, positioner
        self.core = core
        self.strategy = strategy
        self.threshold = core.threshold_dbm
        # a continuous scan records timeline.csv instead (open_timeline)
        self.results = None if continuous else CsvAppender(out / "results.csv", RESULT_COLUMNS, append=append)
        self.trace = None if continuous else CsvAppender(out / "trace.csv", TRACE_COLUMNS, append=append)
        # the configuration kept at each position, a row where it changed (KEPT_COLUMNS)
        # (a continuous scan's: by scan time, written after the timeline rows it follows)
        self.kept_log = CsvAppender(out / "kept.csv", KEPT_TIMELINE_COLUMNS if continuous else KEPT_COLUMNS,
                                    append=append)
        self._kept_logged: str | None = None
        self._kept_buffer: list[str] = []
        self._lines = ScanLines(strategy, self.threshold, core.positions_m)  # the simulator's format
        self._trials: list[loop.RecordTrial] = []  # this position's, written with it
        self._sensor_measure = getattr(sensor, "measure", None)
        self.counters = {"positions": 0, "controller_nacks": 0, "controller_silent": 0, "re_moves": 0}
        self.done = asyncio.Event()
        self.rundir: RunDir | None = None  # where peer restarts are recorded (run.json events)
        self.events: list[dict] = []  # this process's events, for the summary
        self.start_index = 0
        self._device_restarted = False
        self._last_move: loop.MoveTo | None = None
        self._silent: dict[type, object] = {}  # the controller-silent warning, per request type
        self.num_states = len(cfg["scenario"]["ris"]["alphabet"])
        self.run_id = 0
        self.resume_states = None  # the configuration to resume from (None: the run's initial one)
        self.kept = None  # the configuration the controller keeps now, as it told us
        self._kept_before = None  # ... and the one the current position was measured from
        self.kept_file: Path | None = out / "kept.json"
        self.records: PositionRecords | None = None  # a stop-and-go scan's, once the run's id is known
        self.trials_run = 0
        self.started_at = 0.0
        # a continuous scan: one timeline.csv row per measurement, written in batches
        self.timeline: CsvAppender | None = None
        self._timeline_lines: TimelineLines | None = None
        self._timeline_buffer: list[str] = []
        self._sensor_timed = getattr(sensor, "measure_timed", None)
        # a continuous scan on a table that follows the path itself (GRBL): where the UE was is
        # what the table reported, looked up for each row's instant before the row is written
        self.path: PathFollower | None = None
        self.path_waypoints_m = None
        self.path_speed_m_s = 0.0
        self.path_plan = None
        self._unplaced: list[loop.RecordSample] = []
        self.counters["rows_without_position"] = 0
        self.telemetry = None  # a TelemetryLink where network.monitor is set (the live view)
        self.run_telemetry = {"kept_flips": 0, "reverted": 0}  # this process's bits, the run's identity (serve)
        # a continuous scan's samples to the live view, decimated per batch (_telemetry_sample)
        self._last_sample_t_s = 0.0
        self._last_sample_xy: tuple[float, float] | None = None
        self._samples = Decimator()

    def open_timeline(self, out: Path, speed_m_s: float) -> None:
        self.timeline = CsvAppender(out / "timeline.csv", TIMELINE_COLUMNS)
        self._timeline_lines = TimelineLines(self.strategy, self.threshold, speed_m_s)

    def use_path(self, positioner: PathFollower, waypoints_m, speed_m_s: float) -> None:
        self.path, self.path_waypoints_m, self.path_speed_m_s = positioner, waypoints_m, float(speed_m_s)

    async def start_path(self) -> None:
        """Send the table off along the scan's waypoints; scan time 0 is when its path started.

        The driver refuses (``DeviceError``, one line, before anything moves) a speed beyond the
        table's maximum feed or one it never reaches between the corners with its acceleration."""
        plan = await self.path.start_path(self.path_waypoints_m, self.path_speed_m_s)
        self.path_plan = plan
        self.started_at = self.path.path_started_s
        log.info("path_started", speed_m_s=self.path_speed_m_s, feed_mm_min=round(plan.feed_mm_min, 3),
                 planned_s=round(plan.duration_s, 3), length_m=round(plan.length_mm / 1000.0, 4),
                 at_speed_share=round(plan.at_speed_share, 3))

    async def _measure_on_path(self, act: loop.TakeMeasurement) -> tuple[Sequence[float], float, float, bool]:
        """A measurement while the table follows its path: hold ticks paced from the path's start,
        stamped at the middle of the read (the readings average over it), with whether the table
        had arrived at the end before the read began (a failed path raises its DeviceError)."""
        loop_ = asyncio.get_running_loop()
        if act.measurement_index == 0:
            due = self.started_at + act.position_index * self.cfg["scan"]["hold_period_s"]
            if due > loop_.time():
                await asyncio.sleep(due - loop_.time())
        done = self.path.path_done()
        before = loop_.time()
        readings, truth = await self._measure(act)
        t = 0.5 * (before + loop_.time()) - self.started_at
        return readings, truth, t, done

    async def place_rows(self, *, budget_s: float | None = None) -> None:
        """Write the rows waiting for a position: where the table was at each row's instant,
        from its status reports (``position_at``; only a row later than the last report waits,
        for the next one). With ``budget_s`` (the scan ended badly, the table is stopped), rows
        not placed in time are dropped and counted: a row is never written at a made-up place."""
        rows = self._unplaced
        loop_ = asyncio.get_running_loop()
        deadline = None if budget_s is None else loop_.time() + budget_s
        lines = self._timeline_lines
        placed = 0
        try:
            for act in rows:
                try:
                    if deadline is None:
                        where = await self.path.position_at(self.started_at + act.t_s)
                    else:
                        async with asyncio.timeout(max(deadline - loop_.time(), 0.001)):
                            where = await self.path.position_at(self.started_at + act.t_s)
                except (DeviceError, asyncio.TimeoutError):
                    if deadline is None:
                        raise  # the rows stay, for stop_table to place once the table is stopped
                    dropped = len(rows) - placed
                    self.counters["rows_without_position"] += dropped
                    log.warning("timeline_rows_dropped", rows=dropped,
                                reason="no status report of the table for their time")
                    placed = len(rows)
                    break
                self._timeline_buffer.append(lines.line(act.t_s, where, act.phase, act.trial, act.truth_dbm,
                                                        act.measured_dbm))
                placed += 1
        finally:
            self._unplaced = rows[placed:]
            self.flush_timeline()

    async def stop_table(self) -> None:
        """The scan is over, well or not: stop the table first (after an error or Ctrl-C it must
        not drive on), then write the rows measured so far where its reports put them."""
        if self.path is None:
            return
        try:
            await self.path.stop_path()
        finally:
            if self._unplaced:
                with contextlib.suppress(Exception):
                    await self.place_rows(budget_s=2.0)

    def flush_timeline(self) -> None:
        if self.timeline is not None and self._timeline_buffer:
            self.timeline.append_text("".join(self._timeline_buffer))
            self._timeline_buffer = []
        if self._kept_buffer and not self._unplaced:  # never ahead of the rows it follows
            self.kept_log.append_text("".join(self._kept_buffer))
            self._kept_buffer = []

    def _keep_on_timeline(self) -> None:
        """A continuous scan's kept configuration, from the last measurement's scan time on."""
        text = encode_states(self.kept)
        if text != self._kept_logged:
            self._kept_buffer.append(f"{self._last_sample_t_s!r},{self.core.tick},{text}\n")
            self._kept_logged = text

    async def _measure_timed(self, act: loop.TakeMeasurement) -> tuple[Sequence[float], float, float]:
        """A continuous scan's measurement with its scan time: the emulator's (which paces the
        hold ticks itself), else the wall clock since the scan began, waiting for the hold tick."""
        if self._sensor_timed is not None:
            return await self._sensor_timed(act.n, act.position_index, act.measurement_index)
        loop_ = asyncio.get_running_loop()
        if act.measurement_index == 0:
            if act.position_index == 0:
                self.started_at = loop_.time()
            due = self.started_at + act.position_index * self.cfg["scan"]["hold_period_s"]
            if due > loop_.time():
                await asyncio.sleep(due - loop_.time())
        t = loop_.time() - self.started_at
        readings, truth = await self._measure(act)
        return readings, truth, t

    async def _ask_controller(self, message):
        """A request to the controller, retried with a warning while it is silent.

        One transaction until ``network.peer_timeout_s``: a retransmitted Feedback the controller
        has already acted on is answered from its reply cache, so a bit is credited exactly once
        (a fresh request would be refused as stale and end the adaptation early)."""
        addr = self.net.peers["controller"]
        silent = self._silent.get(type(message))
        if silent is None:
            request_name = type(message).__name__

            def silent(waited_s: float) -> None:
                self.counters["controller_silent"] += 1
                log.warning("peer_silent", peer=f"{addr[0]}:{addr[1]}", request=request_name,
                            waited_s=round(waited_s, 1))

            self._silent[type(message)] = silent
        try:
            reply = await self.ep.request(addr, message, persist=True, timeout_s=self.net.peer_timeout_s,
                                          peer_role=Role.CONTROLLER, on_silent=silent)
        except PeerTimeout:
            raise DeviceError(f"ris-controller at {addr[0]}:{addr[1]} did not answer for "
                              f"{self.net.peer_timeout_s:g} s") from None
        return reply.message

    async def start_run(self) -> None:
        """Tell the controller this run (re)starts before measuring anything.

        The controller ends an adaptation a crashed predecessor left running and starts from the
        run's seeded initial configuration (resuming: from the configuration kept after the last
        recorded position), and answers once the RIS shows it, so the first measurement is of it."""
        states = self.resume_states
        message = StartRun(self.run_id, states, bits_per_element(self.num_states)) if states is not None \
            else StartRun(self.run_id)
        reply = await self._ask_controller(message)
        if not isinstance(reply, RunStarted):
            raise DeviceError(f"ris-controller refused the run: {reply!r}")
        self.kept = self._kept_before = reply.states
        if self.timeline is not None:
            self._keep_on_timeline()
        if self.telemetry is not None:
            self.telemetry.add(["kept", self.core.index, states_text(reply.states)])

    def on_peer_restart(self, role: Role, boot_id: int) -> None:
        if role in _PEER_NAMES and self.rundir is not None:
            # The run goes on, but what it measures after this may differ from an undisturbed run
            # (a controller that lost its kept configuration, an emulator that lost the UE's place):
            # run.json says so, and so does the summary at the end.
            recorded = self.start_index + self.recorded
            log.warning("peer_restarted", peer=_PEER_NAMES[role], boot_id=boot_id, position_index=self.core.index)
            with contextlib.suppress(OSError):  # the records matter more than this note of them
                self.events.append(self.rundir.add_event("peer_restarted", peer=_PEER_NAMES[role], boot_id=boot_id,
                                                         position_index=self.core.index,
                                                         positions_recorded=recorded))
        if role == Role.EMULATOR:
            # The positioner may have lost the position (an emulator that restarted has none).
            self._device_restarted = True

    def _controller_reply(self, reply) -> list:
        if isinstance(reply, Nack):
            # A refusal (stale, device error): the adaptation is over for us; measure what the RIS shows.
            self.counters["controller_nacks"] += 1
            log.warning("controller_refused", reply=repr(reply))
            return self.core.handle(loop.AdaptationEnded(self.core.adaptation_id, self.core.trials, FinishReason.ABORTED))
        event = ue_event(reply)
        if type(event) is loop.AdaptationEnded and event.kept is not None:
            self.kept = event.kept
            if self.timeline is not None:
                self._keep_on_timeline()
            if self.telemetry is not None:  # the configuration this position keeps, for the live view
                self.telemetry.add(["kept", self.core.index, states_text(event.kept)])
        return self.core.handle(event)

    async def run(self) -> None:
        await self.start_run()
        self.started_at = asyncio.get_running_loop().time()
        if self.path is not None:
            await self.start_path()
        core = self.core
        todo = list(core.start())
        while todo:
            act = todo.pop(0)
            kind = type(act)
            # most frequent first: two measurements, a bit and a trace row per trial
            if kind is loop.TakeMeasurement:
                if self.path is not None:
                    readings, truth, t_s, done = await self._measure_on_path(act)
                    todo.extend(core.handle(loop.PowerMeasured(act.position_index, act.measurement_index,
                                                               tuple(readings), truth, t_s, done)))
                    continue
                if self.timeline is not None:
                    readings, truth, t_s = await self._measure_timed(act)
                    todo.extend(core.handle(loop.PowerMeasured(act.position_index, act.measurement_index,
                                                               tuple(readings), truth, t_s)))
                    continue
                readings, truth = await self._measure(act)
                todo.extend(core.handle(loop.PowerMeasured(act.position_index, act.measurement_index,
                                                           tuple(readings), truth)))
            elif kind is loop.RecordSample:
                self._last_sample_t_s = act.t_s
                if self.telemetry is not None:
                    self._telemetry_sample(act)
                if act.position_m is None:  # on the table's path: placed from its reports
                    self._unplaced.append(act)
                    if len(self._unplaced) >= 1000:
                        await self.place_rows()
                    continue
                self._timeline_buffer.append(self._timeline_lines.line(
                    act.t_s, act.position_m, act.phase, act.trial, act.truth_dbm, act.measured_dbm))
                if len(self._timeline_buffer) >= 1000:  # one write and fsync per 1000 rows
                    self.flush_timeline()
            elif kind is loop.ReportBit or kind is loop.RequestAdaptation:
                todo.extend(self._controller_reply(await self._ask_controller(ue_request(act))))
            elif kind is loop.RecordTrial:
                if self.timeline is None:  # a continuous scan's trials are timeline rows
                    self._trials.append(act)
                else:
                    self.trials_run += 1
                self.run_telemetry["reverted" if act.worse else "kept_flips"] += 1
                if self.telemetry is not None:
                    event = ["trial", act.position_index, act.trial, act.label, 1 if act.worse else 0,
                             num(act.measured_dbm), num(act.reference_dbm)]
                    if self.timeline is not None:  # a moving UE's trial: at the scan time of its sample
                        event.append(self._last_sample_t_s)
                    self.telemetry.add(event)
            elif kind is loop.MoveTo:
                await self._move(act)
                todo.extend(core.handle(loop.PositionReached(act.position_index)))
            elif kind is loop.RecordPosition:
                # written in groups, trace first: a position in results.csv always has its trials
                # on disk, and kept.json the configuration to resume from (ue_agent/records.py)
                trials, self._trials = self._trials, []
                self.trials_run += len(trials)
                before, self._kept_before = self._kept_before, self.kept
                self.records.add(act.position_index, "".join(map(self._lines.trial_line, trials)),
                                 self._lines.position_line(act), self.kept, before)
                self.counters["positions"] += 1
                if self.telemetry is not None:
                    self.telemetry.add(["position", act.position_index, num(act.measured_dbm), num(act.truth_dbm),
                                        act.trials])
            elif kind is loop.ScanComplete:
                if self._unplaced:
                    await self.place_rows()
                self.flush_timeline()
                if self.records is not None:
                    self.records.flush()
                self.done.set()
                return

    async def _move(self, act: loop.MoveTo) -> None:
        self._last_move = act
        self._device_restarted = False
        if _takes(self.positioner.move_to, "position_index"):
            await self.positioner.move_to(act.position_m, position_index=act.position_index)
        else:
            await self.positioner.move_to(act.position_m)

    async def _measure(self, act: loop.TakeMeasurement) -> tuple[Sequence[float], float]:
        measure = self._sensor_measure
        if measure is not None and not self._device_restarted:
            # the usual case straight to the driver (a coroutine frame less per measurement)
            try:
                return await measure(act.n, act.position_index, act.measurement_index)
            except DeviceError:
                if not self._device_restarted:
                    raise
        for _ in range(3):
            if self._device_restarted and self._last_move is not None:
                # Put the UE back where it is supposed to be before measuring there again.
                self.counters["re_moves"] += 1
                log.warning("device_restarted_moving_again", position_index=self._last_move.position_index)
                await self._move(self._last_move)
            try:
                return await self._measure_once(act)
            except DeviceError:
                if not self._device_restarted:
                    raise
        return await self._measure_once(act)

    async def _measure_once(self, act: loop.TakeMeasurement) -> tuple[Sequence[float], float]:
        measure = self._sensor_measure
        if measure is not None:
            return await measure(act.n, act.position_index, act.measurement_index)
        readings = await self.sensor.read_dbm(act.n)
        if len(readings) != act.n:
            raise DeviceError(f"power sensor returned {len(readings)} readings, asked for {act.n}")
        return list(readings), math.nan

    @property
    def recorded(self) -> int:
        """Positions this process has on disk (a stop-and-go scan's are written in groups)."""
        return self.records.written if self.records is not None else self.counters["positions"]

    def close(self) -> None:
        try:
            self.flush_timeline()  # the rows measured before a stop are kept
            if self.records is not None:
                self.records.flush()
        finally:
            if self.records is not None:
                self.records.close()  # the writer thread, once it has written what it holds
            for f in (self.results, self.trace, self.kept_log):
                if f is not None:
                    f.close()
            if self.timeline is not None:
                self.timeline.close()

    def _telemetry_sample(self, act: loop.RecordSample) -> None:
        """A timeline row for the live view: ``["sample", tick, t_s, x_m, y_m, phase, trial,
        measured_dbm, model_dbm]``, at most ``SAMPLES_PER_BATCH`` per batch (``Decimator``); the
        UE's latest position rides on every batch's state anyway."""
        where = act.position_m
        if where is not None:
            self._last_sample_xy = (where[0], where[1])
        if not self._samples.keep(self.telemetry.batcher.seq):
            return
        self.telemetry.add(["sample", self.core.tick, act.t_s, None if where is None else where[0],
                            None if where is None else where[1], act.phase, act.trial, num(act.measured_dbm),
                            num(act.truth_dbm)])

    def telemetry_state(self) -> dict:
        """What the live view shows of the UE besides its events (each batch carries it)."""
        core = self.core
        if isinstance(core, MovingUeCore):
            # a continuous scan: progress is the hold tick along the path, by scan time
            # (by scan time, as the progress line: the core's tick stands still while it adapts)
            xy = self._last_sample_xy
            total = int(core.trajectory.duration_s / core.hold_period_s) + 1
            return {"scan_mode": "continuous", "step": core.step.value,
                    "position_index": min(total, int(core.last_time_s / core.hold_period_s)), "positions_total": total,
                    "scan_time_s": core.last_time_s, "path_duration_s": core.trajectory.duration_s,
                    "ue_x_m": None if xy is None else xy[0], "ue_y_m": None if xy is None else xy[1],
                    "samples": core.counters["samples"], "threshold_dbm": self.threshold,
                    "trial": core.trials, "trials": core.counters["trials"],
                    "adaptations": core.counters["triggers"], "controller_silent": self.counters["controller_silent"],
                    "counters": endpoint_summary(self.ep.counters)} | self.run_telemetry
        return {"step": self.core.step.value, "position_index": self.core.index,
                "positions_total": len(self.core.positions_m), "threshold_dbm": self.threshold,
                "trial": self.core.trials, "trials": self.core.counters["trials"],
                "adaptations": self.core.counters["triggers"], "positions_recorded": self.counters["positions"],
                "controller_silent": self.counters["controller_silent"],
                "counters": endpoint_summary(self.ep.counters)} | self.run_telemetry

    def status(self) -> dict:
        return {"daemon": "ue-agent", "state": self.core.step.value, "position_index": self.core.index,
                "positions_total": len(self.core.positions_m), "trial": self.core.trials,
                "threshold_dbm": self.threshold, **self.counters, **self.core.counters}


async def serve(args, cfg, stop: asyncio.Event) -> int:
    net = Network.from_config(cfg, "ue_agent", args.peer)
    threshold = args.threshold_dbm if args.threshold_dbm is not None else cfg["experiment"]["thresholds_dbm"][0]
    strategy = cfg["controller"]["algorithm"]
    out = Path(args.out)
    positions = scan_positions(cfg)
    # The run directory's lock comes before anything in it is read or written: a second agent on
    # the same --out stops here (exit 2) and the first keeps its files.
    if is_continuous(cfg) and _path_follower_class(cfg):
        _refuse_timed_path(cfg)  # before the run directory is touched
    rundir = RunDir(out).lock(claim=False)  # claimed (its pid written) once the records hold
    ep = agent = None
    start = 0
    rundir.note = args.note  # run.json's note (a resume without --note keeps the one recorded)
    try:
        ep = await UdpEndpoint.create(*net.bind, Role.UE, key=net.key, require_auth=net.require_auth,
                                      policy=net.policy)
        # nothing in --out is written until its records are checked (a refused resume, exit 2)
        checked = begin_run(rundir, cfg, positions, threshold, fresh=args.fresh)
        if rundir.moved_to is not None:
            log.info("previous_run_moved", to=str(rundir.moved_to))
        continuous = is_continuous(cfg)
        start = checked.start
        if start:
            # (only where checked.unrecorded_trials: a torn last line the appender cuts off itself)
            dropped = prune_trace(out / "trace.csv", strategy, threshold, start) if checked.unrecorded_trials else 0
            log.info("resuming", after_position=start - 1, out=str(out), dropped_trace_rows=dropped)
        context = {"config": cfg, "endpoint": ep, "emulator_address": net.peers["emulator"], "network": net}
        sensor = create_driver("power_sensor", cfg["drivers"]["power_sensor"], source=source_of(cfg), context=context)
        positioner = create_driver("positioner", cfg["drivers"]["positioner"], source=source_of(cfg), context=context)
        # a continuous scan on a table that follows a path itself (GRBL): the table moves, the
        # model does not say where the UE is
        on_table = continuous and isinstance(positioner, PathFollower)
        if continuous:
            scan = cfg["scan"]
            if on_table:
                _refuse_timed_path(cfg)
            trajectory = Trajectory.from_config(cfg)
            core = MovingUeCore.from_config(trajectory, threshold, scan, table_path=on_table)
            speed = (round(trajectory.mean_speed_m_s, 6) if scan.get("trajectory_file") else float(scan["speed_m_s"]))
        else:
            core = ue.UeCore(positions, threshold, cfg["scan"]["repeats"], start_index=start)
        if not start:
            write_atomic(out / "config.yaml", dump_config(cfg))
        agent = Agent(cfg, net, ep, sensor, positioner, core, out, strategy, append=bool(start), continuous=continuous)
        if continuous:
            agent.open_timeline(out, speed)
        if on_table:
            agent.use_path(positioner, positions, speed)
        agent.run_id = run_id(rundir.manifest["run_hash"])  # what the controller starts the run from
        agent.resume_states = checked.states
        if not continuous:
            agent.records = PositionRecords(agent.trace, agent.results, agent.kept_log, agent.kept_file, agent.run_id)
        if checked.kept_row:  # the kept configuration of the last recorded position, which a crash took
            agent.kept_log.append_text(checked.kept_row)
        agent.rundir, agent.start_index = rundir, start
        ep.on_peer_restart = agent.on_peer_restart
        agent.run_telemetry |= {"run_hash": rundir.manifest["run_hash"], "out_dir": str(out), "algorithm": strategy}
        agent.telemetry = telemetry_link(ep, net, "ue_agent", agent.telemetry_state)
        if agent.telemetry is not None and start:  # a resumed run: the view shows the positions recorded before
            agent.telemetry.add_all(recorded_positions(out / "results.csv", positions, strategy, threshold, start))

        def handler(request):
            if isinstance(request.message, StatusRequest):
                return StatusReply(agent.status() | {"counters": ep.counters})
            return Nack(NackCode.UNSUPPORTED, f"{type(request.message).__name__} is not served here")

        ep.serve(handler, net.reply_address)
        host, port = ep.local_address
        log.info("started", bound=f"{host}:{port}", threshold_dbm=threshold, positions=len(positions),
                 start_index=start, out=str(out), boot_id=ep.boot_id, event_loop=running_loop_name())
        if args.threshold_dbm is None:
            # Not an error (a unit file may rely on the config), but never silent: the first of
            # several thresholds is rarely the one meant, and at -75 dBm almost nothing adapts.
            print(f"ue-agent: P_TS = {threshold:g} dBm, the first of experiment.thresholds_dbm in {source_of(cfg)} "
                  "(--threshold-dbm not given)", file=sys.stderr, flush=True)
        print(f"ue-agent listening on {host}:{port}", file=sys.stderr, flush=True)
        runner = asyncio.ensure_future(agent.run())
        stopper = asyncio.ensure_future(stop.wait())
        waiters = {runner, stopper}
        if agent.records is not None:  # a group that could not be written (the timer's): exit 74
            waiters.add(asyncio.ensure_future(agent.records.failed.wait()))
        with _progress(agent, args, start, len(positions)):
            done, _ = await asyncio.wait(waiters, return_when=asyncio.FIRST_COMPLETED)
        for waiter in waiters - {runner}:
            waiter.cancel()
        if agent.records is not None and agent.records.error is not None:
            runner.cancel()
            await asyncio.gather(runner, return_exceptions=True)
            raise agent.records.error
        if runner in done:
            runner.result()
            scan_s = asyncio.get_running_loop().time() - agent.started_at
            if continuous and core.counters["samples"] < 2:
                # the path "ended" at its first measurement: the emulator's clock is not this
                # scan's (it runs a stop-and-go config, or another scan): nothing was recorded
                raise NothingRecorded(f"the scan ended at its first measurement (scan time {core.last_time_s:g} s of a "
                                  f"{trajectory.duration_s:g} s path), so nothing was recorded: the channel-emulator at "
                                  f"{net.peers['emulator'][0]}:{net.peers['emulator'][1]} does not run this continuous "
                                  "scan; start it with the same config as the ue-agent")
            groups = {} if agent.records is None else {"record_groups": agent.records.groups,
                                                       "record_fsyncs": agent.records.fsyncs}
            log.info("scan_complete", positions=agent.counters["positions"], trials=agent.trials_run,
                     scan_s=round(scan_s, 6), out=str(out), counters={k: v for k, v in ep.counters.items() if v},
                     **groups)
            rundir.finish(Status.COMPLETE, positions_recorded=start + agent.counters["positions"],
                          positions_total=len(positions))
            # after the run is marked complete: summary.json is derived from results.csv (all of
            # it, a resumed run's earlier positions included), so a disk that fails here (one line,
            # exit 74) leaves the records and the complete run intact
            if continuous:
                summary = summarise(positions, {})
                # on a table the scan lasts as long as the table took (its last row)
                add_mobility(summary, {(strategy, float(threshold), speed): timeline_arrays(
                    read_rows(out / "timeline.csv"), 0.0 if on_table else trajectory.duration_s)})
                summary["trials"] = agent.trials_run
                # a table's path runs on the wall clock whatever the emulator's setting says
                summary["mobility"]["clock"] = "wall" if on_table else cfg["emulator"]["clock"]
            else:
                arrays = run_arrays(read_rows(out / "results.csv"), positions, strategy, float(threshold))
                summary = summarise(positions, {(strategy, float(threshold)): arrays})
                summary["trials"] = int(np.nansum(arrays["trials"]))
            summary["scan_time_s"] = round(scan_s, 3)
            summary["config"] = source_of(cfg)
            summary["mode"] = "ue-agent"
            summary["events"] = agent.events  # this process's: peers that restarted mid-scan
            write_json_atomic(out / "summary.json", summary)
            print(format_summary(summary), flush=True)
            if agent.events:
                print(events_line(agent.events), flush=True)
            return 0
        runner.cancel()
        await asyncio.gather(runner, return_exceptions=True)
        if agent.records is not None:
            agent.records.flush()  # the positions measured before the stop are kept
        recorded = start + agent.recorded
        sig = getattr(stop, "signal", None)
        name = sig.name if sig is not None else "stop"
        log.info("interrupted", recorded=agent.recorded, next_position=core.index, signal=name)
        with contextlib.suppress(OSError):
            rundir.add_event("stopped", signal=name, positions_recorded=recorded)
        rundir.finish(Status.INTERRUPTED, positions_recorded=recorded, positions_total=len(positions))
        # Ctrl-C is 130: the scan is not done, so `ue-agent ... && ris-testbed plot` must not go on.
        # SIGTERM and SIGHUP (a service manager's stop, a closed session) stop it cleanly with 0,
        # as they stop the other daemons: run.json says interrupted either way.
        again = ("run the same command again to resume" if not continuous else
                 "a continuous scan cannot resume: --fresh scans again")
        print(f"ue-agent: interrupted ({name}) after {recorded} of {len(positions)} positions; {out} keeps every "
              f"recorded one; {again}", file=sys.stderr, flush=True)
        return 130 if sig == signal.SIGINT else 0
    except BaseException as exc:
        if rundir.manifest is not None and rundir.manifest["status"] == Status.RUNNING:
            # a scan that recorded nothing is failed, never complete; anything else (a silent
            # peer, a full disk) leaves what it recorded, resumable: interrupted
            status = Status.FAILED if isinstance(exc, NothingRecorded) else Status.INTERRUPTED
            if agent is not None and agent.records is not None:
                with contextlib.suppress(Exception):  # what was measured, if the disk still takes it
                    agent.records.flush()
            with contextlib.suppress(Exception):  # best effort: the disk may be what failed
                rundir.finish(status, positions_total=len(positions),
                              positions_recorded=start + (agent.recorded if agent else 0))
        raise
    finally:
        if agent is not None and agent.telemetry is not None:
            await agent.telemetry.close()
        if agent is not None:
            try:
                await agent.stop_table()
                agent.close()
            finally:
                try:
                    await sensor.close()
                finally:
                    await positioner.close()
        if ep is not None:
            await ep.close()
        rundir.close()


_PROGRESS_S = Num(None, ge=0.05, le=86400)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ue-agent", description="UE agent: scan, measure, single-bit feedback.")
    common_arguments(p)
    p.add_argument("--threshold-dbm", type=option_type(THRESHOLD_DBM, "--threshold-dbm"), default=None,
                   help="P_TS (default: first of experiment.thresholds_dbm)")
    p.add_argument("--out", default="out/ue-agent", help="run directory: run.json, results.csv and trace.csv")
    p.add_argument("--fresh", action="store_true",
                   help="start a new run; a run already in --out is moved aside to <out>.<start time>")
    p.add_argument("--note", default=None, metavar="TEXT", help="a note on this run, kept in run.json "
                   "(`ris-testbed runs` lists it)")
    p.add_argument("--progress-s", type=option_type(_PROGRESS_S, "--progress-s"), default=10.0, metavar="S",
                   help="seconds between progress log lines when stderr is not a terminal (default 10)")
    return p


def main(argv: list[str] | None = None) -> int:
    return run_daemon("ue-agent", build_parser(), serve, argv, network_name="ue_agent")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
