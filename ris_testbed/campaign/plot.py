"""``ris-testbed campaign plot DIR --x KEY --y METRIC``: a metric of summary.csv against a grid key,
the mean per strategy with its 95 % confidence band (Student t across the replicate axis)."""

from __future__ import annotations

import argparse
import math
from collections import defaultdict
from pathlib import Path

from ris_core.errors import ConfigError

from .aggregate import read_summary_csv
from .point import METRICS

__all__ = ["plot_campaign", "cmd_plot"]


def _num(text: str) -> float:
    return float(text) if text not in ("", None) else math.nan


def plot_campaign(directory: Path, x: str, y: str, *, threshold_dbm: float | None = None,
                  strategies: list[str] | None = None, output: Path | None = None) -> Path:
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
    for r in rows:
        if r["metric"] != y or (strategies and r["strategy"] not in strategies):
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
                          + (" for these strategies/threshold" if strategies or threshold_dbm is not None else ""))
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
    ax.set_xlabel(x)
    ax.set_ylabel(y)
    ax.set_title(f"{y} vs {x}\nmean and 95 % confidence interval of the mean (Student t), "
                 f"n = {'/'.join(map(str, sorted(n)))} replicates", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    output = Path(output) if output else Path(directory) / f"{y}_vs_{x}.png"
    fig.savefig(output, dpi=120)
    plt.close(fig)
    return output


def cmd_plot(args: argparse.Namespace) -> int:
    strategies = [s.strip() for s in args.strategies.split(",") if s.strip()] if args.strategies else None
    out = plot_campaign(Path(args.dir), args.x, args.y, threshold_dbm=args.threshold_dbm, strategies=strategies,
                        output=Path(args.output) if args.output else None)
    print(f"wrote {out}")
    return 0
