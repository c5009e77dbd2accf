"""xy positioning table on a GRBL controller (github.com/gnea/grbl, "Grbl Interface Basics"),
USB serial, 115200 baud.

Commands used: the real-time status query ``?`` (no newline; answer ``<Idle|MPos:x,y,z|...>``
in Grbl 1.1, ``<Idle,MPos:x,y,z,WPos:x,y,z>`` in 0.9), ``$X`` (unlock after an alarm, only with
``unlock: true``), ``G21`` (millimetres) and ``G90`` (absolute) once per connection, then
``G0 X.. Y..`` per move (``G1 X.. Y.. F..`` when ``feed_mm_min`` is set). On every connection the
driver also reads ``$$`` for ``$13`` (report inches: every reported coordinate is then converted
from inches) and learns the work offset: ``MPos`` reports are work position + ``WCO``, and Grbl
sends ``WCO:`` only in the first report after a reset and then every 10th (30th while busy), so
a controller not reset by opening the port is polled with ``?`` until one carries it. (Not ``$#``:
WCO is Grbl's own sum of the active G54-G59 system, G92 and the tool length offset, which ``$#``
lists apart and ``$G`` would have to name.) Every line is answered
``ok`` or ``error:N``; ``ok`` only means "planned", so ``move_to`` then polls ``?`` until the state
is ``Idle`` at the target. ``ALARM:N`` messages and an ``Alarm`` state are errors. Opening the port
resets most Arduino boards, hence ``boot_s`` of grace before the first status report.

Continuous paths (``start_path``): ``$$`` once per connection for the table's limits ($11
junction deviation, $110-$112 max rate, $120-$122 acceleration), then one ``G1`` per straight run
at the feed for the speed, streamed by character counting (see ``RX_BUFFER_BYTES``) while ``?`` is
polled; ``position_now`` timestamps each status report with the host time its ``?`` was sent.
"""

from __future__ import annotations

import asyncio
import collections
import math
import re
from collections.abc import Callable, Sequence

import numpy as np

from ris_core.config import Bool, List, Num, Opt, SerialPort, Str, Vec
from ris_core.drivers import RECONNECT_ARGUMENTS, Arguments, DeviceError, DeviceTimeout
from ris_core.drivers.links import SerialLine
from ris_core.drivers.reconnect import ReconnectingDriver
from ris_core.drivers.grbl_planner import (  # noqa: F401 (re-exported: the planner was part of this module)
    GrblStatus, MotionBlock, PathPlan, PathRefused, TableLimits, axis_limited, combine_limits, interpolate,
    junction_speed_mm_s, parse_settings, parse_status, path_points_mm, plan_path, plan_profile, report_instant,
    table_mm, travel_per_axis)

__all__ = ["GrblPositioner", "GrblStatus", "parse_status", "MotionBlock", "PathPlan", "TableLimits",
           "plan_profile", "axis_limited", "junction_speed_mm_s", "parse_settings", "RX_BUFFER_BYTES"]

# Grbl's serial receive buffer (RX_BUFFER_SIZE in config.h, 128 on an ATmega328p). Streaming by
# character counting keeps the bytes sent but not yet answered by ``ok``/``error`` at most one
# less than this, so a line is never dropped for a full buffer while the planner is busy.
RX_BUFFER_BYTES = 128
# The most status reports without ``WCO:`` Grbl 1.1 sends in a row (REPORT_WCO_REFRESH_BUSY_COUNT
# in report.c; 10 when idle), plus one.
WCO_REPORTS_MAX = 31
MM_PER_INCH = 25.4
_PUSH = re.compile(r"\[.*\]")  # [MSG:...], [GC:...], [HLP:...] ...


class _PathRun:
    """A path being streamed: its plan, the bytes still to send, who waits for a status report."""

    def __init__(self, plan: PathPlan) -> None:
        self.plan = plan
        self.lines = [line.encode("ascii") + b"\n" for line in plan.gcode]
        self.t_start_s: float | None = None  # host time the first line was sent
        self.task: asyncio.Task | None = None
        # position_now callers: (first query number that may answer, future); a '?' sent before
        # the call may not, so that the report is fresh
        self.waiters: list[tuple[int, asyncio.Future]] = []
        self.queries = 0  # '?' sent during the path
        self.last: tuple[tuple[float, float, float], float, str] | None = None  # position, t, state
        self.finished = False
        self.error: BaseException | None = None
        self.stopping = False  # the path is stopping the table itself (it failed or was cancelled)
        self.max_in_flight = 0  # most bytes ever sent but not yet answered (for tests and logs)


