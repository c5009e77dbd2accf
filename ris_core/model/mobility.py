"""Continuous mobility: the UE's path in time, the hardware's timings, the timeline and its outage.

Shared by the emulator core (where is the UE at the instant of a reading), the UE core and agent
(where was it, what to record) and ``ris-testbed simulate`` (the sweep and the summary), so all of
them compute the same position for the same instant and the same outage from the same rows.

Time base. Scan time 0 is the instant the UE's first measurement (hold tick 0) starts; the
trajectory is a function of scan time. The UE measures on a grid of hold ticks ``k * hold_period_s``
while it is above its trigger level; a measurement at tick k never starts before ``k * hold_period_s``
(the emulator enforces it, so the UE's hold period is paced by its own Measure requests).

Outage. A timeline is a sequence of rows at increasing times; the model power a row shows holds
until the next row (sample and hold: the rows are the instants the configuration shown or the UE's
position was looked at, at least every hold period). The outage is the time-weighted share of the
scan with that power below P_TS, computed the same way for every strategy, the full-knowledge
baselines included (their rows are the hold grid).
"""

from __future__ import annotations

import bisect
import csv
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ris_core.errors import ConfigError
from ris_core.userfile import MAX_DATA_BYTES, read_user_text

__all__ = [
    "Trajectory", "TimingProfile", "TIMING_PROFILES", "resolve_timings", "is_continuous",
    "TIMELINE_COLUMNS", "TimelineLines", "timeline_metrics", "trackable_speed", "TRACKABLE_OUTAGE",
    "TRACKABLE_THRESHOLD_DBM", "speed_key", "MOBILE_BASELINES",
]

# The baselines a continuous run is drawn against: the exact optimum at every instant, the RIS off, all on.
MOBILE_BASELINES = ("oracle", "off", "all_on")

# The trackable speed (issue 18): the highest swept speed at which the outage stays at or below
# 5 % at P_TS = -60 dBm on the default scenario.
TRACKABLE_OUTAGE = 0.05
TRACKABLE_THRESHOLD_DBM = -60.0


def is_continuous(cfg: Mapping) -> bool:
    return cfg["scan"].get("mode", "stop_and_go") == "continuous"


# --- timings ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TimingProfile:
    """Modelled durations of the hardware: RIS switching, one sounder reading, one-way link."""

    switching_time_s: float
    measurement_time_s: float
    link_latency_s: float


# Sources and assumptions in docs/config.md ("Timing profiles").
TIMING_PROFILES: dict[str, TimingProfile] = {
    # today's emulator: everything instantaneous
    "instant": TimingProfile(0.0, 0.0, 0.0),
    # the paper's kind of lab: OpenSourceRIS over USB serial at 115200 baud 8N1 (the frame
    # "!0X" + 64 hex + "\n" is 68 bytes, the answer "#OK\n" 4: 72 x 10 bits / 115200 = 6.25 ms),
    # a sounder or power sensor at 1000 readings/s, UDP over the lab network at 1 ms one way
    "lab": TimingProfile(0.00625, 0.001, 0.001),
    # fast hardware: a RIS driven over SPI (128 bits at 10 MHz = 13 us, plus latching: 20 us),
    # an SDR power estimate every 100 us, wired Ethernet at 0.1 ms one way
    "fast": TimingProfile(0.00002, 0.0001, 0.0001),
}


def resolve_timings(cfg: Mapping) -> TimingProfile:
    """The three timings of a config: each key given wins, else the profile's (``auto``: ``instant``
    for a stop-and-go scan, as before, ``lab`` for a continuous one)."""
    em = cfg["emulator"]
    name = em.get("timing_profile", "auto")
    if name == "auto":
        name = "lab" if is_continuous(cfg) else "instant"
    base = TIMING_PROFILES[name]
    values = {}
    for key in ("switching_time_s", "measurement_time_s", "link_latency_s"):
        given = em.get(key)
        values[key] = float(getattr(base, key) if given is None else given)
    return TimingProfile(**values)


# --- the trajectory ------------------------------------------------------------------------------


