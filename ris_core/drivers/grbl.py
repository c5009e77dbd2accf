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
import bisect
import collections
import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from ris_core.config import Bool, List, Num, Opt, SerialPort, Str, Vec
from ris_core.drivers import (
    RECONNECT_ARGUMENTS,
    Arguments,
    DeviceError,
    DeviceTimeout,
    DriverArgumentError,
    ReconnectingDriver,
    SerialLine,
)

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
_SETTING = re.compile(r"\$(\d+)=([-+]?\d*\.?\d+)")

_STATE = re.compile(r"<([A-Za-z]+)(?::(\d+))?[|,]")
_NUM = r"([-+]?\d*\.?\d+)"
_TRIPLE = {k: re.compile(rf"{k}:{_NUM},{_NUM},{_NUM}") for k in ("MPos", "WPos", "WCO")}
_PUSH = re.compile(r"\[.*\]")  # [MSG:...], [GC:...], [HLP:...] ...


@dataclass(frozen=True)
class GrblStatus:
    state: str  # Idle, Run, Hold, Jog, Alarm, Door, Check, Home, Sleep
    mpos_mm: tuple[float, float, float] | None
    wpos_mm: tuple[float, float, float] | None
    wco_mm: tuple[float, float, float] | None
    sub: int | None = None  # Grbl 1.1 sub-state: Hold:0 held (stopped), Hold:1 still braking


def parse_status(line: str) -> GrblStatus:
    """A ``<...>`` status report (Grbl 0.9 or 1.1); ``ValueError`` if it is not one."""
    if not (line.startswith("<") and line.endswith(">")):
        raise ValueError("not a status report")
    m = _STATE.match(line if ("|" in line or "," in line) else line[:-1] + "|>")
    if m is None:
        raise ValueError("no machine state in the status report")

    def triple(key: str):
        t = _TRIPLE[key].search(line)
        return None if t is None else tuple(float(v) for v in t.groups())

    sub = None if m.group(2) is None else int(m.group(2))
    status = GrblStatus(m.group(1), triple("MPos"), triple("WPos"), triple("WCO"), sub)
    if status.mpos_mm is None and status.wpos_mm is None:
        raise ValueError("no position in the status report")
    return status


# --- GRBL's motion model ----------------------------------------------------------------------------
#
# Grbl 1.1's planner (planner.c) moves in straight blocks, each with a trapezoidal speed profile:
# accelerate at the block's acceleration, cruise at its nominal speed, decelerate. Limits are per
# axis ($110-$112 max rate mm/min, $120-$122 acceleration mm/s^2): a block's nominal speed and
# acceleration are the largest whose every axis component stays within its axis limit. Between
# blocks the speed is capped by "junction deviation" ($11, default 0.010 mm): the speed at which the
# centripetal acceleration round a circle that stays within that distance of the corner equals
# the acceleration; a straight junction is not capped, a 90 degree corner at 1000 mm/s^2 drops to
# about 6 mm/s (almost a stop), a reversal stops. A backward pass (the last planned block ends at
# rest) and a forward pass (no block enters faster than the previous could accelerate to) set the
# entry speeds. The driver uses this model to predict a path; the fake table moves by it.


def axis_limited(limits: np.ndarray, unit: np.ndarray) -> float:
    """The largest value along ``unit`` whose every axis component is within ``limits`` (GRBL's
    ``limit_value_by_axis_maximum``); ``inf`` limits are no limit."""
    out = math.inf
    for limit, u in zip(limits, np.abs(unit)):
        if u > 1e-12:
            out = min(out, float(limit) / float(u))
    return out


def junction_speed_mm_s(prev_unit: np.ndarray, unit: np.ndarray, accel_mm_s2: np.ndarray,
                        deviation_mm: float) -> float:
    """Grbl 1.1's maximum speed through the corner between two blocks."""
    cos_theta = -float(np.dot(prev_unit, unit))  # 1: reversal, -1: straight on
    if cos_theta > 0.999999:
        return 0.0
    if cos_theta < -0.999999:
        return math.inf
    direction = unit - prev_unit
    accel = axis_limited(accel_mm_s2, direction / float(np.linalg.norm(direction)))
    if math.isinf(accel):
        return math.inf
    sin_half = math.sqrt(0.5 * (1.0 - cos_theta))
    return math.sqrt(accel * deviation_mm * sin_half / (1.0 - sin_half))


