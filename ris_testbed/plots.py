"""Figures of a testbed run: power maps, row cut, histograms, convergence (paper Figs. 6-9).

``plot_results(out_dir)`` reads ``results.csv`` (one row per position and strategy) and, when present,
``trace.csv`` (one row per feedback trial) written by ``ris-testbed simulate`` or by the daemons, and
writes the figures into ``out_dir/figures/`` (PNG, or the format of ris_testbed/figure_format.py's
``figure_format`` block: ``plot --format pdf``). A continuous run's go to plots_mobility.py, the
RIS's own (layout, kept configuration) are drawn by plots_ris.py. A figure whose inputs are missing is skipped with a log line;
nothing here raises on incomplete data, because a half-finished hardware run should still be
plottable.

The grid is inferred from the unique x/y values, so any rectangular (or partially filled) scan works.
Maps use the noise-free model power ``power_dbm`` and fall back, row by row, to the UE's
``measured_dbm`` where the model column is empty (real hardware runs). A run without the Monte Carlo
baseline (the ue-agent records one strategy at one threshold) gets ``run_map``, ``run_row`` and
``run_histogram`` instead of Figs. 6-8; their titles name the column drawn and the RIS layout.
"""

from __future__ import annotations

import contextlib
import csv
import math
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ris_core.extras import require_extra
from ris_core.log import get_logger
from ris_core.records.results import RecordError, is_io_error

from .figure_format import figure_path
from .plots_base import DPI, FIGURES_SUBDIR, Skip as _Skip, plt, save_titled  # noqa: F401 - re-exported
from .plots_data import (  # the records as arrays; re-exported, callers read them from here
    _COORD_DECIMALS,
    PRIMARY_ALGORITHM,
    REFERENCE_STRATEGIES,
    Results,
    Series,
    Trace,
    read_results,
    read_trace,
)

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure


log = get_logger("ris_testbed.plots")

_CMAP = "viridis"


# --------------------------------------------------------------------------------------------
# Drawing helpers
# --------------------------------------------------------------------------------------------


def _edges_cm(centres_m: np.ndarray) -> np.ndarray:
    """Cell edges (cm) around grid centres, midway between neighbours; works for uneven grids."""
    c = centres_m * 100.0
    if c.size == 1:
        return np.array([c[0] - 1.0, c[0] + 1.0])
    mid = (c[:-1] + c[1:]) / 2
    return np.concatenate([[2 * c[0] - mid[0]], mid, [2 * c[-1] - mid[-1]]])


def _finite_range(arrays: Iterable[np.ndarray]) -> tuple[float, float]:
    vals = np.concatenate([np.ravel(a)[np.isfinite(np.ravel(a))] for a in arrays])
    if vals.size == 0:
        raise _Skip("no finite values")
    lo, hi = float(vals.min()), float(vals.max())
    if hi - lo < 1e-9:  # a flat map still needs a non-degenerate colour bar
        lo, hi = lo - 0.5, hi + 0.5
    return lo, hi


def _map(
    fig: Figure,
    ax: Axes,
    res: Results,
    grid_dbm: np.ndarray,
    title: str,
    vmin: float,
    vmax: float,
    *,
    cmap: str = _CMAP,
    label: str = "received power (dBm)",
) -> None:
    """One power map: x horizontal, y vertical, in cm, with its own colour bar."""
    mesh = ax.pcolormesh(
        _edges_cm(res.x_grid_m),
        _edges_cm(res.y_grid_m),
        np.ma.masked_invalid(grid_dbm),
        cmap=cmap,
        vmin=vmin,
        vmax=vmax,
        shading="flat",
    )
    ax.set_aspect("equal")
    ax.set_xlabel("x (cm)")
    ax.set_ylabel("y (cm)")
    ax.set_title(title, fontsize=10)
    fig.colorbar(mesh, ax=ax, label=label, shrink=0.9)


def _fmt_thr(t: float) -> str:
    return f"{t:g} dBm"


_save = save_titled  # module-level, so a test may replace it for this module's figures


def _threshold_colours(thresholds: list[float]) -> dict[float, tuple]:
    cmap = plt.get_cmap("plasma")
    n = max(len(thresholds), 1)
    # Stop before plasma's pale yellow end, which is unreadable on white.
    return {t: cmap(0.1 + 0.75 * i / max(n - 1, 1)) for i, t in enumerate(thresholds)}


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------


