"""What the ``grbl`` driver computes rather than talks, no I/O: the grammar of Grbl's status
reports and ``$$`` settings, testbed metres to table mm (and the checks of z and travel), and
GRBL's motion model, which predicts a continuous path (and refuses one the table cannot do) and by
which the fake table moves.
"""

from __future__ import annotations

import bisect
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ris_core.drivers.arguments import DriverArgumentError

__all__ = ["GrblStatus", "parse_status", "parse_settings", "table_mm", "path_points_mm", "interpolate",
           "MotionBlock", "PathPlan", "PathRefused", "TableLimits", "axis_limited", "combine_limits",
           "junction_speed_mm_s", "plan_path", "plan_profile", "report_instant", "travel_per_axis"]


# --- the report grammar -------------------------------------------------------------------------

_SETTING = re.compile(r"\$(\d+)=([-+]?\d*\.?\d+)")

_STATE = re.compile(r"<([A-Za-z]+)(?::(\d+))?[|,]")
_NUM = r"([-+]?\d*\.?\d+)"
_TRIPLE = {k: re.compile(rf"{k}:{_NUM},{_NUM},{_NUM}") for k in ("MPos", "WPos", "WCO")}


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


def parse_settings(lines: Sequence[str]) -> dict[int, float]:
    """``$N=value`` lines of a ``$$`` answer (Grbl 0.9 adds a comment in brackets; ignored)."""
    out = {}
    for line in lines:
        m = _SETTING.match(line.strip())
        if m:
            out[int(m.group(1))] = float(m.group(2))
    return out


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


def combine_limits(settings: dict[int, float], *, max_feed_mm_min: float | None = None,
                   accel_mm_s2: float | None = None, junction_deviation_mm: float | None = None) -> TableLimits:
    """Per axis, the tighter of the configured limits and the controller's ``$$`` (``settings``)."""
    rate, accel, sources = [], [], []
    for axis in range(3):
        r = [v for v in (max_feed_mm_min, settings.get(110 + axis)) if v is not None and v > 0]
        a = [v for v in (accel_mm_s2, settings.get(120 + axis)) if v is not None and v > 0]
        rate.append(min(r) if r else math.inf)
        accel.append(min(a) if a else math.inf)
    if max_feed_mm_min is not None or accel_mm_s2 is not None:
        sources.append("max_feed_mm_min/accel_mm_s2")
    if any(k in settings for k in (110, 111, 120, 121)):
        sources.append("the controller's $110-$112/$120-$122")
    jd = junction_deviation_mm if junction_deviation_mm is not None else settings.get(11, 0.01)
    return TableLimits(np.array(rate), np.array(accel), float(jd), " and ".join(sources) or "nothing")


class PathRefused(ValueError):
    """A path or speed the table cannot do; the message says why in one line."""