class Trajectory:
    """A piecewise-linear path in scan time: ``times_s`` (increasing, from 0) and ``points_m`` (N, 3)."""

    def __init__(self, times_s, points_m) -> None:
        t = np.asarray(times_s, dtype=float)
        p = np.asarray(points_m, dtype=float).reshape(-1, 3)
        if len(t) != len(p) or len(t) < 1:
            raise ValueError("a trajectory needs as many times as points, at least one")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p))):
            raise ValueError("trajectory times and points must be finite")
        if np.any(np.diff(t) <= 0):
            raise ValueError("trajectory times must increase strictly")
        self.times_s = t - t[0]
        self.points_m = p
        self._t = self.times_s.tolist()
        self._p = p.tolist()
        self.duration_s = float(self.times_s[-1])
        self.length_m = float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))) if len(p) > 1 else 0.0

    @property
    def mean_speed_m_s(self) -> float:
        return self.length_m / self.duration_s if self.duration_s > 0 else 0.0

    @classmethod
    def along(cls, points_m, speed_m_s: float) -> "Trajectory":
        """The polyline through ``points_m`` at constant ``speed_m_s`` (repeated points are dropped)."""
        p = np.asarray(points_m, dtype=float).reshape(-1, 3)
        if len(p) > 1:
            step = np.linalg.norm(np.diff(p, axis=0), axis=1)
            p = p[np.concatenate([[True], step > 0])]
        if len(p) < 2:
            return cls([0.0], p[:1])
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
        return cls(s / float(speed_m_s), p)

    @classmethod
    def from_file(cls, path: str | Path) -> "Trajectory":
        """A CSV with header ``t_s,x_m,y_m,z_m``; raises ConfigError (one line) on bad input."""
        path = Path(path)
        try:
            text = read_user_text(path, "trajectory file", MAX_DATA_BYTES)
        except ConfigError as exc:
            raise ConfigError(f"scan.trajectory_file: {exc}") from None
        try:
            rows = list(csv.reader(text.splitlines()))
        except csv.Error as exc:  # e.g. a field over csv's size limit
            raise ConfigError(f"{path}: not a CSV file: {exc}") from None
        if not rows or [c.strip() for c in rows[0]] != ["t_s", "x_m", "y_m", "z_m"]:
            raise ConfigError(f"{path}: line 1: the header must be t_s,x_m,y_m,z_m")
        values = []
        for n, row in enumerate(rows[1:], start=2):
            if not row or not "".join(row).strip():
                continue
            try:
                v = [float(c) for c in row]
            except ValueError:
                raise ConfigError(f"{path}: line {n}: not four numbers: {','.join(row)[:60]!r}") from None
            if len(v) != 4 or not all(map(math.isfinite, v)):
                raise ConfigError(f"{path}: line {n}: must be four finite numbers t_s,x_m,y_m,z_m")
            if values and v[0] <= values[-1][0]:
                raise ConfigError(f"{path}: line {n}: t_s must increase strictly ({v[0]:g} after {values[-1][0]:g})")
            values.append(v)
        if len(values) < 2:
            raise ConfigError(f"{path}: needs at least two points")
        a = np.array(values)
        return cls(a[:, 0], a[:, 1:])

    @classmethod
    def from_config(cls, cfg: Mapping, *, speed_m_s: float | None = None) -> "Trajectory":
        """``scan.trajectory_file`` if set (relative to the config file), else the scan's serpentine
        at ``speed_m_s`` (default ``scan.speed_m_s``)."""
        from ris_core.model.scan import scan_positions

        scan = cfg["scan"]
        file = scan.get("trajectory_file")
        if file:
            path = os.path.expanduser(file)
            src = str(cfg.get("_source", "<config>"))
            if not os.path.isabs(path) and not src.startswith("<"):
                path = os.path.join(os.path.dirname(src), path)
            return cls.from_file(path)
        return cls.along(scan_positions(cfg), float(speed_m_s or scan["speed_m_s"]))

    def position_at(self, t_s: float) -> tuple[float, float, float]:
        """Where the UE is at scan time ``t_s`` (clamped to the path's ends); plain floats, fast
        enough to call per measurement."""
        t, p = self._t, self._p
        if t_s <= 0.0 or len(t) == 1:
            return tuple(p[0])
        if t_s >= t[-1]:
            return tuple(p[-1])
        i = bisect.bisect_right(t, t_s) - 1
        t0, t1 = t[i], t[i + 1]
        w = (t_s - t0) / (t1 - t0)
        a, b = p[i], p[i + 1]
        return (a[0] + w * (b[0] - a[0]), a[1] + w * (b[1] - a[1]), a[2] + w * (b[2] - a[2]))

    def positions_at(self, times_s) -> np.ndarray:
        """``position_at`` for an array of times, (N, 3)."""
        ts = np.asarray(times_s, dtype=float)
        if len(self._t) == 1:
            return np.repeat(self.points_m[:1], len(ts), axis=0)
        return np.stack([np.interp(ts, self.times_s, self.points_m[:, k]) for k in range(3)], axis=-1)

    def hold_grid(self, hold_period_s: float) -> np.ndarray:
        """The hold ticks 0, h, 2h, .. up to the end of the path (the baselines' rows)."""
        n = int(math.floor(self.duration_s / hold_period_s + 1e-9)) + 1
        return np.arange(n) * hold_period_s