def _fig6(res: Results, fig_dir: Path, row_x_m: float, traces: list[Trace]) -> Path:
    mc = res.get("mc")
    thresholds = res.thresholds(PRIMARY_ALGORITHM)
    if mc is None or not thresholds:
        raise _Skip("needs strategies mc and algorithm1")
    thr = thresholds[-1]
    alg = res.get(PRIMARY_ALGORITHM, thr)
    assert alg is not None
    g_mc, g_alg = res.grid(mc), res.grid(alg)
    vmin, vmax = _finite_range([g_mc, g_alg])
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.2), constrained_layout=True)
    _map(fig, axes[0], res, g_mc, f"MC benchmark (position known)\nmedian {np.nanmedian(g_mc):.1f} dBm",
         vmin, vmax)
    _map(fig, axes[1], res, g_alg,
         f"Algorithm 1, $P_{{TS}}$ = {_fmt_thr(thr)} ({alg.source})\nmedian {np.nanmedian(g_alg):.1f} dBm",
         vmin, vmax)
    fig.suptitle("Received power: Monte Carlo benchmark vs single-bit feedback (Fig. 6)")
    return _save(fig, fig_dir / "fig6_mc_vs_algorithm1.png", res.layout_name)


def _fig7(res: Results, fig_dir: Path, row_x_m: float, traces: list[Trace]) -> Path:
    thresholds = res.thresholds(PRIMARY_ALGORITHM)
    if len(thresholds) < 2:
        raise _Skip(f"needs two algorithm1 thresholds, found {len(thresholds)}")
    chosen = [-70.0, -65.0] if {-70.0, -65.0} <= set(thresholds) else thresholds[:2]
    series = [res.get(PRIMARY_ALGORITHM, t) for t in chosen]
    grids = [res.grid(s) for s in series if s is not None]
    vmin, vmax = _finite_range(grids)
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.2), constrained_layout=True)
    for ax, t, s, g in zip(axes, chosen, series, grids, strict=True):
        finite = g[np.isfinite(g)]  # holes in the scan must not count as "above threshold"
        below = float(np.mean(finite < t) * 100) if finite.size else math.nan
        _map(fig, ax, res, g,
             f"Algorithm 1, $P_{{TS}}$ = {_fmt_thr(t)} ({s.source})\n"
             f"median {np.nanmedian(g):.1f} dBm, {below:.0f}% of points below $P_{{TS}}$",
             vmin, vmax)
    fig.suptitle("Received power over the area for two thresholds (Fig. 7)")
    return _save(fig, fig_dir / "fig7_thresholds.png", res.layout_name)


