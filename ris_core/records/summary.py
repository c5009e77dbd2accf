"""The run summary: ``summary.json`` and the table printed at the end of a run.

One schema, shared by ``ris-testbed simulate``, ``ris-testbed demo``, the ue-agent (which may
import only ris_core, hence this module's place), and read by the live view and by the mobility
work. Schema "ris-testbed summary 1"::

    {
      "positions": int,                     # positions of the scan
      "baselines": {NAME: ENTRY, ...},      # full-knowledge strategies (optimum, mc, off, ...);
                                            # empty for a ue-agent run, which has none
      "algorithms": {ALG: {"THR": ENTRY, ...}},   # THR = P_TS formatted with "%g" ("-60")
      "row_x_m": float,                     # the row cut's x (the grid x nearest 0.92 m)
      "schema": "ris-testbed summary 1",
      ... keys added by a command: wall_time_s, workers, config, scan_time_s, trials, mode
    }

    baseline ENTRY: median_dbm, p10_dbm, p90_dbm (null when no finite value),
                    [median_gap_to_optimum_db]
    algorithm ENTRY: threshold_dbm, power_column, median_dbm, p10_dbm, p90_dbm,
                     below_threshold_share, below_threshold_share_measured,
                     trials_per_position, triggered_share,
                     [median_gap_to_optimum_db, median_gap_adapted_db, max_excess_over_optimum_db]
                     (with an ``optimum`` baseline),
                     [median_gain_over_off_db, max_gain_over_off_db, max_gain_over_off_row_db]
                     (with an ``off`` baseline)

A continuous scan (``scan.mode: continuous``) adds a ``mobility`` block (and leaves
``algorithms`` and ``baselines`` empty: it has no positions to summarise)::

    "mobility": {
      "speeds_m_s": [float, ...],
      "algorithms": {ALG: {"THR": {"SPEED": MOBILE_ENTRY}}},     # SPEED formatted with "%g"
      "baselines": {oracle|off|all_on: {"THR": {"SPEED": MOBILE_ENTRY}}},
      "trackable_speed_m_s": {ALG: {"THR": float | null}},   # highest swept speed with outage <= 5 %
      "trackable": {"outage": 0.05, "threshold_dbm": -60.0, "speed_m_s": {ALG: float | null}},
      "timings": {...}                                        # simulate: the modelled durations
    }
    MOBILE_ENTRY: threshold_dbm, speed_m_s, power_column, outage (time share below P_TS),
                  outage_measured, median_dbm, p10_dbm, adaptations, trials, drops,
                  unrecovered_drops, median_recover_s, duration_s, samples

``power_column`` names what the power statistics summarise: ``power_dbm``, the emulator's
noise-free model power, when the run has it; else ``measured_dbm``, the UE's reading (a hardware
run has no model power: its ``power_dbm`` cells are empty).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

import numpy as np

__all__ = ["SCHEMA", "summarise", "format_summary", "run_arrays", "power_column", "mobile_entry", "add_mobility",
           "format_mobility"]

SCHEMA = "ris-testbed summary 1"
ROW_X_M = 0.92  # the paper's row cut (Fig. 6c)


def _stats(values: np.ndarray) -> dict:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"median_dbm": None, "p10_dbm": None, "p90_dbm": None}
    return {
        "median_dbm": round(float(np.median(v)), 3),
        "p10_dbm": round(float(np.percentile(v, 10)), 3),
        "p90_dbm": round(float(np.percentile(v, 90)), 3),
    }


def power_column(arrays: Mapping[str, np.ndarray]) -> str:
    """``power_dbm`` when any of it is known, else ``measured_dbm`` (a hardware run)."""
    p = np.asarray(arrays["power_dbm"], dtype=float)
    return "power_dbm" if np.isfinite(p).any() else "measured_dbm"


def _round_or_none(value: float, digits: int):
    return round(float(value), digits) if np.isfinite(value) else None


def summarise(
    positions: np.ndarray,
    runs: Mapping[tuple[str, float], Mapping[str, np.ndarray]],
    *,
    baselines: Mapping[str, np.ndarray] | None = None,
    row_x_m: float = ROW_X_M,
) -> dict:
    """The summary (schema above). ``runs[(algorithm, threshold)]`` has arrays ``power_dbm``,
    ``measured_dbm`` and ``trials`` in scan order (NaN where unknown); ``baselines`` maps a
    strategy name to its power per position and is optional (the ue-agent has none)."""
    baselines = baselines or {}
    positions = np.asarray(positions, dtype=float).reshape(-1, 3)
    summary: dict = {"positions": int(len(positions)), "baselines": {}, "algorithms": {}}
    opt = baselines.get("optimum")
    off = baselines.get("off")
    xs = np.unique(positions[:, 0])
    row_x = float(xs[np.argmin(np.abs(xs - row_x_m))]) if len(xs) else math.nan
    on_row = np.isclose(positions[:, 0], row_x)
    for name, p in baselines.items():
        entry = _stats(p)
        if opt is not None:
            entry["median_gap_to_optimum_db"] = round(float(np.median(opt - p)), 3)
        summary["baselines"][name] = entry
    for (alg, thr), r in runs.items():
        column = power_column(r)
        p = np.asarray(r[column], dtype=float)
        measured = np.asarray(r["measured_dbm"], dtype=float)
        trials = np.asarray(r["trials"], dtype=float)
        entry = {"threshold_dbm": thr, "power_column": column, **_stats(p)}
        # shares over the positions recorded (NaN comparisons are False, so a missing position
        # would count as above the threshold): a partial run's denominator is what it measured
        known = np.isfinite(p)
        entry["below_threshold_share"] = round(float(np.mean(p[known] < thr)), 4) if known.any() else None
        mknown = np.isfinite(measured)
        entry["below_threshold_share_measured"] = (
            round(float(np.mean(measured[mknown] < thr)), 4) if mknown.any() else None)
        tknown = np.isfinite(trials)
        entry["trials_per_position"] = round(float(np.mean(trials[tknown])), 3) if tknown.any() else None
        entry["triggered_share"] = round(float(np.mean(trials[tknown] > 0)), 4) if tknown.any() else None
        if opt is not None:
            gap = opt - p
            entry["median_gap_to_optimum_db"] = _round_or_none(np.median(gap), 3)
            # right after an adaptation: what the algorithm found, apart from how far the UE then
            # walks on a configuration that is still above the threshold
            adapted = trials > 0
            entry["median_gap_adapted_db"] = _round_or_none(np.median(gap[adapted]), 3) if adapted.any() else None
            entry["max_excess_over_optimum_db"] = _round_or_none(np.max(-gap), 6)
        if off is not None:
            gain = p - off
            entry["median_gain_over_off_db"] = _round_or_none(np.median(gain), 3)
            entry["max_gain_over_off_db"] = _round_or_none(np.max(gain), 3)
            if on_row.any():
                entry["max_gain_over_off_row_db"] = _round_or_none(np.max(gain[on_row]), 3)
        summary["algorithms"].setdefault(alg, {})[f"{thr:g}"] = entry
    summary["row_x_m"] = row_x
    summary["schema"] = SCHEMA
    return summary


def run_arrays(rows: Iterable[Mapping[str, str]], positions: np.ndarray, strategy: str,
               threshold: float) -> dict[str, np.ndarray]:
    """``power_dbm``, ``measured_dbm`` and ``trials`` in scan order from results.csv rows (as read
    by ``csv.DictReader``) of one (strategy, threshold); NaN where a position has no row or an
    empty cell. Rows are matched to positions by their coordinates (rounded to 1 nm)."""
    positions = np.asarray(positions, dtype=float).reshape(-1, 3)
    index = {tuple(np.round(p, 9)): i for i, p in enumerate(positions)}
    arrays = {k: np.full(len(positions), np.nan) for k in ("power_dbm", "measured_dbm", "trials")}
    for r in rows:
        if r["strategy"] != strategy or not r["threshold_dbm"] or not math.isclose(float(r["threshold_dbm"]), threshold):
            continue
        i = index.get((round(float(r["x_m"]), 9), round(float(r["y_m"]), 9), round(float(r["z_m"]), 9)))
        if i is None:
            continue
        for k in arrays:
            arrays[k][i] = float(r[k]) if r[k] != "" else np.nan
    return arrays


def format_summary(summary: Mapping) -> str:
    """The table printed at the end of a run, one line per baseline and per (algorithm, P_TS).

    Without baselines (the ue-agent's run) the columns that compare with them are left out; a
    continuous run prints its ``mobility`` table instead."""
    if summary.get("mobility"):
        return format_mobility(summary)
    full = bool(summary["baselines"])
    lines = []
    head = f"{'strategy':<22}{'P_TS':>7}{'median':>9}{'p10':>9}{'p90':>9}"
    if full:
        head += f"{'gap opt':>9}"
    head += f"{'below':>8}{'trials':>8}"
    if full:
        head += f"{'gain off':>10}{'row gain':>10}{'gap adapt':>11}"
    lines.append(head)
    lines.append("-" * len(head))

    def num(v, w, f="{:.2f}"):
        return f"{'' if v is None else f.format(v):>{w}}"

    def pct(v, w):
        return num(None if v is None else 100 * v, w, "{:.1f}") + ("%" if v is not None else " ")

    for name, e in summary["baselines"].items():
        lines.append(
            f"{name:<22}{'':>7}{num(e['median_dbm'], 9)}{num(e['p10_dbm'], 9)}{num(e['p90_dbm'], 9)}"
            f"{num(e.get('median_gap_to_optimum_db'), 9)}"
        )
    columns = set()
    for alg, per in summary["algorithms"].items():
        for thr, e in per.items():
            columns.add(e.get("power_column", "power_dbm"))
            line = f"{alg:<22}{thr:>7}{num(e['median_dbm'], 9)}{num(e['p10_dbm'], 9)}{num(e['p90_dbm'], 9)}"
            if full:
                line += f"{num(e.get('median_gap_to_optimum_db'), 9)}"
            line += f"{pct(e['below_threshold_share'], 7)}{num(e['trials_per_position'], 8, '{:.1f}')}"
            if full:
                line += (f"{num(e.get('median_gain_over_off_db'), 10)}{num(e.get('max_gain_over_off_row_db'), 10)}"
                         f"{num(e.get('median_gap_adapted_db'), 11)}")
            lines.append(line)
    if columns == {"measured_dbm"}:
        what = "powers in dBm (measured_dbm: the UE's readings; this run has no model power)"
    elif "measured_dbm" in columns:
        what = "powers in dBm (power_dbm, model, noise-free; measured_dbm for the runs without model power)"
    else:
        what = "powers in dBm (model, noise-free)"
    if not full:
        lines.append(f"{what}; below = share of positions under P_TS after adaptation; trials = mean "
                     "trials per position")
        return "\n".join(lines)
    lines.append(
        f"{what}; gap opt = median dB below the exact optimum; below = share of "
        "positions under P_TS after adaptation; gain off = median gain over RIS off; row gain = max gain over "
        f"off along x = {summary.get('row_x_m', math.nan) * 100:.0f} cm; gap adapt = median gap at the positions "
        "that adapted, right after the adaptation"
    )
    return "\n".join(lines)


# --- continuous mobility -------------------------------------------------------------------------------


def mobile_entry(arrays: Mapping, threshold_dbm: float, speed_m_s: float) -> dict:
    """MOBILE_ENTRY of one timeline: ``arrays`` has ``t_s``, ``power_dbm``, ``measured_dbm``,
    ``phase``, ``trial`` (rows in time order) and optionally ``end_s`` (ris_core.model.mobility)."""
    from ris_core.model.mobility import timeline_metrics

    t = np.asarray(arrays["t_s"], dtype=float)
    power = np.asarray(arrays["power_dbm"], dtype=float)
    column = "power_dbm" if np.isfinite(power).any() else "measured_dbm"
    end = arrays.get("end_s")
    m = timeline_metrics(t, arrays[column], threshold_dbm, end_s=end)
    measured = timeline_metrics(t, arrays["measured_dbm"], threshold_dbm, end_s=end)
    trial = np.asarray(arrays["trial"], dtype=float)
    phase = np.asarray(arrays["phase"])
    return {
        "threshold_dbm": float(threshold_dbm), "speed_m_s": float(speed_m_s), "power_column": column,
        "outage": m["outage"], "outage_measured": measured["outage"],
        "median_dbm": m["median_dbm"], "p10_dbm": m["p10_dbm"],
        "adaptations": int(np.sum((phase == "trial") & (trial == 1))),
        "trials": int(np.sum(phase == "trial")),
        "drops": m["drops"], "unrecovered_drops": m["unrecovered_drops"], "median_recover_s": m["median_recover_s"],
        "duration_s": m["duration_s"], "samples": int(len(t)),
    }


def add_mobility(summary: dict, runs: Mapping[tuple, Mapping], *, baselines: Iterable[str] = ()) -> dict:
    """Add the ``mobility`` block to ``summary`` from ``runs[(strategy, threshold, speed)]``
    (timeline arrays, see ``mobile_entry``); strategies named in ``baselines`` go apart."""
    from ris_core.model.mobility import TRACKABLE_OUTAGE, TRACKABLE_THRESHOLD_DBM, speed_key, trackable_speed

    base = set(baselines)
    block: dict = {"speeds_m_s": sorted({float(v) for (_, _, v) in runs}), "algorithms": {}, "baselines": {},
                   "trackable_speed_m_s": {}}
    for (name, thr, v), arrays in runs.items():
        where = block["baselines"] if name in base else block["algorithms"]
        where.setdefault(name, {}).setdefault(f"{thr:g}", {})[speed_key(v)] = mobile_entry(arrays, thr, v)
    for name, per in [*block["algorithms"].items(), *block["baselines"].items()]:
        block["trackable_speed_m_s"][name] = {
            thr: trackable_speed({e["speed_m_s"]: e["outage"] for e in by_speed.values()})
            for thr, by_speed in per.items()}
    key = f"{TRACKABLE_THRESHOLD_DBM:g}"
    block["trackable"] = {"outage": TRACKABLE_OUTAGE, "threshold_dbm": TRACKABLE_THRESHOLD_DBM,
                          "speed_m_s": {n: t[key] for n, t in block["trackable_speed_m_s"].items() if key in t}}
    summary["mobility"] = block
    return summary


def format_mobility(summary: Mapping) -> str:
    """The table of a continuous run: one line per (strategy, P_TS, speed), then trackable speeds."""
    block = summary["mobility"]
    head = (f"{'strategy':<22}{'P_TS':>7}{'m/s':>7}{'outage':>9}{'median':>9}{'adapt':>7}{'trials':>8}"
            f"{'recover s':>11}{'unrec':>7}")
    lines = [head, "-" * len(head)]

    def num(v, w, f="{:.2f}"):
        return f"{'' if v is None else f.format(v):>{w}}"

    for group in ("baselines", "algorithms"):
        for name, per in block[group].items():
            for thr, by_speed in per.items():
                for v, e in by_speed.items():
                    outage = None if e["outage"] is None else 100 * e["outage"]
                    lines.append(f"{name:<22}{thr:>7}{v:>7}{num(outage, 8, '{:.1f}')}%{num(e['median_dbm'], 9)}"
                                 f"{e['adaptations']:>7}{e['trials']:>8}{num(e['median_recover_s'], 11, '{:.3f}')}"
                                 f"{e['unrecovered_drops']:>7}")
    lines.append("outage = time share with model power below P_TS; recover s = median time back above P_TS "
                 "after a drop; unrec = drops never recovered")
    track = block.get("trackable", {})
    if track.get("speed_m_s"):
        shown = ", ".join(f"{n} {'-' if v is None else f'{v:g} m/s'}" for n, v in track["speed_m_s"].items())
        lines.append(f"trackable speed (outage <= {100 * track['outage']:.0f} % at P_TS = "
                     f"{track['threshold_dbm']:g} dBm, highest swept): {shown}")
    return "\n".join(lines)
