"""``ris-testbed compare RUN_A RUN_B [RUN_C ...]``: runs overlaid (hardware against simulate, two
ue-agent runs, a run against its repeats); each run after the first is compared with RUN_A.

Reads the run directories' ``results.csv`` (as ``ris-testbed plot`` does: model power
``power_dbm`` where recorded, else the UE's ``measured_dbm``), matches them per strategy and
threshold present in both and per position present in both, prints a table (positions in common,
median of each, median and maximum absolute difference A - B in dB) and writes one figure: per
strategy, the map of A, the map of B on the same colour scale, and the difference map.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ris_core.extras import require_extra
from ris_core.records.results import EX_IOERR, RecordError, is_io_error

from . import plots
from .figure_format import FORMATS, figure_format
from .plots import Results, Series, plt

__all__ = ["Comparison", "compare_runs", "format_comparison", "register"]

# The figure shows at most this many strategies (one row each); the table lists them all.
MAX_ROWS = 4


@dataclass
class Comparison:
    """One strategy at one threshold in both runs, on the positions they share."""

    strategy: str
    threshold_dbm: float | None
    x_m: np.ndarray
    y_m: np.ndarray
    a_dbm: np.ndarray
    b_dbm: np.ndarray
    source_a: str  # model / measured / model+measured: which column each run's power came from
    source_b: str

    @property
    def diff_db(self) -> np.ndarray:
        return self.a_dbm - self.b_dbm

    def label(self) -> str:
        thr = "" if self.threshold_dbm is None else f", P_TS = {self.threshold_dbm:g} dBm"
        return f"{self.strategy}{thr}"


def _keyed(s: Series) -> dict[tuple[float, float], float]:
    xy = zip(np.round(s.x_m, 6).tolist(), np.round(s.y_m, 6).tolist(), strict=True)
    return {k: v for k, v in zip(xy, s.value_dbm.tolist(), strict=True) if math.isfinite(v)}


def compare_runs(a: Results, b: Results) -> list[Comparison]:
    """Every (strategy, threshold) with recorded power in both runs, feedback algorithms first."""
    out = []
    keys = [k for k in a.series if k in b.series and a.get(*k) is not None and b.get(*k) is not None]
    keys.sort(key=lambda k: (k[0] in plots.REFERENCE_STRATEGIES, k[0] != plots.PRIMARY_ALGORITHM, k[0],
                             -math.inf if k[1] is None else k[1]))
    for strategy, thr in keys:
        sa, sb = a.series[(strategy, thr)], b.series[(strategy, thr)]
        pa, pb = _keyed(sa), _keyed(sb)
        common = sorted(set(pa) & set(pb))
        if not common:
            continue
        xy = np.array(common, dtype=float)
        out.append(Comparison(strategy, thr, xy[:, 0], xy[:, 1], np.array([pa[k] for k in common]),
                              np.array([pb[k] for k in common]), sa.source, sb.source))
    return out


def format_comparison(comparisons: list[Comparison], name_a: str, name_b: str) -> str:
    head = (f"{'strategy':<22}{'P_TS':>7}{'common':>8}{'median A':>10}{'median B':>10}"
            f"{'med |A-B|':>11}{'max |A-B|':>11}  power A / B")
    lines = [f"A = {name_a}", f"B = {name_b}", head, "-" * len(head)]
    for c in comparisons:
        d = np.abs(c.diff_db)
        thr = "" if c.threshold_dbm is None else f"{c.threshold_dbm:g}"
        lines.append(f"{c.strategy:<22}{thr:>7}{len(d):>8}{np.median(c.a_dbm):>10.2f}{np.median(c.b_dbm):>10.2f}"
                     f"{np.median(d):>11.2f}{np.max(d):>11.2f}  {c.source_a} / {c.source_b}")
    lines.append("powers in dBm over the positions both runs recorded (model power where recorded, else "
                 "measured); |A-B| in dB")
    return "\n".join(lines)


def _grid(xg: np.ndarray, yg: np.ndarray, c: Comparison, values: np.ndarray) -> np.ndarray:
    g = np.full((yg.size, xg.size), np.nan)
    g[np.searchsorted(yg, c.y_m), np.searchsorted(xg, c.x_m)] = values
    return g


def plot_comparison(comparisons: list[Comparison], path: Path, name_a: str, name_b: str,
                    layout: str | None = None) -> Path:
    shown = comparisons[:MAX_ROWS]
    fig, axes = plt.subplots(len(shown), 3, figsize=(16, 4.6 * len(shown)), squeeze=False,
                             constrained_layout=True)
    for row, c in zip(axes, shown, strict=True):
        res = Results()  # the grid of this strategy's common positions, for plots' map drawing
        res.x_grid_m, res.y_grid_m = np.unique(c.x_m), np.unique(c.y_m)
        ga = _grid(res.x_grid_m, res.y_grid_m, c, c.a_dbm)
        gb = _grid(res.x_grid_m, res.y_grid_m, c, c.b_dbm)
        gd = _grid(res.x_grid_m, res.y_grid_m, c, c.diff_db)
        vmin, vmax = plots._finite_range([ga, gb])
        plots._map(fig, row[0], res, ga, f"A: {name_a}\n{c.label()} ({c.source_a}), median "
                   f"{np.median(c.a_dbm):.1f} dBm", vmin, vmax)
        plots._map(fig, row[1], res, gb, f"B: {name_b}\n{c.label()} ({c.source_b}), median "
                   f"{np.median(c.b_dbm):.1f} dBm", vmin, vmax)
        lim = max(float(np.max(np.abs(c.diff_db))), 0.01)  # symmetric: 0 dB is the middle colour
        plots._map(fig, row[2], res, gd, f"A - B, {c.label()}\nmedian |A-B| {np.median(np.abs(c.diff_db)):.2f} dB, "
                   f"{len(c.diff_db)} positions", -lim, lim, cmap="RdBu_r", label="A - B (dB)")
    title = "Two runs compared"
    fig.suptitle(f"{title} — RIS {layout}" if layout else title)
    path.parent.mkdir(parents=True, exist_ok=True)
    return plots._save(fig, path)


def _load(run: Path) -> Results:
    return plots.read_results(run / "results.csv")


def _figure_names(runs: list[Path]) -> list[str]:
    """``compare_<name>`` per run after the first; runs of one name (a/run, b/run) get -2, -3."""
    names, seen = [], {}
    for run in runs[1:]:
        base = run.resolve().name
        seen[base] = seen.get(base, 0) + 1
        names.append(f"compare_{base}" + (f"-{seen[base]}" if seen[base] > 1 else ""))
    return names


def _cmd_compare(args: argparse.Namespace) -> int:
    require_extra(extra="plots", feature="compare")
    runs = [args.run_a, *args.runs]
    if args.out is not None and len(runs) > 2:
        print("ris-testbed compare: --out names one figure: it takes two runs (with more, each figure "
              "goes to RUN_A/figures/compare_<name>)", file=sys.stderr)
        return 2
    for run in runs:
        if not (run / "results.csv").is_file():
            print(f"ris-testbed compare: no results.csv in {run}", file=sys.stderr)
            return 2
    try:
        loaded = [_load(run) for run in runs]
    except (OSError, UnicodeDecodeError) as exc:
        print(f"ris-testbed compare: cannot read the results: {exc}", file=sys.stderr)
        return 2
    name_a = str(args.run_a)
    pairs = [(run, compare_runs(loaded[0], res)) for run, res in zip(runs[1:], loaded[1:], strict=True)]
    for run, comparisons in pairs:
        if not comparisons:
            print(f"ris-testbed compare: {name_a} and {run} have no strategy, threshold and position in common",
                  file=sys.stderr)
            return 1
    # the format: --format, else --out's suffix, else PNG
    fmt = args.figure_format or (args.out.suffix[1:].lower() if args.out is not None
                                 and args.out.suffix[1:].lower() in FORMATS else "png")
    tables = []
    with figure_format(fmt):
        for (run, comparisons), name in zip(pairs, _figure_names(runs), strict=True):
            out = args.out or args.run_a / plots.FIGURES_SUBDIR / f"{name}.{fmt}"
            layouts = {plots.layout_name(args.run_a), plots.layout_name(run)} - {None}
            try:
                path = plot_comparison(comparisons, out, name_a, str(run), " / ".join(sorted(layouts)) or None)
            except OSError as exc:
                if is_io_error(exc):
                    print(f"ris-testbed compare: error: {RecordError(out, exc)}", file=sys.stderr)
                    return EX_IOERR
                raise
            tables.append(format_comparison(comparisons, name_a, str(run)))
            tables.append(f"wrote {path}")
    print("\n".join(tables))
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "compare", help="overlay run directories: maps side by side, their difference, a table",
        description="Compare RUN_A with each other run, per strategy and threshold present in both, on the "
                    "positions both recorded (model power where recorded, else measured power): one table "
                    "and one figure per run after RUN_A.")
    p.add_argument("run_a", type=Path, metavar="RUN_A", help="run directory (results.csv): the reference")
    p.add_argument("runs", type=Path, nargs="+", metavar="RUN_B", help="run directories to compare with RUN_A")
    p.add_argument("--out", type=Path, default=None,
                   help="figure path, for two runs (default: RUN_A/figures/compare_<name of RUN_B>.<format>)")
    p.add_argument("--format", choices=FORMATS, default=None, dest="figure_format",
                   help="figure file format: png, or pdf / svg (vector); default: --out's suffix, else png")
    p.set_defaults(func=_cmd_compare)