def _row(res: Results, s: Series, x_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(y_m, value_dbm) of ``s`` on grid column ``x_m``, sorted by y."""
    sel = np.isclose(np.round(s.x_m, _COORD_DECIMALS), x_m)
    order = np.argsort(s.y_m[sel])
    return s.y_m[sel][order], s.value_dbm[sel][order]


def _fig8(res: Results, fig_dir: Path, row_x_m: float, traces: list[Trace]) -> Path:
    off = res.get("off")
    thresholds = res.thresholds(PRIMARY_ALGORITHM)
    if off is None or not thresholds or res.x_grid_m.size == 0:
        raise _Skip("needs strategies off and algorithm1")
    x_m = float(res.x_grid_m[np.argmin(np.abs(res.x_grid_m - row_x_m))])
    y_off, p_off = _row(res, off, x_m)
    colours = _threshold_colours(thresholds)
    fig, ax = plt.subplots(figsize=(9, 5), constrained_layout=True)
    ax.plot(y_off * 100, p_off, "k-o", ms=3, lw=1.5, label="RIS off")
    best: tuple[float, float, float, float] | None = None  # gain, y_cm, p_alg, p_off
    for t in thresholds:
        s = res.get(PRIMARY_ALGORITHM, t)
        assert s is not None
        y, p = _row(res, s, x_m)
        c = colours[t]
        ax.plot(y * 100, p, "-o", ms=3, color=c, label=f"Algorithm 1, $P_{{TS}}$ = {_fmt_thr(t)}")
        ax.axhline(t, ls="--", lw=1, color=c)
        # Gain is only defined where both were observed at the same y.
        common, i_alg, i_off = np.intersect1d(
            np.round(y, _COORD_DECIMALS), np.round(y_off, _COORD_DECIMALS), return_indices=True
        )
        gain = p[i_alg] - p_off[i_off]
        if np.isfinite(gain).any():
            k = int(np.nanargmax(gain))
            if best is None or gain[k] > best[0]:
                best = (float(gain[k]), float(common[k] * 100), float(p[i_alg][k]), float(p_off[i_off][k]))
    if best is not None:
        g, y_cm, p_hi, p_lo = best
        ax.annotate("", xy=(y_cm, p_hi), xytext=(y_cm, p_lo),
                    arrowprops={"arrowstyle": "<->", "color": "tab:red", "lw": 1.5})
        ax.annotate(f"max gain {g:.1f} dB", xy=(y_cm, (p_hi + p_lo) / 2), xytext=(6, 0),
                    textcoords="offset points", color="tab:red", va="center", fontsize=10,
                    bbox={"boxstyle": "round", "fc": "white", "ec": "tab:red", "alpha": 0.85})
    ax.set_xlabel("y (cm)")
    ax.set_ylabel("received power (dBm)")
    ax.set_title(f"Received power along the row x = {x_m * 100:.0f} cm: RIS off vs Algorithm 1 "
                 f"(dashed: thresholds) (Fig. 8)", fontsize=10)
    ax.grid(alpha=0.3)
    # Outside the axes: inside, it inevitably hides part of some curve.
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return _save(fig, fig_dir / "fig8_row.png", res.layout_name)


def _clip_tall_bin(ax: Axes, labels: list[str], vals: list[np.ndarray], bins: np.ndarray) -> None:
    """Keep a histogram readable when one series sits in one bin (RIS off without a direct path
    is the same power everywhere): the y axis is cut above the other series and the tall bar is
    labelled with its count, instead of squashing every other histogram flat."""
    if len(vals) < 2:
        return
    peaks = [int(np.histogram(v, bins=bins)[0].max()) if v.size else 0 for v in vals]
    tallest = int(np.argmax(peaks))
    rest = max(p for i, p in enumerate(peaks) if i != tallest)
    if rest == 0 or peaks[tallest] < 3 * rest:
        return
    top = 1.25 * rest
    ax.set_ylim(0, top)
    counts = np.histogram(vals[tallest], bins=bins)[0]
    k = int(np.argmax(counts))
    ax.annotate(f"{labels[tallest]}: {counts[k]} positions in this bin (axis cut)",
                xy=((bins[k] + bins[k + 1]) / 2, top), xytext=(6, -14), textcoords="offset points",
                fontsize=8, va="top", arrowprops={"arrowstyle": "-", "lw": 0.8},
                bbox={"boxstyle": "round", "fc": "white", "ec": "0.5", "alpha": 0.85})


def _fig9(res: Results, fig_dir: Path, row_x_m: float, traces: list[Trace]) -> Path:
    off = res.get("off")
    thresholds = res.thresholds(PRIMARY_ALGORITHM)
    if off is None and not thresholds:
        raise _Skip("needs strategy off or algorithm1")
    data: list[tuple[str, np.ndarray, object]] = []
    if off is not None:
        data.append(("RIS off", off.value_dbm, "0.35"))
    colours = _threshold_colours(thresholds)
    for t in thresholds:
        s = res.get(PRIMARY_ALGORITHM, t)
        assert s is not None
        data.append((f"$P_{{TS}}$ = {_fmt_thr(t)}", s.value_dbm, colours[t]))
    vals = [v[np.isfinite(v)] for _, v, _ in data]
    lo, hi = _finite_range(vals)
    bins = np.linspace(math.floor(lo), math.ceil(hi), 41)
    fig, ax = plt.subplots(figsize=(9, 5), constrained_layout=True)
    for (label, _, colour), v in zip(data, vals, strict=True):
        ax.hist(v, bins=bins, histtype="stepfilled", alpha=0.3, color=colour)
        ax.hist(v, bins=bins, histtype="step", lw=1.5, color=colour,
                label=f"{label} (median {np.median(v):.1f} dBm)")
    for t in thresholds:
        ax.axvline(t, ls="--", lw=1, color=colours[t])
    _clip_tall_bin(ax, [label for label, _, _ in data], vals, bins)
    ax.set_xlabel("received power (dBm)")
    ax.set_ylabel("number of positions")
    drawn = [name for name, present in (("RIS off", off is not None), ("Algorithm 1 per threshold", bool(thresholds)))
             if present]  # only the series drawn: a run without the off baseline has none
    ax.set_title(f"Histogram of received power over the area: {' and '.join(drawn)} (Fig. 9)", fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, fig_dir / "fig9_histograms.png", res.layout_name)


def _optimum_map(res: Results, fig_dir: Path, row_x_m: float, traces: list[Trace]) -> Path:
    opt = res.get("optimum")
    if opt is None:
        raise _Skip("needs strategy optimum")
    g_opt = res.grid(opt)
    thresholds = res.thresholds(PRIMARY_ALGORITHM)
    alg = res.get(PRIMARY_ALGORITHM, thresholds[-1]) if thresholds else None
    if alg is None:
        fig, ax = plt.subplots(figsize=(6, 5.2), constrained_layout=True)
        vmin, vmax = _finite_range([g_opt])
        _map(fig, ax, res, g_opt, f"Exact optimum, median {np.nanmedian(g_opt):.1f} dBm", vmin, vmax)
    else:
        fig, axes = plt.subplots(1, 2, figsize=(11, 5.2), constrained_layout=True)
        vmin, vmax = _finite_range([g_opt])
        _map(fig, axes[0], res, g_opt, f"Exact optimum\nmedian {np.nanmedian(g_opt):.1f} dBm", vmin, vmax)
        gap = g_opt - res.grid(alg)
        gmin, gmax = _finite_range([gap])
        _map(fig, axes[1], res, gap,
             f"Gap optimum − Algorithm 1 ($P_{{TS}}$ = {_fmt_thr(thresholds[-1])})\n"
             f"median {np.nanmedian(gap):.1f} dB",
             min(gmin, 0.0), gmax, cmap="magma_r", label="gap (dB)")
    fig.suptitle("Optimum RIS configuration per position")
    return _save(fig, fig_dir / "optimum_map.png", res.layout_name)


def pick_convergence_trace(traces: list[Trace], strategy: str = PRIMARY_ALGORITHM) -> Trace | None:
    """The triggered position with the most trials at the lowest threshold of ``strategy``.

    Ties go to the lowest position index so that the choice is reproducible.
    """
    cands = [t for t in traces if t.strategy == strategy and t.trial.size]
    if not cands:
        return None
    with_thr = [t for t in cands if not math.isnan(t.threshold_dbm)]
    if with_thr:
        lowest = min(t.threshold_dbm for t in with_thr)
        cands = [t for t in with_thr if t.threshold_dbm == lowest]
    return max(cands, key=lambda t: (t.trial.size, -t.position_index))


def _convergence(res: Results, fig_dir: Path, row_x_m: float, traces: list[Trace]) -> Path:
    tr = pick_convergence_trace(traces)
    if tr is None:
        raise _Skip("needs algorithm1 rows in trace.csv")
    thr = tr.threshold_dbm
    fig, ax = plt.subplots(figsize=(9, 5), constrained_layout=True)
    x0 = np.concatenate([[0.0], tr.trial])
    ax.step(x0, tr.kept_after_dbm(), where="post", color="k", lw=1.5, label="kept configuration (UE)")
    ax.plot(tr.trial, tr.reference_dbm, ".", color="0.5", ms=4, label="reference before trial")
    ax.plot([0], [tr.trigger_dbm], "s", color="k", ms=6, label="trigger measurement")
    kept = tr.kept
    ax.plot(tr.trial[kept], tr.measured_dbm[kept], "o", color="tab:green", ms=5,
            label=f"candidate kept ({int(kept.sum())})")
    ax.plot(tr.trial[~kept], tr.measured_dbm[~kept], "x", color="tab:red", ms=5,
            label=f"candidate reverted ({int((~kept).sum())})")
    if np.isfinite(tr.power_dbm).any():
        ax.plot(tr.trial, tr.power_dbm, "-", color="tab:blue", lw=0.8, alpha=0.7,
                label="candidate model power")
    if not math.isnan(thr):
        ax.axhline(thr, ls="--", color="tab:orange", lw=1, label=f"$P_{{TS}}$ = {_fmt_thr(thr)}")
    ax.set_xlabel("trial")
    ax.set_ylabel("received power (dBm)")
    ax.set_title(f"Algorithm 1 convergence at position {tr.position_index} "
                 f"(x = {tr.x_m * 100:.0f} cm, y = {tr.y_m * 100:.0f} cm), {tr.trial.size} trials",
                 fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    return _save(fig, fig_dir / "convergence.png", res.layout_name)


def _panel_grid(n: int) -> tuple[Figure, list[Axes]]:
    cols = min(n, 2)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.5 * cols, 4.2 * rows), squeeze=False,
                             constrained_layout=True)
    flat = list(axes.ravel())
    for ax in flat[n:]:
        ax.set_visible(False)
    return fig, flat[:n]


def _gap_cdf(res: Results, fig_dir: Path, row_x_m: float, traces: list[Trace]) -> Path:
    algos = res.algorithms()
    if len(algos) < 2:
        raise _Skip(f"needs more than one feedback algorithm, found {algos}")
    opt = res.get("optimum")
    if opt is None:
        raise _Skip("needs strategy optimum")
    g_opt = res.grid(opt)
    thresholds = sorted({t for a in algos for t in res.thresholds(a)})
    fig, axes = _panel_grid(len(thresholds))
    mc = res.get("mc")
    for ax, t in zip(axes, thresholds, strict=True):
        curves = [(a, res.get(a, t)) for a in algos]
        if mc is not None:
            curves.append(("mc (position known)", mc))
        for name, s in curves:
            if s is None:
                continue
            gap = (g_opt - res.grid(s)).ravel()
            gap = np.sort(gap[np.isfinite(gap)])
            if gap.size == 0:
                continue
            ls = ":" if s is mc else "-"
            ax.step(gap, np.arange(1, gap.size + 1) / gap.size, where="post", ls=ls,
                    label=f"{name} (median {np.median(gap):.1f} dB)")
        ax.set_title(f"$P_{{TS}}$ = {_fmt_thr(t)}", fontsize=10)
        ax.set_xlabel("gap to optimum (dB)")
        ax.set_ylabel("fraction of positions")
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    fig.suptitle("CDF of the gap to the exact optimum per feedback algorithm")
    return _save(fig, fig_dir / "gap_cdf.png", res.layout_name)


def _power_vs_trial(res: Results, fig_dir: Path, row_x_m: float, traces: list[Trace]) -> Path:
    algos = res.algorithms() if res.series else sorted(
        {t.strategy for t in traces if t.strategy not in REFERENCE_STRATEGIES})
    traced = sorted({t.strategy for t in traces if t.strategy in algos and t.trial.size},
                    key=lambda n: (n != PRIMARY_ALGORITHM, n))
    if len(algos) < 2 or len(traced) < 1:
        raise _Skip(f"needs more than one feedback algorithm with trace rows, found {traced}")
    thresholds = sorted({t.threshold_dbm for t in traces
                         if t.strategy in traced and not math.isnan(t.threshold_dbm)})
    if not thresholds:
        raise _Skip("trace rows have no threshold")
    fig, axes = _panel_grid(len(thresholds))
    for ax, thr in zip(axes, thresholds, strict=True):
        for name in traced:
            group = [t for t in traces if t.strategy == name and t.threshold_dbm == thr and t.trial.size]
            if not group:
                continue
            curves = [t.kept_after_dbm() for t in group]
            n = max(c.size for c in curves)
            # A finished search holds its configuration, so carry each curve's last value forward.
            padded = np.array([np.concatenate([c, np.full(n - c.size, c[-1])]) for c in curves])
            ax.plot(np.arange(n), np.nanmean(padded, axis=0), lw=1.5,
                    label=f"{name} ({len(group)} triggered positions)")
        ax.axhline(thr, ls="--", color="0.4", lw=1)
        ax.set_title(f"$P_{{TS}}$ = {_fmt_thr(thr)}", fontsize=10)
        ax.set_xlabel("trial")
        ax.set_ylabel("mean kept power (dBm)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    fig.suptitle("Power of the kept configuration vs trial, averaged over triggered positions")
    return _save(fig, fig_dir / "power_vs_trial.png", res.layout_name)


# --- a run without the paper's baselines (the daemons, hardware) -----------------------------
# The ue-agent records only its own strategy at one threshold: no mc/off/optimum. These three
# figures draw what such a run holds, so it can be looked at as the paper looks at a simulation.

_SOURCE_TEXT = {
    "model": "model power (power_dbm)",
    "measured": "measured power (measured_dbm)",
    "model+measured": "model power, measured where absent (power_dbm / measured_dbm)",
}


def _run_series(res: Results) -> list[Series]:
    """The feedback series of a run that has no Monte Carlo baseline (else: the paper's figures)."""
    if res.get("mc") is not None:
        raise _Skip("the run has the mc baseline: fig6-fig9 draw it")
    out = [res.get(a, t) for a in res.algorithms() for t in res.thresholds(a)]
    out = [s for s in out if s is not None]
    if not out:
        raise _Skip("no feedback strategy with recorded power")
    return out


def _label(s: Series) -> str:
    return f"{s.strategy}, $P_{{TS}}$ = {_fmt_thr(s.threshold_dbm)}"


def _with_layout(title: str, res: Results) -> str:
    return f"{title} — RIS {res.layout_name}" if res.layout_name else title


def _run_map(res: Results, fig_dir: Path, row_x_m: float, traces: list[Trace]) -> Path:
    series = _run_series(res)
    grids = [res.grid(s) for s in series]
    vmin, vmax = _finite_range(grids)
    fig, axes = _panel_grid(len(series))
    for ax, s, g in zip(axes, series, grids, strict=False):
        finite = g[np.isfinite(g)]
        _map(fig, ax, res, g,
             f"{_label(s)}\n{_SOURCE_TEXT[s.source]}, median {np.median(finite):.1f} dBm, "
             f"{finite.size} positions", vmin, vmax)
    fig.suptitle(_with_layout("Recorded received power per position", res))
    return _save(fig, fig_dir / "run_map.png", res.layout_name)


def _run_row(res: Results, fig_dir: Path, row_x_m: float, traces: list[Trace]) -> Path:
    series = _run_series(res)
    if res.x_grid_m.size == 0:
        raise _Skip("no positions")
    x_m = float(res.x_grid_m[np.argmin(np.abs(res.x_grid_m - row_x_m))])
    fig, ax = plt.subplots(figsize=(9, 5), constrained_layout=True)
    colours = plt.get_cmap("tab10")
    for i, s in enumerate(series):
        y, p = _row(res, s, x_m)
        ax.plot(y * 100, p, "-o", ms=3, color=colours(i % 10), label=f"{_label(s)} ({s.source})")
        ax.axhline(s.threshold_dbm, ls="--", lw=1, color=colours(i % 10))
    sources = {_SOURCE_TEXT[s.source] for s in series}
    ax.set_xlabel("y (cm)")
    ax.set_ylabel("received power (dBm)")
    ax.set_title(_with_layout(f"Recorded power along the row x = {x_m * 100:.0f} cm (dashed: $P_{{TS}}$)\n"
                              f"{'; '.join(sorted(sources))}", res), fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return _save(fig, fig_dir / "run_row.png", res.layout_name)


def _run_histogram(res: Results, fig_dir: Path, row_x_m: float, traces: list[Trace]) -> Path:
    series = _run_series(res)
    vals = [s.value_dbm[np.isfinite(s.value_dbm)] for s in series]
    lo, hi = _finite_range(vals)
    bins = np.linspace(math.floor(lo), math.ceil(hi), 41)
    colours = plt.get_cmap("tab10")
    fig, ax = plt.subplots(figsize=(9, 5), constrained_layout=True)
    for i, (s, v) in enumerate(zip(series, vals, strict=True)):
        c = colours(i % 10)
        ax.hist(v, bins=bins, histtype="stepfilled", alpha=0.3, color=c)
        ax.hist(v, bins=bins, histtype="step", lw=1.5, color=c,
                label=f"{_label(s)} ({s.source}, median {np.median(v):.1f} dBm)")
        ax.axvline(s.threshold_dbm, ls="--", lw=1, color=c)
    sources = {_SOURCE_TEXT[s.source] for s in series}
    ax.set_xlabel("received power (dBm)")
    ax.set_ylabel("number of positions")
    ax.set_title(_with_layout(f"Histogram of recorded power over the area\n{'; '.join(sorted(sources))}", res),
                 fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, fig_dir / "run_histogram.png", res.layout_name)


# The RIS's own figures live in plots_ris.py (re-exported: ``plots.draw_layout`` and the rest).
from .plots_ris import (  # noqa: E402
    STATE_COLOURS,
    _kept_figure,
    _layout_figure,
    configuration_at,
    draw_configuration,
    draw_layout,
    read_kept,
)


_FIGURES: list[tuple[str, Callable[[Results, Path, float, list[Trace]], Path]]] = [
    ("fig6_mc_vs_algorithm1", _fig6),
    ("fig7_thresholds", _fig7),
    ("fig8_row", _fig8),
    ("fig9_histograms", _fig9),
    ("optimum_map", _optimum_map),
    ("convergence", _convergence),
    ("gap_cdf", _gap_cdf),
    ("power_vs_trial", _power_vs_trial),
    ("run_map", _run_map),
    ("run_row", _run_row),
    ("run_histogram", _run_histogram),
    # through this module's _save, looked up when drawn
    ("layout", lambda *args: _layout_figure(*args, save=_save)),
    ("kept_configuration", lambda *args: _kept_figure(*args, save=_save)),
]


def layout_name(run_dir: Path) -> str | None:
    """The RIS layout named in the run's ``config.yaml`` (a layout file by its file name), or None."""
    try:
        import yaml

        cfg = yaml.safe_load((Path(run_dir) / "config.yaml").read_text())
        name = cfg["scenario"]["ris"]["layout"]
    except Exception:  # no or odd config: the titles go without the name, the figures still draw
        return None
    return Path(str(name)).name if name else None


def run_layout(run_dir: Path):
    """The run's ``ris_core.model.layout.Layout`` from its ``config.yaml``, or None when it cannot be built."""
    path = Path(run_dir) / "config.yaml"
    if not path.is_file():
        return None
    try:
        from ris_core.config import load_config
        from ris_core.model.signal_model import layout_from_config

        return layout_from_config(load_config(path))
    except Exception as exc:  # an old or hand-edited config: every other figure still draws
        log.info("layout unavailable", path=str(path), error=str(exc))
        return None


def plot_results(out_dir: Path, *, row_x_m: float = 0.92, position_index: int | None = None) -> list[Path]:
    """Write every figure the data in ``out_dir`` supports into ``out_dir/figures/``.

    Reads ``results.csv`` and ``trace.csv`` (either may be absent). ``row_x_m`` selects the row for
    the Fig. 8 cut (the nearest grid x is used); ``position_index`` the position whose kept
    configuration is drawn (default: the last where it changed). Returns the written figure paths in a fixed order;
    figures whose inputs are missing are skipped with a log line, never an exception.
    """
    out_dir = Path(out_dir)
    require_extra(extra="plots", feature="drawing figures")  # before any figure's own error handling
    if (out_dir / "timeline.csv").is_file() and not (out_dir / "results.csv").is_file():
        from .plots_mobility import plot_mobility  # a continuous scan: its own figures

        return plot_mobility(out_dir)
    results_path, trace_path = out_dir / "results.csv", out_dir / "trace.csv"
    res = Results()
    traces: list[Trace] = []
    for path, reader in ((results_path, "results"), (trace_path, "trace")):
        if not path.is_file():
            log.info("input missing", path=str(path))
            continue
        try:
            if reader == "results":
                res = read_results(path)
            else:
                traces = read_trace(path)
        except (OSError, csv.Error, UnicodeDecodeError) as exc:
            log.warning("input unreadable", path=str(path), error=str(exc))

    res.layout_name = layout_name(out_dir)
    res.layout = run_layout(out_dir)
    res.kept_position = position_index
    if (out_dir / "kept.csv").is_file():
        try:
            res.kept = read_kept(out_dir / "kept.csv")
        except (OSError, csv.Error, UnicodeDecodeError) as exc:
            log.warning("input unreadable", path=str(out_dir / "kept.csv"), error=str(exc))
    with contextlib.suppress(Exception):  # no or odd config: the figure goes without x, y
        from ris_core.config import load_config
        from ris_core.model.scan import scan_positions

        run_cfg = load_config(out_dir / "config.yaml")
        res.positions_m = scan_positions(run_cfg)
        res.num_states = len(run_cfg["scenario"]["ris"]["alphabet"])
    fig_dir = out_dir / FIGURES_SUBDIR
    fig_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for name, build in _FIGURES:
        try:
            path = build(res, fig_dir, row_x_m, traces)
        except _Skip as exc:
            log.debug("figure skipped", figure=name, reason=str(exc))
            plt.close("all")
            continue
        except Exception as exc:  # a bad column must not cost the other figures
            if is_io_error(exc):  # a full or failing disk costs them all: one line, exit 74
                plt.close("all")
                raise RecordError(figure_path(fig_dir / f"{name}.png"), exc) from None
            log.warning("figure failed", figure=name, error=repr(exc))
            plt.close("all")
            continue
        log.debug("figure written", figure=name, path=str(path))
        written.append(path)
    return written