@dataclass(frozen=True)
class MotionBlock:
    """One straight move and its trapezoidal profile: from ``start_mm`` at ``t_start_s``, entering
    at ``entry_mm_s``, cruising at ``cruise_mm_s``, leaving at ``exit_mm_s``; ``accel_mm_s2`` may be
    ``inf`` (speed changes instantly)."""

    t_start_s: float
    start_mm: np.ndarray
    end_mm: np.ndarray
    entry_mm_s: float
    cruise_mm_s: float
    exit_mm_s: float
    accel_mm_s2: float

    @property
    def length_mm(self) -> float:
        return float(np.linalg.norm(self.end_mm - self.start_mm))

    def _phases(self) -> tuple[float, float, float, float, float]:
        """(accelerating s, cruising s, decelerating s, accelerating mm, decelerating mm)."""
        a, v0, vc, v1 = self.accel_mm_s2, self.entry_mm_s, self.cruise_mm_s, self.exit_mm_s
        d_acc = max(0.0, (vc * vc - v0 * v0) / (2 * a))
        d_dec = max(0.0, (vc * vc - v1 * v1) / (2 * a))
        cruise = max(0.0, self.length_mm - d_acc - d_dec)
        return max(0.0, (vc - v0) / a), cruise / vc, max(0.0, (vc - v1) / a), d_acc, d_dec

    @property
    def duration_s(self) -> float:
        t_acc, t_cruise, t_dec, _, _ = self._phases()
        return t_acc + t_cruise + t_dec

    @property
    def t_end_s(self) -> float:
        return self.t_start_s + self.duration_s

    def at(self, t_s: float) -> tuple[np.ndarray, float]:
        """(position mm, speed mm/s) at ``t_s``, clamped to the block."""
        t_acc, t_cruise, t_dec, d_acc, d_dec = self._phases()
        a, v0, vc = self.accel_mm_s2, self.entry_mm_s, self.cruise_mm_s
        tau = t_s - self.t_start_s
        if tau <= 0:
            return self.start_mm.copy(), v0
        if tau < t_acc:
            s, v = v0 * tau + 0.5 * a * tau * tau, v0 + a * tau
        elif tau < t_acc + t_cruise:
            s, v = d_acc + vc * (tau - t_acc), vc
        elif tau < t_acc + t_cruise + t_dec:
            u = tau - t_acc - t_cruise
            s, v = self.length_mm - d_dec + vc * u - 0.5 * a * u * u, vc - a * u
        else:
            return self.end_mm.copy(), self.exit_mm_s
        length = self.length_mm
        return self.start_mm + (self.end_mm - self.start_mm) * (min(s, length) / length), v


