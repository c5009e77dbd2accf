"""Figures of a continuous-mobility run (``scan.mode: continuous``).

``plot_mobility(out_dir)`` reads ``summary.json`` and ``timeline.csv`` and writes into
``out_dir/figures/``:

- ``outage_vs_speed.png``: outage (time share below P_TS) against the UE's speed, one line per
  algorithm at each threshold, with the oracle (the exact optimum at every instant) dashed;
- ``power_vs_time.png``: model power against scan time at one speed (the middle of the sweep),
  one panel per algorithm, P_TS drawn, each trigger marked (a red tick) and each adaptation shaded
  from its first trial to its last.

Nothing here raises on incomplete data: a figure without its inputs is skipped with a log line.
A run without the summary's mobility block (an interrupted ue-agent scan) is summarised here from
its ``timeline.csv``, as the ue-agent would at its end.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from ris_core.extras import require_extra
from ris_core.log import get_logger

from .figure_format import save_figure
from .plots_base import DPI, FIGURES_SUBDIR, plt

__all__ = ["plot_mobility"]

log = get_logger("ris_testbed.plots_mobility")
_WINDOW_S = 6.0  # power vs time: the first seconds of the scan, where the trials can be told apart


def _read_timeline(path: Path, speed: str) -> dict[str, dict[str, np.ndarray]]:
    out: dict[str, dict[str, list]] = {}
    with path.open(newline="") as f:
        for r in csv.DictReader(f):
            if f"{float(r['speed_m_s']):g}" != speed or float(r["t_s"]) > _WINDOW_S:
                continue
            d = out.setdefault(r["strategy"], {"t": [], "p": [], "phase": [], "trial": []})
            d["t"].append(float(r["t_s"]))
            d["p"].append(float(r["power_dbm"]) if r["power_dbm"] else float(r["measured_dbm"] or "nan"))
            d["phase"].append(r["phase"])
            d["trial"].append(int(r["trial"]))
    return {k: {"t": np.array(v["t"]), "p": np.array(v["p"]), "phase": np.array(v["phase"]),
                "trial": np.array(v["trial"])} for k, v in out.items()}


def _outage_vs_speed(block: dict, fig_dir: Path) -> Path | None:
    algs = block["algorithms"]
    if not algs or len(block["speeds_m_s"]) < 1:
        return None
    thresholds = sorted({thr for per in algs.values() for thr in per}, key=float)
    fig, axes = plt.subplots(1, len(thresholds), figsize=(6.4 * len(thresholds), 4.4), squeeze=False)
    for ax, thr in zip(axes[0], thresholds):
        for name, per in algs.items():
            e = per.get(thr, {})
            v = sorted(e, key=float)
            ax.plot([float(s) for s in v], [100 * (e[s]["outage"] or 0) for s in v], "o-", label=name)
        oracle = block["baselines"].get("oracle", {}).get(thr, {})
        if oracle:
            v = sorted(oracle, key=float)
            ax.plot([float(s) for s in v], [100 * (oracle[s]["outage"] or 0) for s in v], "k--", label="oracle")
        ax.axhline(5, color="0.6", lw=0.8, ls=":")
        ax.set_xlabel("UE speed (m/s)")
        ax.set_ylabel(f"outage: time below P_TS = {thr} dBm (%)")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    timings = block.get("timings")
    if timings:
        fig.suptitle(f"switching {1e3 * timings['switching_time_s']:g} ms, reading {1e3 * timings['measurement_time_s']:g}"
                     f" ms x {timings['repeats']}, link {1e3 * timings['link_latency_s']:g} ms, hold "
                     f"{1e3 * timings['hold_period_s']:g} ms", fontsize=9)
    fig.tight_layout()
    path = save_figure(fig, fig_dir / "outage_vs_speed.png", dpi=DPI)
    plt.close(fig)
    return path


def _power_vs_time(block: dict, timeline: Path, fig_dir: Path) -> Path | None:
    speeds = block["speeds_m_s"]
    if not speeds or not timeline.exists():
        return None
    speed = f"{speeds[len(speeds) // 2]:g}"
    data = _read_timeline(timeline, speed)
    algs = [a for a in block["algorithms"] if a in data]
    if not algs:
        return None
    thr = float(next(iter(block["algorithms"][algs[0]])))
    fig, axes = plt.subplots(len(algs), 1, figsize=(10, 2.2 * len(algs)), sharex=True, squeeze=False)
    oracle = data.get("oracle")
    for ax, name in zip(axes[:, 0], algs):
        d = data[name]
        if oracle is not None:
            ax.plot(oracle["t"], oracle["p"], color="0.7", lw=0.8, label="oracle")
        ax.step(d["t"], d["p"], where="post", lw=0.8, label=name)
        ax.axhline(thr, color="k", lw=0.8, ls="--")
        trial = d["phase"] == "trial"
        firsts = np.flatnonzero(trial & (d["trial"] == 1))
        for i in firsts.tolist():  # the trigger is the hold row just before trial 1
            j = i
            while j + 1 < len(trial) and trial[j + 1]:
                j += 1
            ax.axvspan(d["t"][i], d["t"][min(j + 1, len(d["t"]) - 1)], color="tab:orange", alpha=0.25, lw=0)
            if i > 0:
                ax.plot([d["t"][i - 1]], [thr], marker="|", color="tab:red", ms=10)
        ax.set_ylabel("power (dBm)")
        ax.set_title(f"{name}: {len(firsts)} adaptations in the first {_WINDOW_S:g} s (shaded; red: trigger)",
                     fontsize=9)
        ax.legend(fontsize=7, loc="lower right")
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel(f"scan time (s), UE at {speed} m/s")
    fig.tight_layout()
    path = save_figure(fig, fig_dir / "power_vs_time.png", dpi=DPI)
    plt.close(fig)
    return path


def _block_from_timeline(path: Path) -> dict:
    """The summary's mobility block of a timeline alone: one entry per (strategy, P_TS, speed),
    each timeline ending at its last row (what an interrupted scan recorded)."""
    from ris_core.records.summary import add_mobility

    from ris_core.model.mobility import MOBILE_BASELINES

    rows: dict[tuple, list[dict]] = {}
    references: dict[tuple, list[dict]] = {}  # a baseline's rows have no P_TS: they hold at every one
    with path.open(newline="") as f:
        for r in csv.DictReader(f):
            if not r["speed_m_s"]:
                continue
            if r["threshold_dbm"]:
                rows.setdefault((r["strategy"], float(r["threshold_dbm"]), float(r["speed_m_s"])), []).append(r)
            else:
                references.setdefault((r["strategy"], float(r["speed_m_s"])), []).append(r)
    if not rows:
        raise ValueError(f"{path}: no rows of an algorithm")
    for thr in {k[1] for k in rows}:
        for (name, speed), group in references.items():
            rows[(name, thr, speed)] = group

    def arrays(group: list[dict]) -> dict:
        def col(name):
            return np.array([float(r[name]) if r[name] != "" else np.nan for r in group], dtype=float)

        return {"t_s": col("t_s"), "power_dbm": col("power_dbm"), "measured_dbm": col("measured_dbm"),
                "trial": col("trial"), "phase": np.array([r["phase"] for r in group]), "end_s": 0.0}

    return add_mobility({}, {k: arrays(v) for k, v in rows.items()}, baselines=MOBILE_BASELINES)["mobility"]


def plot_mobility(out_dir: Path) -> list[Path]:
    require_extra(extra="plots", feature="drawing figures")
    out_dir = Path(out_dir)
    try:
        block = json.loads((out_dir / "summary.json").read_text())["mobility"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        try:
            block = _block_from_timeline(out_dir / "timeline.csv")
        except (OSError, ValueError, KeyError, TypeError, csv.Error) as exc2:
            log.info("skipped", reason=f"no mobility summary in {out_dir}: {exc}; timeline: {exc2}")
            return []
    fig_dir = out_dir / FIGURES_SUBDIR
    fig_dir.mkdir(parents=True, exist_ok=True)
    made = []
    for make in (lambda: _outage_vs_speed(block, fig_dir), lambda: _power_vs_time(block, out_dir / "timeline.csv", fig_dir)):
        try:
            path = make()
        except (OSError, ValueError, KeyError, csv.Error) as exc:
            log.info("skipped", reason=str(exc))
            continue
        if path is not None:
            made.append(path)
    return made
