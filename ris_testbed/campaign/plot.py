"""``ris-testbed campaign plot DIR --x KEY --y METRIC``: a metric of summary.csv against a grid key,
the mean per strategy with its 95 % confidence band (Student t across the replicate axis).

By default the unconfigured surfaces (``off``, ``all_on``) are left out: they sit tens of dB from
the algorithms (the gap of ``off`` to the optimum is about 44 dB) and would flatten the few dB the
algorithms differ by; ``--baselines all`` (or a list) draws them. Axes are labelled in words with
units (:func:`axis_label`); ``--format pdf|svg`` writes a vector figure for a paper."""

from __future__ import annotations

import argparse
import math
from collections import defaultdict
from pathlib import Path

from ris_core.errors import ConfigError

from ..figure_format import FORMATS, figure_format, save_figure

from .aggregate import read_summary_csv
from .point import METRICS

__all__ = ["plot_campaign", "cmd_plot", "axis_label", "DEFAULT_LEFT_OUT"]

#: Baselines left out by default: far from every algorithm, they would flatten its range.
DEFAULT_LEFT_OUT = ("off", "all_on")

# Metrics in words, with their units.
_METRIC_LABELS = {
    "median_dbm": "median received power (dBm)", "p10_dbm": "10th percentile of received power (dBm)",
    "p90_dbm": "90th percentile of received power (dBm)",
    "median_gap_to_optimum_db": "median gap to the optimum (dB)",
    "below_threshold_share": "share of positions below P_TS (model)",
    "below_threshold_share_measured": "share of positions below P_TS (measured)",
    "trials_per_position": "trials per position", "triggered_share": "share of positions that adapted",
    "median_gap_adapted_db": "median gap to the optimum after adapting (dB)",
    "max_excess_over_optimum_db": "largest excess over the optimum (dB)",
    "median_gain_over_off_db": "median gain over RIS off (dB)", "max_gain_over_off_db": "largest gain over RIS off (dB)",
    "max_gain_over_off_row_db": "largest gain over RIS off along the row (dB)",
    "outage": "outage: time share below P_TS (model)", "outage_measured": "outage: time share below P_TS (measured)",
    "adaptations": "adaptations", "trials": "trials", "drops": "drops below P_TS",
    "unrecovered_drops": "drops not recovered", "median_recover_s": "median time to recover (s)",
}
# A key's unit from its name's suffix (the config's convention: units in names).
_UNITS = (("_m_s", "m/s"), ("_dbm", "dBm"), ("_db", "dB"), ("_deg", "deg"), ("_hz", "Hz"), ("_ms", "ms"),
          ("_s", "s"), ("_m", "m"))


def axis_label(key: str) -> str:
    """``key`` in words with its unit: a metric by its name, a grid key (``scan.speed_m_s``) by its
    last part with the unit of its suffix (``speed (m/s)``)."""
    if key in _METRIC_LABELS:
        return _METRIC_LABELS[key]
    name = key.rsplit(".", 1)[-1]
    for suffix, unit in _UNITS:
        if name.endswith(suffix) and len(name) > len(suffix):
            return f"{name[: -len(suffix)].replace('_', ' ')} ({unit})"
    return name.replace("_", " ")


def _num(text: str) -> float:
    return float(text) if text not in ("", None) else math.nan