def plan_path(pts: np.ndarray, speed_m_s: float, limits: TableLimits, *, axes: str = "XY",
              origin_m: Sequence[float] = (0.0, 0.0, 0.0)) -> PathPlan:
    """The G-code and predicted motion through ``pts`` (n x 3 table mm, checked against the
    travel) at ``speed_m_s``; ``PathRefused`` for a speed the table cannot do on it."""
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
        raise PathRefused("a path needs two distinct waypoints")
    feed_mm_s = float(speed_m_s) * 1000.0
    feed_mm_min = feed_mm_s * 60.0
    rate_mm_s = limits.max_rate_mm_min / 60.0
    if not np.all(np.isfinite(rate_mm_s[: len(axes)])):
        raise PathRefused("the table's maximum feed is unknown: set max_feed_mm_min (mm/min) for the path")
    if not np.all(np.isfinite(limits.accel_mm_s2[: len(axes)])):
        raise PathRefused("the table's acceleration is unknown: set accel_mm_s2 for the path")
    for a, b in zip(points[:-1], points[1:]):
        cap = axis_limited(rate_mm_s, (b - a) / np.linalg.norm(b - a))
        if feed_mm_s > cap * (1 + 1e-9):
            raise PathRefused(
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
        accel = ", ".join(f"{v:g}" for v in limits.accel_mm_s2[: len(axes)])
        raise PathRefused(
            f"the table never reaches {speed_m_s:g} m/s on this path: with its acceleration ({accel} "
            f"mm/s^2) and the corners it peaks at {peak_mm_s / 1000:.3g} m/s ({limits.source})")
    words = [" ".join(f"{a}{v:.3f}" for a, v in zip(axes, p[: len(axes)])) for p in points[1:]]
    gcode = tuple(f"G1 {w}" + (f" F{feed_mm_min:.0f}" if i == 0 else "") for i, w in enumerate(words))
    return PathPlan(float(speed_m_s), feed_mm_min, gcode, points, tuple(blocks), limits, np.array(origin_m, dtype=float))


def table_mm(position_m: Sequence[float], origin_m: np.ndarray, *, axes: str, tolerance_mm: float,
             travel_mm: Sequence[float] | None) -> np.ndarray:
    """Table coordinates (mm, one per axis in ``axes``) of a testbed position; ``PathRefused``
    (one line) for one the table cannot reach."""
    try:
        p = np.asarray(position_m, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        p = np.full(1, np.nan)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise PathRefused(f"position must be three finite numbers in metres, got {position_m!r}")
    with np.errstate(over="ignore", invalid="ignore"):
        mm = (p - origin_m) * 1000.0
    if not np.all(np.isfinite(mm)):
        raise PathRefused(f"position out of range: {position_m!r}")
    if axes == "XY":
        if abs(mm[2]) > tolerance_mm:
            raise PathRefused(f"cannot move in z: the table's z is {origin_m[2]:g} m, asked {p[2]:g} m")
        mm = mm[:2]
    if travel_mm is not None:
        for axis, v, travel in zip(axes, mm, travel_mm):
            if not -tolerance_mm <= v <= travel + tolerance_mm:
                raise PathRefused(f"{axis} = {v:.3f} mm is outside the travel 0..{travel:g} mm")
    return mm


def path_points_mm(waypoints_m, origin_m: np.ndarray, *, axes: str, tolerance_mm: float,
                   travel_mm: Sequence[float] | None) -> np.ndarray:
    """Waypoints (n x 3 testbed metres) as table mm (n x 3, z = 0 for an XY table), rounded as
    they are sent, checked against z and the travel (``PathRefused``)."""
    try:
        pts = np.asarray(waypoints_m, dtype=float)
    except (TypeError, ValueError):
        raise PathRefused("waypoints must be a list of [x, y, z] positions in metres") from None
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 2:
        raise PathRefused(f"a path needs at least two [x, y, z] waypoints in metres, got shape {pts.shape}")
    with np.errstate(over="ignore", invalid="ignore"):
        mm = (pts - origin_m) * 1000.0
    bad = ~np.all(np.isfinite(mm), axis=1)
    if axes == "XY":
        bad |= np.abs(mm[:, 2]) > tolerance_mm
        mm[:, 2] = 0.0
    if travel_mm is not None:
        travel = np.array(travel_mm)
        n_axes = len(axes)
        bad |= np.any((mm[:, :n_axes] < -tolerance_mm) | (mm[:, :n_axes] > travel + tolerance_mm), axis=1)
    if np.any(bad):  # raises, with the reason
        table_mm(pts[int(np.flatnonzero(bad)[0])], origin_m, axes=axes, tolerance_mm=tolerance_mm,
                 travel_mm=travel_mm)
    return np.round(mm, 3)


def interpolate(reports: Sequence[tuple[float, tuple[float, float, float]]], t_s: float) -> tuple[float, float, float]:
    """The position at ``t_s``, linear between the two (time, position) reports around it (the
    last one if ``t_s`` is later; ``reports`` in time order, not empty)."""
    times = [t for t, _ in reports]
    i = min(bisect.bisect_left(times, t_s), len(times) - 1)
    t1, p1 = reports[i]
    if i == 0 or t1 <= t_s:
        return p1
    t0, p0 = reports[i - 1]
    w = (t_s - t0) / (t1 - t0)
    return tuple(float(a + (b - a) * w) for a, b in zip(p0, p1))


def report_instant(baudrate: int, sent_s: float, arrived_s: float, n_bytes: int) -> float:
    """When a status report's position was taken: the middle of [``?`` sent, answer arrived less
    its time on the wire (8N1: 10 bits a byte)]."""
    end = max(sent_s, arrived_s - n_bytes * 10.0 / baudrate)
    return 0.5 * (sent_s + end)


def travel_per_axis(travel_mm: list[float] | None, axes: str) -> None:
    """``travel_mm`` has one length per axis (the ``grbl`` driver's ARGUMENTS check)."""
    if travel_mm is not None and len(travel_mm) != len(axes):
        raise DriverArgumentError("travel_mm", f"must list {len(axes)} lengths in mm for axes {axes}, got {travel_mm}")


def _mm(p: np.ndarray) -> str:
    return "(" + ", ".join(f"{v:g}" for v in p) + ") mm"