def plan_profile(start_mm: Sequence[float], targets_mm: np.ndarray, nominal_mm_s: Sequence[float], *,
                 accel_mm_s2: np.ndarray, junction_deviation_mm: float, entry_mm_s: float = 0.0,
                 t0_s: float = 0.0) -> list[MotionBlock]:
    """Blocks from ``start_mm`` through ``targets_mm`` (n x 3) at ``nominal_mm_s`` each (already
    within the axis max rates), ending at rest, the first entered at ``entry_mm_s`` (the speed the
    table has now), timed from ``t0_s``. Zero-length moves are dropped, as GRBL drops them."""
    accel_axes = np.asarray(accel_mm_s2, dtype=float)
    points = [np.asarray(start_mm, dtype=float)]
    nominal: list[float] = []
    for target, v in zip(np.asarray(targets_mm, dtype=float), nominal_mm_s):
        if float(np.linalg.norm(target - points[-1])) > 1e-9:
            points.append(target)
            nominal.append(float(v))
    n = len(nominal)
    if n == 0:
        return []
    lengths = [float(np.linalg.norm(points[i + 1] - points[i])) for i in range(n)]
    units = [(points[i + 1] - points[i]) / lengths[i] for i in range(n)]
    accel = [axis_limited(accel_axes, u) for u in units]
    # squared speeds, as planner.c keeps them; 2 a L is inf when a is
    max_entry = [entry_mm_s**2] + [
        min(junction_speed_mm_s(units[i - 1], units[i], accel_axes, junction_deviation_mm)**2,
            nominal[i - 1]**2, nominal[i]**2) for i in range(1, n)]
    entry = list(max_entry)
    exit_sq = 0.0
    for i in range(n - 1, 0, -1):  # backward: able to slow down to the next entry (rest at the end)
        entry[i] = min(max_entry[i], exit_sq + 2 * accel[i] * lengths[i])
        exit_sq = entry[i]
    for i in range(1, n):  # forward: no faster than the previous block can accelerate to
        entry[i] = min(entry[i], entry[i - 1] + 2 * accel[i - 1] * lengths[i - 1])
    blocks = []
    t = t0_s
    for i in range(n):
        v0_sq, v1_sq = entry[i], (entry[i + 1] if i + 1 < n else 0.0)
        peak_sq = 0.5 * (2 * accel[i] * lengths[i] + v0_sq + v1_sq)  # triangle profile's peak
        cruise = min(nominal[i], math.sqrt(peak_sq))
        block = MotionBlock(t, points[i], points[i + 1], math.sqrt(v0_sq), cruise, math.sqrt(v1_sq), accel[i])
        blocks.append(block)
        t = block.t_end_s
    return blocks


def parse_settings(lines: Sequence[str]) -> dict[int, float]:
    """``$N=value`` lines of a ``$$`` answer (Grbl 0.9 adds a comment in brackets; ignored)."""
    out = {}
    for line in lines:
        m = _SETTING.match(line.strip())
        if m:
            out[int(m.group(1))] = float(m.group(2))
    return out


@dataclass(frozen=True)
class TableLimits:
    """What the table can do, per axis x, y, z (``inf``: not known); ``source`` says where from."""

    max_rate_mm_min: np.ndarray
    accel_mm_s2: np.ndarray
    junction_deviation_mm: float
    source: str


@dataclass(frozen=True)
class PathPlan:
    """A continuous path as sent: ``gcode`` lines through ``points_mm`` (table frame, the start
    first) at ``feed_mm_min``, and ``blocks``, the motion GRBL's planner model predicts (times from
    the start of the path; the status reports are what the table really did)."""

    speed_m_s: float
    feed_mm_min: float
    gcode: tuple[str, ...]
    points_mm: np.ndarray
    blocks: tuple[MotionBlock, ...]
    limits: TableLimits
    origin_m: np.ndarray

    @property
    def duration_s(self) -> float:
        return self.blocks[-1].t_end_s if self.blocks else 0.0

    @property
    def length_mm(self) -> float:
        return float(sum(b.length_mm for b in self.blocks))

    @property
    def at_speed_share(self) -> float:
        """Share of the path's length travelled at the requested speed (the rest is spent
        accelerating into and braking out of corners)."""
        feed = self.feed_mm_min / 60.0
        cruising = 0.0
        for b in self.blocks:
            if b.cruise_mm_s >= feed * (1 - 1e-9):
                _, t_cruise, _, _, _ = b._phases()
                cruising += t_cruise * b.cruise_mm_s
        return cruising / self.length_mm if self.length_mm else 0.0

    def position_m(self, t_s: float) -> tuple[float, float, float]:
        """Predicted testbed position ``t_s`` after the path started."""
        if not self.blocks:
            mm = self.points_mm[0]
        elif t_s >= self.duration_s:
            mm = self.blocks[-1].end_mm
        else:
            i = int(np.searchsorted([b.t_end_s for b in self.blocks], t_s, side="right"))
            mm = self.blocks[min(i, len(self.blocks) - 1)].at(t_s)[0]
        return tuple(float(v) for v in self.origin_m + mm / 1000.0)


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