def plot_campaign(directory: Path, x: str, y: str, *, threshold_dbm: float | None = None,
                  strategies: list[str] | None = None, output: Path | None = None,
                  baselines: list[str] | str | None = None, left_out: list[str] | None = None) -> Path:
    """Draw ``y`` against ``x``; ``baselines``: None (all but DEFAULT_LEFT_OUT), ``"all"``, or the
    baselines to draw. A strategy named in ``strategies`` is drawn whatever ``baselines`` says.
    The baselines present but not drawn are appended to ``left_out``."""
    path = Path(directory) / "summary.csv"
    if not path.exists():
        raise ConfigError(f"{path}: no such file (run the campaign first)")
    keys, rows = read_summary_csv(path)
    if x == "speed_m_s":  # a continuous scan's own column (experiment.speeds_m_s swept inside each point)
        rows = [r for r in rows if r["speed_m_s"]]
    elif x not in keys:
        raise ConfigError(f"campaign plot: --x {x}: not a grid key of {path} (its keys: "
                          f"{', '.join(keys) or 'none'}; or speed_m_s for a continuous scan)")
    if y not in METRICS:
        raise ConfigError(f"campaign plot: --y {y}: not a metric (one of: {', '.join(METRICS)})")
    try:
        for r in rows:
            float(r[x])
    except ValueError:
        raise ConfigError(f"campaign plot: --x {x}: its values are not numbers") from None
    others = [k for k in keys if k != x]
    series: dict[tuple, list[tuple[float, float, float, float]]] = defaultdict(list)
    n: set[int] = set()
    dashed: dict[tuple, bool] = {}  # baselines
    dropped: set[str] = set()
    for r in rows:
        if r["metric"] != y or (strategies and r["strategy"] not in strategies):
            continue
        if r["kind"] == "baseline" and not strategies and not _baseline_drawn(r["strategy"], baselines):
            dropped.add(r["strategy"])
            continue
        thr = r["threshold_dbm"]
        if threshold_dbm is not None and thr and not math.isclose(float(thr), threshold_dbm):
            continue
        speed = f"{float(r['speed_m_s']):g} m/s" if r.get("speed_m_s") and x != "speed_m_s" else ""
        label = (r["strategy"], f"P_TS {float(thr):g} dBm" if thr else "", speed, *(f"{k}={r[k]}" for k in others))
        dashed[label] = r["kind"] == "baseline"
        series[label].append((float(r[x]), _num(r["mean"]), _num(r["ci95_low"]), _num(r["ci95_high"])))
        n.add(int(r["n"]))
    if not series:
        raise ConfigError(f"campaign plot: nothing to draw: no rows of {y} in {path}"
                          + (" for these strategies/threshold" if strategies or threshold_dbm is not None else "")
                          + (f" but of the baselines {', '.join(sorted(dropped))} (--baselines all draws them)"
                             if dropped else ""))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8.5, 4.5))
    for label, pts in series.items():
        pts.sort()
        xs, mean, lo, hi = zip(*pts)
        line, = ax.plot(xs, mean, marker="o", ms=3, ls="--" if dashed[label] else "-",
                        label=", ".join(s for s in label if s))
        if any(math.isfinite(v) for v in lo):
            ax.fill_between(xs, lo, hi, color=line.get_color(), alpha=0.2, lw=0)
    ax.set_xlabel(axis_label(x))
    ax.set_ylabel(axis_label(y))
    ax.set_title(f"{axis_label(y)} against {axis_label(x)}\nmean and 95 % confidence interval of the mean "
                 f"(Student t), n = {'/'.join(map(str, sorted(n)))} replicates", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    output = Path(output) if output else Path(directory) / f"{y}_vs_{x}.png"
    output = save_figure(fig, output, dpi=120)
    plt.close(fig)
    if left_out is not None:
        left_out.extend(sorted(dropped))
    return output


def _baseline_drawn(name: str, baselines: list[str] | str | None) -> bool:
    if baselines is None:
        return name not in DEFAULT_LEFT_OUT
    return baselines == "all" or name in baselines


def cmd_plot(args: argparse.Namespace) -> int:
    strategies = [s.strip() for s in args.strategies.split(",") if s.strip()] if args.strategies else None
    chosen = getattr(args, "baselines", None)
    baselines = chosen if chosen in (None, "all") else [b.strip() for b in chosen.split(",") if b.strip()]
    # the format: --format, else --output's suffix, else PNG
    output = Path(args.output) if args.output else None
    fmt = getattr(args, "figure_format", None) or (output.suffix[1:].lower() if output is not None
                                                   and output.suffix[1:].lower() in FORMATS else "png")
    left_out: list[str] = []
    with figure_format(fmt):
        out = plot_campaign(Path(args.dir), args.x, args.y, threshold_dbm=args.threshold_dbm, strategies=strategies,
                            output=output, baselines=baselines, left_out=left_out)
    print(f"wrote {out}")
    if left_out:
        print(f"left out the baselines {', '.join(left_out)} (far from the algorithms, they would flatten "
              "the range; --baselines all draws them)")
    return 0