# --- the timeline ------------------------------------------------------------------------------------

TIMELINE_COLUMNS = ("t_s", "x_m", "y_m", "z_m", "strategy", "threshold_dbm", "speed_m_s", "phase", "trial",
                    "power_dbm", "measured_dbm")


def _f(value: float) -> str:
    return "" if value != value else f"{value:.6f}"


def _cell(value) -> str:
    from ris_core.records.results import csv_cell

    return csv_cell(value)


def speed_key(speed_m_s: float) -> str:
    """A speed as the summary names it: "%g" ("0.5")."""
    return f"{float(speed_m_s):g}"


class TimelineLines:
    """timeline.csv lines of one run (strategy, threshold, speed), as ``CsvAppender`` writes them;
    the simulator and the ue-agent both write through this, so their files agree byte for byte."""

    def __init__(self, strategy: str, threshold_dbm: float | None, speed_m_s: float) -> None:
        thr = "" if threshold_dbm is None else _cell(threshold_dbm)
        self.mid = f"{_cell(strategy)},{thr},{_cell(float(speed_m_s))},"

    def line(self, t_s: float, position_m: Sequence[float], phase: str, trial: int, power_dbm: float,
             measured_dbm: float) -> str:
        x, y, z = position_m
        return (f"{t_s:.6f},{x:.6f},{y:.6f},{z:.6f},{self.mid}{phase},{trial},{_f(power_dbm)},"
                f"{_f(measured_dbm)}\n")


def timeline_metrics(t_s, power_dbm, threshold_dbm: float, *, end_s: float | None = None) -> dict:
    """Outage and recovery of one timeline (rows in time order; see the module docstring).

    Row i's power holds over [t_i, t_{i+1}); the last row's until ``end_s`` (default: its own
    time, weight 0). A drop is a row below P_TS after one at or above it (or the first row, when
    below); it is recovered at the next row at or above P_TS. Returns ``outage`` (time share below
    P_TS), ``median_dbm`` and ``p10_dbm`` (time-weighted), ``drops``, ``unrecovered_drops``,
    ``median_recover_s`` and ``duration_s``. A trial that shows a worse candidate below P_TS is a
    drop too, recovered by the next one: the median time to recover is then about one trial."""
    t = np.asarray(t_s, dtype=float)
    p = np.asarray(power_dbm, dtype=float)
    out = {"outage": None, "median_dbm": None, "p10_dbm": None, "drops": 0, "unrecovered_drops": 0,
           "median_recover_s": None, "duration_s": 0.0}
    if t.size == 0:
        return out
    end = float(t[-1]) if end_s is None else max(float(end_s), float(t[-1]))
    w = np.diff(np.append(t, end))
    known = np.isfinite(p)
    total = float(np.sum(w[known]))
    out["duration_s"] = round(end - float(t[0]), 6)
    if total <= 0 or not known.any():
        return out
    below = known & (p < threshold_dbm)
    out["outage"] = round(float(np.sum(w[below]) / total), 6)
    order = np.argsort(p[known], kind="stable")
    pv, wv = p[known][order], w[known][order]
    cum = np.cumsum(wv) / total
    out["median_dbm"] = round(float(pv[np.searchsorted(cum, 0.5)]), 3)
    out["p10_dbm"] = round(float(pv[np.searchsorted(cum, 0.1)]), 3)
    # drops and recoveries, over the known rows in time order
    tk, bk = t[known], below[known]
    starts = np.flatnonzero(bk & ~np.concatenate([[False], bk[:-1]]))
    ends = np.flatnonzero(~bk & np.concatenate([[False], bk[:-1]]))
    recover = []
    unrecovered = 0
    j = 0
    for s in starts.tolist():
        while j < len(ends) and ends[j] <= s:
            j += 1
        if j < len(ends):
            recover.append(float(tk[ends[j]] - tk[s]))
        else:
            unrecovered += 1
    out["drops"] = int(len(starts))
    out["unrecovered_drops"] = int(unrecovered)
    out["median_recover_s"] = round(float(np.median(recover)), 6) if recover else None
    return out


def trackable_speed(outage_by_speed: Mapping[float, float | None], limit: float = TRACKABLE_OUTAGE) -> float | None:
    """The highest swept speed up to which the outage stays at or below ``limit`` at every swept
    speed (None: not even the slowest)."""
    best = None
    for v in sorted(outage_by_speed):
        o = outage_by_speed[v]
        if o is None or o > limit:
            break
        best = float(v)
    return best
