"""The records of a run as arrays: ``results.csv`` (:func:`read_results`) and ``trace.csv``
(:func:`read_trace`), for the figures (ris_testbed/plots.py) and ``compare``.

Empty or malformed cells become NaN and rows without a position are dropped, so a half-finished
hardware run still reads; nothing here draws.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["PRIMARY_ALGORITHM", "REFERENCE_STRATEGIES", "Results", "Series", "Trace", "read_results", "read_trace"]

#: Strategies that are references, not feedback algorithms.
REFERENCE_STRATEGIES = frozenset({"off", "all_on", "mc", "optimum"})
PRIMARY_ALGORITHM = "algorithm1"
# Coordinates are rounded before grouping so that 0.1+0.2-style float noise in the CSV does not
# create phantom grid columns; 1 µm is far below the 2 cm scan step.
_COORD_DECIMALS = 6

# --------------------------------------------------------------------------------------------
# Data loading
# --------------------------------------------------------------------------------------------


def _to_float(text: str | None) -> float:
    """Parse a CSV cell; empty or malformed cells become NaN so they never crash a figure."""
    if text is None:
        return math.nan
    text = text.strip()
    if not text:
        return math.nan
    try:
        return float(text)
    except ValueError:
        return math.nan


@dataclass
class Series:
    """One strategy at one threshold over the scanned positions."""

    strategy: str
    threshold_dbm: float  # NaN for reference strategies
    x_m: np.ndarray
    y_m: np.ndarray
    power_dbm: np.ndarray  # model power, NaN where unknown
    measured_dbm: np.ndarray  # UE measurement, NaN where unknown
    trials: np.ndarray

    @property
    def value_dbm(self) -> np.ndarray:
        """Model power where known, otherwise the measurement (hardware runs have no model)."""
        return np.where(np.isfinite(self.power_dbm), self.power_dbm, self.measured_dbm)

    @property
    def source(self) -> str:
        """Which column ``value_dbm`` came from, for titles: model, measured or mixed."""
        model = np.isfinite(self.power_dbm)
        if model.all():
            return "model"
        if not model.any():
            return "measured"
        return "model+measured"

    def has_values(self) -> bool:
        return bool(np.isfinite(self.value_dbm).any())


@dataclass
class Results:
    """Contents of ``results.csv`` keyed by ``(strategy, threshold)``; threshold is None for references."""

    series: dict[tuple[str, float | None], Series] = field(default_factory=dict)
    x_grid_m: np.ndarray = field(default_factory=lambda: np.empty(0))
    y_grid_m: np.ndarray = field(default_factory=lambda: np.empty(0))
    layout_name: str | None = None  # the RIS layout of the run (its config.yaml), for titles
    layout: object = None  # its ris_core.model.layout.Layout, for the layout figure
    kept: list = field(default_factory=list)  # kept.csv: (position index, states), a row where it changed
    num_states: int = 2  # the run's alphabet size
    kept_position: int | None = None  # the position whose kept configuration is drawn (None: the last change)
    positions_m: np.ndarray | None = None  # the run's scan positions in visiting order

    def get(self, strategy: str, threshold_dbm: float | None = None) -> Series | None:
        """The series with data for ``strategy`` (at ``threshold_dbm``), else None."""
        s = self.series.get((strategy, threshold_dbm))
        return s if s is not None and s.has_values() else None

    def thresholds(self, strategy: str) -> list[float]:
        """Ascending thresholds with data for ``strategy``."""
        return sorted(
            t for (name, t) in self.series if name == strategy and t is not None and self.get(name, t)
        )

    def algorithms(self) -> list[str]:
        """Feedback algorithms present, ``algorithm1`` first, then alphabetical."""
        names = {
            name
            for (name, t) in self.series
            if name not in REFERENCE_STRATEGIES and self.get(name, t) is not None
        }
        return sorted(names, key=lambda n: (n != PRIMARY_ALGORITHM, n))

    def grid(self, s: Series) -> np.ndarray:
        """``value_dbm`` of ``s`` as a (ny, nx) array on the common grid; NaN where not scanned."""
        out = np.full((self.y_grid_m.size, self.x_grid_m.size), np.nan)
        ix = np.searchsorted(self.x_grid_m, np.round(s.x_m, _COORD_DECIMALS))
        iy = np.searchsorted(self.y_grid_m, np.round(s.y_m, _COORD_DECIMALS))
        out[iy, ix] = s.value_dbm
        return out


def read_results(path: Path) -> Results:
    """Read a long-format ``results.csv``; unknown extra columns are ignored."""
    rows_by_key: dict[tuple[str, float | None], list[dict[str, str]]] = {}
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        for row in reader:
            strategy = (row.get("strategy") or "").strip()
            if not strategy:
                continue
            thr = _to_float(row.get("threshold_dbm"))
            key = (strategy, None if math.isnan(thr) else thr)
            rows_by_key.setdefault(key, []).append(row)

    res = Results()
    xs: set[float] = set()
    ys: set[float] = set()
    for (strategy, thr), rows in rows_by_key.items():

        def col(name: str, rows: list[dict[str, str]] = rows) -> np.ndarray:
            return np.array([_to_float(r.get(name)) for r in rows], dtype=float)

        x, y = col("x_m"), col("y_m")
        ok = np.isfinite(x) & np.isfinite(y)  # a row without a position cannot be placed
        s = Series(
            strategy=strategy,
            threshold_dbm=math.nan if thr is None else thr,
            x_m=x[ok],
            y_m=y[ok],
            power_dbm=col("power_dbm")[ok],
            measured_dbm=col("measured_dbm")[ok],
            trials=col("trials")[ok],
        )
        res.series[(strategy, thr)] = s
        xs.update(np.round(s.x_m, _COORD_DECIMALS).tolist())
        ys.update(np.round(s.y_m, _COORD_DECIMALS).tolist())
    res.x_grid_m = np.array(sorted(xs), dtype=float)
    res.y_grid_m = np.array(sorted(ys), dtype=float)
    return res


@dataclass
class Trace:
    """Trials of one (strategy, threshold, position) from ``trace.csv``, sorted by trial number."""

    strategy: str
    threshold_dbm: float
    position_index: int
    x_m: float
    y_m: float
    trial: np.ndarray
    candidate: list[str]
    kept: np.ndarray  # bool
    measured_dbm: np.ndarray
    reference_dbm: np.ndarray
    power_dbm: np.ndarray

    @property
    def trigger_dbm(self) -> float:
        """The measurement that triggered the search (trial 0 is not written; it is trial 1's reference)."""
        return float(self.reference_dbm[0]) if self.reference_dbm.size else math.nan

    def kept_after_dbm(self) -> np.ndarray:
        """Power of the configuration kept after trials 0..n: trigger, then measured if kept else reference."""
        after = np.where(self.kept, self.measured_dbm, self.reference_dbm)
        return np.concatenate([[self.trigger_dbm], after])


def _float_column(cells: Iterable[str]) -> np.ndarray:
    """Float parse of a CSV column; empty cells become NaN. One fast pass, tolerant fallback."""
    cells = list(cells)
    try:
        return np.array([float(c) if c.strip() else math.nan for c in cells], dtype=float)
    except ValueError:  # a malformed cell somewhere
        return np.array([_to_float(c) for c in cells], dtype=float)


_TRACE_NUMERIC = ("threshold_dbm", "position_index", "x_m", "y_m", "trial", "worse",
                  "measured_dbm", "reference_dbm", "kept", "power_dbm")


def read_trace(path: Path) -> list[Trace]:
    """Read ``trace.csv`` into one :class:`Trace` per (strategy, threshold, position_index)."""
    with path.open(newline="") as f:
        reader = csv.reader(f)
        header = [h.strip() for h in next(reader, [])]
        width = len(header)
        # Pad/trim so the rows transpose into columns in one zip (much faster than per-cell lookups).
        rows = [r if len(r) == width else (r + [""] * width)[:width] for r in reader if r]
    columns = dict(zip(header, zip(*rows), strict=False)) if rows else {}

    def cells(name: str) -> tuple[str, ...]:
        return columns.get(name, ("",) * len(rows))

    strategy = np.char.strip(np.asarray(cells("strategy"), dtype=str)) if rows else np.empty(0, str)
    candidate = np.char.strip(np.asarray(cells("candidate"), dtype=str)) if rows else np.empty(0, str)
    num = {name: _float_column(cells(name)) for name in _TRACE_NUMERIC}
    ok = (strategy != "") & np.isfinite(num["position_index"]) & np.isfinite(num["trial"])
    # NaN thresholds would never compare equal; group them under a sentinel instead.
    thr_key = np.where(np.isfinite(num["threshold_dbm"]), num["threshold_dbm"], np.inf)
    idx = np.flatnonzero(ok)
    order = idx[np.lexsort((num["trial"][idx], num["position_index"][idx], thr_key[idx],
                            strategy[idx]))]

    traces: list[Trace] = []
    if order.size == 0:
        return traces
    s_o, t_o, p_o = strategy[order], thr_key[order], num["position_index"][order]
    change = (s_o[1:] != s_o[:-1]) | (t_o[1:] != t_o[:-1]) | (p_o[1:] != p_o[:-1])
    bounds = np.concatenate([[0], np.flatnonzero(change) + 1, [order.size]])
    # `kept` is authoritative; if a writer left it empty, "not worse" is what Algorithm 1 keeps.
    kept_all = np.where(np.isfinite(num["kept"]), num["kept"] > 0.5, ~(num["worse"] > 0.5))
    for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
        sel = order[lo:hi]
        first = sel[0]
        traces.append(
            Trace(
                strategy=str(strategy[first]),
                threshold_dbm=float(num["threshold_dbm"][first]),
                position_index=int(num["position_index"][first]),
                x_m=float(num["x_m"][first]),
                y_m=float(num["y_m"][first]),
                trial=num["trial"][sel],
                candidate=[str(c) for c in candidate[sel]],
                kept=kept_all[sel],
                measured_dbm=num["measured_dbm"][sel],
                reference_dbm=num["reference_dbm"][sel],
                power_dbm=num["power_dbm"][sel],
            )
        )
    return traces