class GrblPositioner(ReconnectingDriver):
    """Positioner for a GRBL-driven table.

    ``port``/``baudrate``; ``origin_m``: testbed coordinates of the table's work zero (so table mm
    = (position_m - origin_m) * 1000); ``axes``: ``XY`` (z must equal ``origin_m[2]``) or ``XYZ``;
    ``feed_mm_min``: feed rate (``G1``; default ``G0`` rapid moves); ``travel_mm``: refuse targets
    outside [0, travel] per axis; ``tolerance_mm``: arrival tolerance; ``timeout_s``: per answer;
    ``move_timeout_s``: per move; ``poll_interval_s``; ``boot_s``: grace after opening the port;
    ``unlock``: send ``$X`` when the controller starts in Alarm; ``reconnect_attempts``/
    ``reconnect_delay_s``.

    Continuous paths: ``max_feed_mm_min`` and ``accel_mm_s2`` are the table's limits per axis
    (the tighter of these and the controller's own $110-$112/$120-$122 applies; with
    ``read_settings: false`` only these), ``junction_deviation_mm`` overrides $11.
    """

    name = "grbl"
    ARGUMENTS = Arguments({
        "port": SerialPort(doc="serial device or pyserial URL"),
        "baudrate": Num(integer=True, gt=0, doc="Grbl's is 115200"),
        "timeout_s": Num(gt=0, doc="longest wait for an answer"),
        "origin_m": Vec(None, 3, doc="testbed coordinates of the table's work zero [x, y, z]"),
        "feed_mm_min": Opt(Num(gt=0), doc="feed rate of G1 moves (null: G0 rapid moves)"),
        "axes": Str(choices=("XY", "XYZ"), doc="XY: z must equal origin_m[2]"),
        "travel_mm": Opt(List(None, Num(gt=0)), doc="refuse targets outside [0, travel]"),
        "tolerance_mm": Num(gt=0, doc="arrival tolerance"),
        "move_timeout_s": Num(gt=0, doc="longest move"),
        "poll_interval_s": Num(gt=0, doc="status polling while moving"),
        "boot_s": Num(ge=0, doc="grace after opening the port"),
        "unlock": Bool(doc="send $X when the controller starts in Alarm"),
        "max_feed_mm_min": Opt(Num(gt=0), doc="the table's feed limit per axis (continuous paths)"),
        "accel_mm_s2": Opt(Num(gt=0), doc="the table's acceleration limit per axis"),
        "junction_deviation_mm": Opt(Num(gt=0), doc="overrides Grbl's $11"),
        "read_settings": Bool(doc="read $110-$112/$120-$122 and $11 from the controller"),
        **RECONNECT_ARGUMENTS,
    }, across=lambda a, given: travel_per_axis(a["travel_mm"], a["axes"]))

    def __init__(
        self,
        port: str,
        baudrate: int = 115200,
        timeout_s: float = 2.0,
        origin_m: Sequence[float] = (0.0, 0.0, 0.0),
        feed_mm_min: float | None = None,
        axes: str = "XY",
        travel_mm: Sequence[float] | None = None,
        tolerance_mm: float = 0.02,
        move_timeout_s: float = 120.0,
        poll_interval_s: float = 0.1,
        boot_s: float = 2.0,
        unlock: bool = False,
        reconnect_attempts: int = 3,
        reconnect_delay_s: float = 0.2,
        max_feed_mm_min: float | None = None,
        accel_mm_s2: float | None = None,
        junction_deviation_mm: float | None = None,
        read_settings: bool = True,
    ) -> None:
        a = self.ARGUMENTS.check(locals())  # the parameters, by the one declaration config --check uses
        super().__init__(reconnect_attempts=a["reconnect_attempts"], reconnect_delay_s=a["reconnect_delay_s"])
        self.port, self.baudrate, self.timeout_s = a["port"], a["baudrate"], a["timeout_s"]
        self.origin_m = np.array(a["origin_m"])
        self.feed_mm_min, self.axes, self.travel_mm = a["feed_mm_min"], a["axes"], a["travel_mm"]
        self.tolerance_mm, self.move_timeout_s = a["tolerance_mm"], a["move_timeout_s"]
        self.poll_interval_s, self.boot_s, self.unlock = a["poll_interval_s"], a["boot_s"], a["unlock"]
        self.max_feed_mm_min, self.accel_mm_s2 = a["max_feed_mm_min"], a["accel_mm_s2"]
        self.junction_deviation_mm, self.read_settings = a["junction_deviation_mm"], a["read_settings"]
        self._settings: dict[int, float] = {}
        self._settings_connection = 0  # the connection the settings were read on
        self._path: _PathRun | None = None
        # host clock of the timestamps position_now gives (default: the event loop's); a program
        # that runs on another time base (or a test sharing a fake table's clock) sets this
        self.clock: Callable[[], float] | None = None
        self._status_bytes = 40
        # (host time s, testbed position m) of recent status reports, for position_at
        self.reports: collections.deque[tuple[float, tuple[float, float, float]]] = collections.deque(maxlen=4096)
        self._report_event: asyncio.Event | None = None
        self.where = f"{self.name} on {self.port}"
        # public: a test may put a MemoryLink there before the first call
        self.link = SerialLine(self.port, self.baudrate, self.where)
        self._wco: tuple[float, float, float] | None = None  # as reported (inches with $13=1)
        self._mm_per_unit = 1.0  # of reported coordinates: 25.4 with $13=1
        self.last_status: GrblStatus | None = None  # as reported

    # --- link ------------------------------------------------------------------------------------

    async def _connect(self) -> None:
        self._wco = None  # another connection: perhaps another controller, or reset meanwhile
        self._mm_per_unit = 1.0
        await self.link.open()
        await self.link.discard_input()
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.boot_s + self.timeout_s
        status = None
        while status is None:
            remaining = deadline - loop.time()
            if remaining <= 0:
                raise self._error(f"no status report within {self.boot_s + self.timeout_s:g} s", DeviceTimeout)
            await self.link.write(b"?")
            try:
                status = await self._next_status(min(0.25, remaining))
            except DeviceTimeout:
                continue
        while status.state == "Hold" and status.sub == 1 and loop.time() < deadline:  # still braking
            await asyncio.sleep(0.05)
            await self.link.write(b"?")
            status = await self._next_status(self.timeout_s)
        if status.state == "Hold":
            # Left holding (a path stopped without its reset): the planner still holds the rest of
            # that path, which '~' would resume. Reset to flush it; stopped, GRBL keeps its position.
            await self.link.write(b"\x18")
            status = None
            while status is None:
                remaining = deadline - loop.time()
                if remaining <= 0:
                    raise self._error("no status report after resetting a held controller", DeviceTimeout)
                await asyncio.sleep(min(0.05, remaining))
                await self.link.write(b"?")
                try:
                    status = await self._next_status(min(0.25, max(remaining, 0.01)))
                except DeviceTimeout:
                    continue
        if status.state == "Alarm":
            if not self.unlock:
                raise self._error("controller is in Alarm (home it with $H, or set unlock: true)")
            await self._command("$X")
        # $13=1 reports in inches; G-code stays in mm (G21), so only what is read is converted.
        self._settings = await self._read_settings()
        self._settings_connection = self.connects + 1  # this connection's number once it is up
        self._mm_per_unit = MM_PER_INCH if self._settings.get(13) == 1 else 1.0
        reports = 1
        while status.wpos_mm is None and self._wco is None:
            if reports >= WCO_REPORTS_MAX:
                raise self._error(f"no work offset (WCO:) in {reports} status reports reporting MPos: "
                                  "set $10=0 so that Grbl reports work positions")
            await self.link.write(b"?")
            status = await self._next_status(self.timeout_s)
            reports += 1
        await self._command("G21")
        await self._command("G90")

    async def _disconnect(self) -> None:
        await self.link.close()

    def _check_line(self, line: str, context: str) -> None:
        """Raise for lines that are errors whatever we wait for; ignore push messages."""
        if line.startswith("ALARM:"):
            raise self._error(f"{line} while {context}")
        if line.startswith("Grbl"):
            raise self._error(f"controller restarted ({line!r}) while {context}")

    async def _read_text(self, timeout_s: float, what: str = "") -> str:
        raw = await self.link.readline(timeout_s, what=what)
        try:
            return raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise self._error(f"answer is not text: {raw[:80]!r}") from None

    async def _line_before(self, deadline: float, what: str, failure: str) -> str:
        """The next line, read by loop time ``deadline``; a timeout is one ``DeviceTimeout`` that
        names the whole wait (``failure``), not the part of it left for this read."""
        remaining = deadline - asyncio.get_running_loop().time()
        if remaining <= 0:
            raise self._error(failure, DeviceTimeout)
        try:
            return await self._read_text(remaining, what)
        except DeviceTimeout as exc:
            if not getattr(exc, "detail", "").startswith("no answer"):
                raise
            raise self._error(failure, DeviceTimeout) from None

    async def _next_status(self, timeout_s: float) -> GrblStatus:
        """The next status report, skipping ``ok`` and push messages."""
        deadline = asyncio.get_running_loop().time() + timeout_s
        while True:
            line = await self._line_before(deadline, "'?'", f"no status report within {timeout_s:g} s")
            if line.startswith("<"):
                status = self._take_status(line)
                self._status_bytes = len(line) + 2
                return status
            if line.startswith("ALARM:"):
                raise self._error(f"{line} while waiting for a status report")
            if line in ("", "ok") or _PUSH.fullmatch(line) or line.startswith("Grbl"):
                continue  # banner after the boot reset, a late ok, [MSG:...]
            raise self._error(f"unexpected answer to '?': {line[:80]!r}")

    async def _command(self, text: str) -> None:
        """Send one line; return on ``ok``, raise on ``error:N``."""
        await self.link.write(text.encode("ascii") + b"\n")
        deadline = asyncio.get_running_loop().time() + self.timeout_s
        while True:
            line = await self._line_before(deadline, repr(text), f"no answer to {text!r} within {self.timeout_s:g} s")
            if line == "ok":
                return
            if line.startswith("error:"):
                raise self._error(f"{text!r} refused: {line}")
            if line.startswith("<") or line == "" or _PUSH.fullmatch(line):
                continue
            self._check_line(line, f"waiting for the answer to {text!r}")
            raise self._error(f"unexpected answer to {text!r}: {line[:80]!r}")

    def _take_status(self, line: str) -> GrblStatus:
        try:
            status = parse_status(line)
        except ValueError as exc:
            raise self._error(f"bad status report ({exc}): {line[:80]!r}") from None
        if status.wco_mm is not None:
            self._wco = status.wco_mm
        self.last_status = status
        return status

    def _work_mm(self, status: GrblStatus) -> np.ndarray:
        if status.wpos_mm is not None:
            return np.array(status.wpos_mm) * self._mm_per_unit
        if self._wco is None:  # _connect waits for one, so only a report of a stale connection
            raise self._error("work offset (WCO:) not known yet")
        return (np.array(status.mpos_mm) - np.array(self._wco)) * self._mm_per_unit

    # --- Positioner ------------------------------------------------------------------------------

    def target_mm(self, position_m: Sequence[float]) -> np.ndarray:
        """Table coordinates (mm, one per axis in ``axes``) of a testbed position."""
        try:
            return table_mm(position_m, self.origin_m, axes=self.axes, tolerance_mm=self.tolerance_mm,
                            travel_mm=self.travel_mm)
        except PathRefused as exc:
            raise self._error(str(exc)) from None

    async def move_to(self, position_m: tuple[float, float, float]) -> None:
        """Move to ``position_m`` and return once the controller is Idle there."""
        self._refuse_while_path("move_to")
        target = self.target_mm(position_m)
        words = " ".join(f"{a}{v:.3f}" for a, v in zip(self.axes, target))
        gcode = f"G0 {words}" if self.feed_mm_min is None else f"G1 {words} F{self.feed_mm_min:g}"

        async def op() -> None:
            await self._command(gcode)
            loop = asyncio.get_running_loop()
            deadline = loop.time() + self.move_timeout_s
            while True:
                await self.link.write(b"?")
                status = await self._next_status(self.timeout_s)
                if status.state in ("Alarm", "Door"):
                    raise self._error(f"controller entered {status.state} during the move to {words}")
                here = self._work_mm(status)[: len(self.axes)]
                if status.state == "Idle" and np.all(np.abs(here - target) <= self.tolerance_mm):
                    return
                if loop.time() >= deadline:
                    raise self._error(f"did not reach {words} within {self.move_timeout_s:g} s "
                                      f"(state {status.state}, at {', '.join(f'{v:.3f}' for v in here)} mm)",
                                      DeviceTimeout)
                await asyncio.sleep(self.poll_interval_s)

        await self._call(op)

    def _testbed_m(self, status: GrblStatus) -> tuple[float, float, float]:
        mm = self._work_mm(status)
        out = self.origin_m.copy()
        out[: len(self.axes)] += mm[: len(self.axes)] / 1000.0
        return tuple(float(v) for v in out)

    async def position_m(self) -> tuple[float, float, float]:
        """Where the table is now, in testbed coordinates (asks ``?``)."""
        return (await self.position_now())[0]

    async def position_now(self) -> tuple[tuple[float, float, float], float]:
        """(testbed position in metres, host time in s) from a fresh status report.

        The time is on the event loop's clock (``loop.time()``, monotonic; ``clock`` if set).
        Grbl picks the ``?`` out of the stream as it arrives and generates the report "within
        ~5-20 milliseconds" (Grbl interface docs), from its step counters of that moment; the
        answer then takes (bytes x 10 / baud) on the wire, ~3.5 ms at 115200 baud. So the position
        belongs to an instant between the ``?`` and the arrival less that transmission time; the
        stamp is the middle of that window (off by at most half of it: a few ms on an idle
        controller, ~10 ms on a busy one, 5 mm at 0.5 m/s). During a path the streaming task owns
        the link, sends a ``?`` after your call and hands you its answer (one already on its way
        when you call is not fresh enough and does not count). Grbl's docs recommend ``?`` at no more than 5 Hz (10 Hz possible):
        to stamp many measurements, use ``position_at``.
        """
        loop = asyncio.get_running_loop()
        run = self._path
        if run is not None and not run.finished and run.error is None:
            fut = loop.create_future()
            run.waiters.append((run.queries + 1, fut))
            try:
                async with asyncio.timeout(self.timeout_s + 0.5):
                    return await fut
            except asyncio.TimeoutError:
                raise self._error(f"no status report within {self.timeout_s:g} s", DeviceTimeout) from None

        async def op() -> tuple[GrblStatus, float]:
            before = self._now()
            await self.link.write(b"?")
            sent = 0.5 * (before + self._now())
            status = await self._next_status(self.timeout_s)
            return status, report_instant(self.baudrate, sent, self._now(), self._status_bytes)

        status, t_s = await self._call(op)
        position = self._testbed_m(status)
        self._record(t_s, position)
        return position, t_s

    def _record(self, t_s: float, position: tuple[float, float, float]) -> None:
        if not self.reports or t_s >= self.reports[-1][0]:
            self.reports.append((t_s, position))
        if self._report_event is not None:
            self._report_event.set()

    async def position_at(self, t_s: float) -> tuple[float, float, float]:
        """Where the table was at host time ``t_s`` (the clock of ``position_now``): linear between
        the two status reports around it, waiting for the next report if ``t_s`` is later than
        the last (during a path the streaming task polls every ``poll_interval_s``; otherwise this
        asks). Between reports 0.1 s apart, the error of the straight line is at most
        a x (0.1 s)^2 / 8 while accelerating (1.25 mm at 1000 mm/s^2) and none at constant speed,
        so a sensor measuring every few ms can stamp each reading without a ``?`` each."""
        if isinstance(t_s, bool) or not isinstance(t_s, (int, float)) or not math.isfinite(t_s):
            raise self._error(f"time must be a finite number of seconds, got {t_s!r}")
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.timeout_s + self.poll_interval_s + 0.5
        while not self.reports or self.reports[-1][0] < t_s:
            run = self._path
            if run is None or run.finished or run.error is not None:
                await self.position_now()
                if self.reports[-1][0] < t_s:  # asked about the future
                    raise self._error(f"no status report at or after t = {t_s:.6f} s yet")
                break
            if self._report_event is None:
                self._report_event = asyncio.Event()
            self._report_event.clear()
            remaining = deadline - loop.time()
            if remaining <= 0:
                raise self._error(f"no status report after t = {t_s:.6f} s within the timeout", DeviceTimeout)
            try:
                async with asyncio.timeout(remaining):
                    await self._report_event.wait()
            except asyncio.TimeoutError:
                continue
            if run.error is not None:
                raise run.error
        if t_s < self.reports[0][0]:
            raise self._error(f"t = {t_s:.6f} s is older than the oldest status report kept "
                              f"({self.reports[0][0]:.6f} s)")
        return interpolate(self.reports, t_s)

    # --- continuous paths ------------------------------------------------------------------------

    def _now(self) -> float:
        return self.clock() if self.clock is not None else asyncio.get_running_loop().time()

    def _refuse_while_path(self, what: str) -> None:
        if self._path is not None and not self._path.finished and self._path.error is None:
            raise self._error(f"cannot {what} while a path is running (wait_path() or stop_path() first)")

    async def table_limits(self) -> TableLimits:
        """The table's limits: the configured ones, tightened by the controller's ``$$``."""
        if self.read_settings:
            async def op() -> dict[int, float]:
                if self._settings_connection != self.connects:
                    self._settings = await self._read_settings()
                    self._settings_connection = self.connects
                return self._settings

            settings = await self._call(op)
        else:
            settings = {}
        return combine_limits(settings, max_feed_mm_min=self.max_feed_mm_min, accel_mm_s2=self.accel_mm_s2,
                              junction_deviation_mm=self.junction_deviation_mm)

    async def _read_settings(self) -> dict[int, float]:
        """``$$``: every setting as ``$N=value``, then ``ok``; ``{}`` if the controller refuses."""
        await self.link.write(b"$$\n")
        deadline = asyncio.get_running_loop().time() + self.timeout_s
        lines = []
        while True:
            line = await self._line_before(deadline, "'$$'", f"no answer to '$$' within {self.timeout_s:g} s")
            if line == "ok":
                return parse_settings(lines)
            if line.startswith("error:"):
                return {}
            if line.startswith("$"):
                lines.append(line)
                continue
            if line.startswith("<") or line == "" or _PUSH.fullmatch(line):
                continue
            self._check_line(line, "reading the settings ($$)")
            raise self._error(f"unexpected answer to '$$': {line[:80]!r}")

    def _path_points_mm(self, waypoints_m) -> np.ndarray:
        try:
            return path_points_mm(waypoints_m, self.origin_m, axes=self.axes, tolerance_mm=self.tolerance_mm,
                                  travel_mm=self.travel_mm)
        except PathRefused as exc:
            raise self._error(str(exc)) from None

    def plan_path(self, waypoints_m, speed_m_s: float, limits: TableLimits) -> PathPlan:
        """The G-code and predicted motion for ``waypoints_m`` at ``speed_m_s``; ``DeviceError``
        (one line) for a speed the table cannot do. No I/O (grbl_planner.plan_path)."""
        if isinstance(speed_m_s, bool) or not isinstance(speed_m_s, (int, float)) or not (
                math.isfinite(speed_m_s) and speed_m_s > 0):
            raise self._error(f"path speed must be a positive number of m/s, got {speed_m_s!r}")
        try:
            return plan_path(self._path_points_mm(waypoints_m), float(speed_m_s), limits, axes=self.axes,
                             origin_m=self.origin_m)
        except PathRefused as exc:
            raise self._error(str(exc)) from None

    async def start_path(self, waypoints_m, speed_m_s: float) -> PathPlan:
        """Go to the first waypoint, then follow the rest at ``speed_m_s`` without stopping.

        Returns once the first lines are sent (the table is moving), with the plan: ``gcode`` and
        the predicted motion. ``DeviceError`` (one line, before anything moves) for waypoints out
        of reach or a speed the table cannot do. Then poll ``position_now()``; ``path_done()`` says
        when it has arrived, ``wait_path()`` waits for that, ``stop_path()`` stops it early.
        """
        self._refuse_while_path("start a path")
        self._path_points_mm(waypoints_m)  # checked before any I/O
        limits = await self.table_limits()
        plan = self.plan_path(waypoints_m, speed_m_s, limits)
        first = np.asarray(waypoints_m, dtype=float)[0]
        await self.move_to(tuple(float(v) for v in first))
        run = _PathRun(plan)
        loop = asyncio.get_running_loop()
        started = loop.create_future()
        self._path = run
        run.task = asyncio.create_task(self._run_path(run, started))
        await started
        return plan

    @property
    def path_started_s(self) -> float | None:
        """Host time (the clock of ``position_now``) at which the path's first lines went out; GRBL
        starts moving as it plans the first of them. ``None`` before a path has started."""
        run = self._path
        return None if run is None else run.t_start_s

    def path_done(self) -> bool:
        """True once the table is Idle at the end of the path (or no path was started); raises the
        ``DeviceError`` that stopped the path, if one did."""
        run = self._path
        if run is None:
            return True
        if run.error is not None:
            raise run.error
        return run.finished

    async def wait_path(self) -> PathPlan | None:
        """Wait until the path is done; ``DeviceError`` if it failed."""
        run = self._path
        if run is None:
            return None
        if run.task is not None:
            await asyncio.shield(run.task)
        self.path_done()
        return run.plan

    async def stop_path(self) -> None:
        """Stop a running path: feed hold (``!``, the table brakes along the path), then a soft
        reset (Ctrl-X) to flush what is still planned; the next call sets the controller up again."""
        run = self._path
        if run is None or run.task is None or run.task.done():
            return
        if not run.stopping:
            # A path that already failed is stopping the table itself: cancelling it now would cut
            # that short between the feed hold and the reset, and leave the table driving on.
            run.task.cancel()
        try:
            await run.task
        except asyncio.CancelledError:
            pass
        self._path = None  # stopped on purpose: nothing is running, nothing failed

    async def close(self) -> None:
        await self.stop_path()
        await super().close()

    async def _run_path(self, run: _PathRun, started: asyncio.Future) -> None:
        async with self._get_lock():
            try:
                await self._stream(run, started)
                run.finished = True
            except asyncio.CancelledError:
                run.error, run.stopping = self._error("path stopped"), True
                await self._stop_motion(run)
                raise
            except DeviceError as exc:
                run.error, run.stopping = exc, True
                await self._stop_motion(run)
            except Exception as exc:  # an OS or pyserial error not mapped: the same, one line
                run.error, run.stopping = self._error(f"{type(exc).__name__}: {exc}"), True
                await self._stop_motion(run)
            finally:
                for _, w in run.waiters:
                    if not w.done():
                        if run.last is not None and run.error is None:
                            w.set_result(run.last[:2])
                        else:
                            w.set_exception(run.error or self._error("path ended"))
                run.waiters.clear()
                if self._report_event is not None:
                    self._report_event.set()
                if not started.done():
                    if run.error is not None:
                        started.set_exception(run.error)
                    else:
                        started.set_result(None)

    async def _stop_motion(self, run: _PathRun | None = None) -> None:
        """Best effort: feed hold, wait until held, soft reset, forget the link. A reset while
        the table still moves costs GRBL its position (it raises an alarm), so it waits for the
        hold; if it cannot tell (no sensible answer), it waits as long as braking can take."""
        loop = asyncio.get_running_loop()
        try:
            if not self.link.is_open:
                return
            await self.link.write(b"!")
            held = False
            try:
                deadline = loop.time() + self.move_timeout_s
                while loop.time() < deadline:
                    await self.link.write(b"?")
                    status = await self._next_status(self.timeout_s)
                    if status.state in ("Idle", "Alarm") or (status.state == "Hold" and status.sub != 1):
                        held = True  # stopped (Hold:0; Grbl 0.9 has no sub-state)
                        break
                    await asyncio.sleep(self.poll_interval_s)
            except Exception:
                pass
            if not held and run is not None and run.plan.blocks:
                brake_s = max(b.cruise_mm_s / b.accel_mm_s2 for b in run.plan.blocks)
                await asyncio.sleep(min(brake_s, self.move_timeout_s))
            await self.link.write(b"\x18")
        except Exception:
            pass
        finally:
            await self._drop()

    async def _stream(self, run: _PathRun, started: asyncio.Future) -> None:
        """Send the path by character counting while polling ``?``; return when Idle at its end."""
        loop = asyncio.get_running_loop()
        lines, n = run.lines, len(run.lines)
        end_mm = run.plan.points_mm[-1][: len(self.axes)]
        sent = acked = 0
        in_flight: collections.deque[int] = collections.deque()
        buf = bytearray()
        query_t: float | None = None  # host time (self.clock) of the '?' on its way
        query_sent = 0.0  # the same on the loop's clock, for the timeout
        next_poll = loop.time()
        read_s = min(self.poll_interval_s, 0.01)
        deadline = math.inf
        where_mm = "?"
        state = "?"
        while True:
            chunk = bytearray()
            while sent < n and sum(in_flight) + len(lines[sent]) <= RX_BUFFER_BYTES - 1:
                chunk += lines[sent]
                in_flight.append(len(lines[sent]))
                sent += 1
            if chunk:
                await self.link.write(bytes(chunk))
                run.max_in_flight = max(run.max_in_flight, sum(in_flight))
                if run.t_start_s is None:
                    run.t_start_s = self._now()
                    deadline = loop.time() + 1.5 * run.plan.duration_s + self.move_timeout_s
                    started.set_result(None)
            now = loop.time()
            if query_t is None and (run.waiters or now >= next_poll):
                before = self._now()
                run.queries += 1
                await self.link.write(b"?")
                query_t = 0.5 * (before + self._now())
                query_sent = loop.time()
                next_poll = loop.time() + self.poll_interval_s
            elif query_t is not None and now - query_sent > self.timeout_s:
                raise self._error(f"no status report within {self.timeout_s:g} s during the path", DeviceTimeout)
            if now > deadline:
                allowed_s = 1.5 * run.plan.duration_s + self.move_timeout_s
                raise self._error(f"did not finish the path within {allowed_s:.3g} s "
                                  f"(state {state}, at {where_mm} mm)", DeviceTimeout)
            buf += await self.link.read_available(read_s)
            while b"\n" in buf:
                raw, _, rest = bytes(buf).partition(b"\n")
                buf = bytearray(rest)
                try:
                    line = raw.decode("ascii").strip()
                except UnicodeDecodeError:
                    raise self._error(f"answer is not text: {raw[:80]!r}") from None
                if line == "ok":
                    if not in_flight:
                        raise self._error("unexpected 'ok' during the path")
                    in_flight.popleft()
                    acked += 1
                elif line.startswith("error:"):
                    text = lines[acked].decode().strip() if acked < n else "?"
                    raise self._error(f"path line {acked + 1} {text!r} refused: {line}")
                elif line.startswith("<"):
                    status = self._take_status(line)
                    arrived = self._now()
                    t_s = report_instant(self.baudrate, query_t, arrived, len(raw) + 1) if query_t is not None else arrived
                    query_t = None
                    state = status.state
                    position = self._testbed_m(status)
                    self._record(t_s, position)
                    run.last = (position, t_s, state)
                    answered = run.queries  # this report answers the latest '?' (one at a time)
                    for first, w in run.waiters:
                        if first <= answered and not w.done():
                            w.set_result((position, t_s))
                    run.waiters = [(first, w) for first, w in run.waiters if not w.done()]
                    if state in ("Alarm", "Door"):
                        raise self._error(f"controller entered {state} during the path")
                    here = self._work_mm(status)[: len(self.axes)]
                    where_mm = ", ".join(f"{v:.3f}" for v in here)
                    if acked == n and state == "Idle" and np.all(np.abs(here - end_mm) <= self.tolerance_mm):
                        return
                elif line == "" or _PUSH.fullmatch(line):
                    continue
                else:
                    self._check_line(line, "streaming the path")
                    raise self._error(f"unexpected answer during the path: {line[:80]!r}")