def _travel_per_axis(travel_mm: list[float] | None, axes: str) -> None:
    if travel_mm is not None and len(travel_mm) != len(axes):
        raise DriverArgumentError("travel_mm", f"must list {len(axes)} lengths in mm for axes {axes}, got {travel_mm}")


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
    }, across=lambda a, given: _travel_per_axis(a["travel_mm"], a["axes"]))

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
        self._line = SerialLine(self.port, self.baudrate, self.where)
        self._wco: tuple[float, float, float] | None = None  # as reported (inches with $13=1)
        self._mm_per_unit = 1.0  # of reported coordinates: 25.4 with $13=1
        self.last_status: GrblStatus | None = None  # as reported

    # --- link ------------------------------------------------------------------------------------

    async def _connect(self) -> None:
        self._wco = None  # another connection: perhaps another controller, or reset meanwhile
        self._mm_per_unit = 1.0
        await self._line.open()
        await self._line.discard_input()
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.boot_s + self.timeout_s
        status = None
        while status is None:
            remaining = deadline - loop.time()
            if remaining <= 0:
                raise self._error(f"no status report within {self.boot_s + self.timeout_s:g} s", DeviceTimeout)
            await self._line.write(b"?")
            try:
                status = await self._next_status(min(0.25, remaining))
            except DeviceTimeout:
                continue
        while status.state == "Hold" and status.sub == 1 and loop.time() < deadline:  # still braking
            await asyncio.sleep(0.05)
            await self._line.write(b"?")
            status = await self._next_status(self.timeout_s)
        if status.state == "Hold":
            # Left holding (a path stopped without its reset): the planner still holds the rest of
            # that path, which '~' would resume. Reset to flush it; stopped, GRBL keeps its position.
            await self._line.write(b"\x18")
            status = None
            while status is None:
                remaining = deadline - loop.time()
                if remaining <= 0:
                    raise self._error("no status report after resetting a held controller", DeviceTimeout)
                await asyncio.sleep(min(0.05, remaining))
                await self._line.write(b"?")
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
            await self._line.write(b"?")
            status = await self._next_status(self.timeout_s)
            reports += 1
        await self._command("G21")
        await self._command("G90")

    async def _disconnect(self) -> None:
        await self._line.close()

    def _check_line(self, line: str, context: str) -> None:
        """Raise for lines that are errors whatever we wait for; ignore push messages."""
        if line.startswith("ALARM:"):
            raise self._error(f"{line} while {context}")
        if line.startswith("Grbl"):
            raise self._error(f"controller restarted ({line!r}) while {context}")

    async def _read_text(self, timeout_s: float, what: str = "") -> str:
        raw = await self._line.readline(timeout_s, what=what)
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
        await self._line.write(text.encode("ascii") + b"\n")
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
            p = np.asarray(position_m, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            p = np.full(1, np.nan)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise self._error(f"position must be three finite numbers in metres, got {position_m!r}")
        with np.errstate(over="ignore", invalid="ignore"):
            mm = (p - self.origin_m) * 1000.0
        if not np.all(np.isfinite(mm)):
            raise self._error(f"position out of range: {position_m!r}")
        if self.axes == "XY":
            if abs(mm[2]) > self.tolerance_mm:
                raise self._error(f"cannot move in z: the table's z is {self.origin_m[2]:g} m, asked {p[2]:g} m")
            mm = mm[:2]
        if self.travel_mm is not None:
            for axis, v, travel in zip(self.axes, mm, self.travel_mm):
                if not -self.tolerance_mm <= v <= travel + self.tolerance_mm:
                    raise self._error(f"{axis} = {v:.3f} mm is outside the travel 0..{travel:g} mm")
        return mm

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
                await self._line.write(b"?")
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
            await self._line.write(b"?")
            sent = 0.5 * (before + self._now())
            status = await self._next_status(self.timeout_s)
            return status, self._stamp(sent, self._now(), self._status_bytes)

        status, t_s = await self._call(op)
        position = self._testbed_m(status)
        self._record(t_s, position)
        return position, t_s

    def _stamp(self, sent_s: float, arrived_s: float, n_bytes: int) -> float:
        """The middle of [``?`` sent, answer arrived less its time on the wire (8N1: 10 bits a byte)]."""
        end = max(sent_s, arrived_s - n_bytes * 10.0 / self.baudrate)
        return 0.5 * (sent_s + end)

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
        times = [t for t, _ in self.reports]
        if t_s < times[0]:
            raise self._error(f"t = {t_s:.6f} s is older than the oldest status report kept ({times[0]:.6f} s)")
        i = bisect.bisect_left(times, t_s)
        t1, p1 = self.reports[i]
        if i == 0 or t1 == t_s:
            return p1
        t0, p0 = self.reports[i - 1]
        w = (t_s - t0) / (t1 - t0)
        return tuple(float(a + (b - a) * w) for a, b in zip(p0, p1))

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
        rate, accel, sources = [], [], []
        for axis in range(3):
            r = [v for v in (self.max_feed_mm_min, settings.get(110 + axis)) if v is not None and v > 0]
            a = [v for v in (self.accel_mm_s2, settings.get(120 + axis)) if v is not None and v > 0]
            rate.append(min(r) if r else math.inf)
            accel.append(min(a) if a else math.inf)
        if self.max_feed_mm_min is not None or self.accel_mm_s2 is not None:
            sources.append("max_feed_mm_min/accel_mm_s2")
        if any(k in settings for k in (110, 111, 120, 121)):
            sources.append("the controller's $110-$112/$120-$122")
        jd = self.junction_deviation_mm if self.junction_deviation_mm is not None else settings.get(11, 0.01)
        return TableLimits(np.array(rate), np.array(accel), float(jd), " and ".join(sources) or "nothing")

    async def _read_settings(self) -> dict[int, float]:
        """``$$``: every setting as ``$N=value``, then ``ok``; ``{}`` if the controller refuses."""
        await self._line.write(b"$$\n")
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
        """Waypoints (n x 3 testbed metres) as table mm (n x 3, z = 0 for an XY table), rounded as
        they are sent, checked against z and the travel."""
        try:
            pts = np.asarray(waypoints_m, dtype=float)
        except (TypeError, ValueError):
            raise self._error("waypoints must be a list of [x, y, z] positions in metres") from None
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 2:
            raise self._error(f"a path needs at least two [x, y, z] waypoints in metres, got shape {pts.shape}")
        with np.errstate(over="ignore", invalid="ignore"):
            mm = (pts - self.origin_m) * 1000.0
        bad = ~np.all(np.isfinite(mm), axis=1)
        if self.axes == "XY":
            bad |= np.abs(mm[:, 2]) > self.tolerance_mm
            mm[:, 2] = 0.0
        if self.travel_mm is not None:
            travel = np.array(self.travel_mm)
            n_axes = len(self.axes)
            bad |= np.any((mm[:, :n_axes] < -self.tolerance_mm) | (mm[:, :n_axes] > travel + self.tolerance_mm), axis=1)
        if np.any(bad):
            self.target_mm(pts[int(np.flatnonzero(bad)[0])])  # raises, with the reason
        return np.round(mm, 3)

    def plan_path(self, waypoints_m, speed_m_s: float, limits: TableLimits) -> PathPlan:
        """The G-code and predicted motion for ``waypoints_m`` at ``speed_m_s``; ``DeviceError``
        (one line) for a speed the table cannot do. No I/O."""
        if isinstance(speed_m_s, bool) or not isinstance(speed_m_s, (int, float)) or not (
                math.isfinite(speed_m_s) and speed_m_s > 0):
            raise self._error(f"path speed must be a positive number of m/s, got {speed_m_s!r}")
        pts = self._path_points_mm(waypoints_m)
        # One G1 per straight run: waypoints on a straight line (a serpentine's row) need no line
        # of their own, and GRBL would pass straight junctions at full speed anyway.
        step = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        pts = pts[np.concatenate([[True], step > 1e-6])]  # repeated waypoints
        if len(pts) >= 3:
            d = np.diff(pts, axis=0)
            u = d / np.linalg.norm(d, axis=1)[:, None]
            straight_on = np.einsum("ij,ij->i", u[:-1], u[1:]) > 1 - 1e-12
            pts = pts[np.concatenate([[True], ~straight_on, [True]])]
        points = pts
        if len(points) < 2:
            raise self._error("a path needs two distinct waypoints")
        feed_mm_s = float(speed_m_s) * 1000.0
        feed_mm_min = feed_mm_s * 60.0
        rate_mm_s = limits.max_rate_mm_min / 60.0
        if not np.all(np.isfinite(rate_mm_s[: len(self.axes)])):
            raise self._error("the table's maximum feed is unknown: set max_feed_mm_min (mm/min) for the path")
        if not np.all(np.isfinite(limits.accel_mm_s2[: len(self.axes)])):
            raise self._error("the table's acceleration is unknown: set accel_mm_s2 for the path")
        for a, b in zip(points[:-1], points[1:]):
            cap = axis_limited(rate_mm_s, (b - a) / np.linalg.norm(b - a))
            if feed_mm_s > cap * (1 + 1e-9):
                raise self._error(
                    f"{speed_m_s:g} m/s ({feed_mm_min:g} mm/min) is faster than the table can move: at most "
                    f"{cap * 60:g} mm/min ({cap / 1000:g} m/s) from {_mm(a)} to {_mm(b)} ({limits.source})")
        nominal = [min(feed_mm_s, axis_limited(rate_mm_s, (b - a) / np.linalg.norm(b - a)))
                   for a, b in zip(points[:-1], points[1:])]
        blocks = plan_profile(points[0], points[1:], nominal, accel_mm_s2=limits.accel_mm_s2,
                              junction_deviation_mm=limits.junction_deviation_mm)
        # Too short to get up to speed between the corners anywhere (GRBL keeps its speed through
        # gentle junctions, so a finely sampled curve is fine; a 90 degree corner nearly stops it)
        peak_mm_s = max(b.cruise_mm_s for b in blocks)
        if peak_mm_s < feed_mm_s * (1 - 1e-6):
            accel = ", ".join(f"{v:g}" for v in limits.accel_mm_s2[: len(self.axes)])
            raise self._error(
                f"the table never reaches {speed_m_s:g} m/s on this path: with its acceleration ({accel} "
                f"mm/s^2) and the corners it peaks at {peak_mm_s / 1000:.3g} m/s ({limits.source})")
        words = [" ".join(f"{a}{v:.3f}" for a, v in zip(self.axes, p[: len(self.axes)])) for p in points[1:]]
        gcode = tuple(f"G1 {w}" + (f" F{feed_mm_min:.0f}" if i == 0 else "") for i, w in enumerate(words))
        return PathPlan(float(speed_m_s), feed_mm_min, gcode, points, tuple(blocks), limits, self.origin_m.copy())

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
            if not self._line.is_open:
                return
            await self._line.write(b"!")
            held = False
            try:
                deadline = loop.time() + self.move_timeout_s
                while loop.time() < deadline:
                    await self._line.write(b"?")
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
            await self._line.write(b"\x18")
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
                await self._line.write(bytes(chunk))
                run.max_in_flight = max(run.max_in_flight, sum(in_flight))
                if run.t_start_s is None:
                    run.t_start_s = self._now()
                    deadline = loop.time() + 1.5 * run.plan.duration_s + self.move_timeout_s
                    started.set_result(None)
            now = loop.time()
            if query_t is None and (run.waiters or now >= next_poll):
                before = self._now()
                run.queries += 1
                await self._line.write(b"?")
                query_t = 0.5 * (before + self._now())
                query_sent = loop.time()
                next_poll = loop.time() + self.poll_interval_s
            elif query_t is not None and now - query_sent > self.timeout_s:
                raise self._error(f"no status report within {self.timeout_s:g} s during the path", DeviceTimeout)
            if now > deadline:
                allowed_s = 1.5 * run.plan.duration_s + self.move_timeout_s
                raise self._error(f"did not finish the path within {allowed_s:.3g} s "
                                  f"(state {state}, at {where_mm} mm)", DeviceTimeout)
            buf += await self._line.read_available(read_s)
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
                    t_s = self._stamp(query_t, arrived, len(raw) + 1) if query_t is not None else arrived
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


def _mm(p: np.ndarray) -> str:
    return "(" + ", ".join(f"{v:g}" for v in p) + ") mm"
