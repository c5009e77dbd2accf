"""Results across several UEs sharing one RIS (issue 30, item 5): per UE, and the weakest and the fairness.

Pure: rows in, a summary dict out, and a console table of it. Rows are result rows with a
``ue_id`` column (``csv.DictReader`` dicts, with empty cells for unknown values; a numpy structured
array; or a mapping of column name to array), the UE's power in dBm (``power_dbm`` by default),
its threshold ``threshold_dbm`` (or a mapping ``thresholds_dbm`` per UE) and, optionally, ``t_s``
(time of the sample; rows are put in time order per UE, else taken in the order given), and
``trials`` (trials per row, summed) or ``phase`` (rows with ``phase == "trial"`` counted).

Schema "ris-testbed multi-ue summary 1"::

    {
      "schema": "ris-testbed multi-ue summary 1",
      "power_column": str,
      "ue_count": int,
      "ues": {UE_ID: UE_ENTRY, ...},          # in UE order (numeric ids by value)
      "weakest_ue_outage": float | null,      # max over UEs of their outage
      "weakest_ue": UE_ID | null,             # the UE with that outage (the first, on a tie)
      "jain_fairness": float | null,          # Jain's index of the UEs' median powers, in linear mW
      "switching_share": float | null,        # share of the surface's time spent switching
    }
    UE_ENTRY: threshold_dbm, samples (rows), lost (rows with no power: NaN or empty),
              recorded (= samples - lost), outage (share of the recorded samples below the UE's
              threshold), median_dbm, p10_dbm, trials, drops, unrecovered_drops, mean_recover_s,
              duration_s, weighting ("samples", or "time" for a timeline: see ue_entry)

Across UEs (``across_ues``, the one function ``summarise_multi_ue`` and ``simulate`` both use):
the weakest UE's outage, Jain's fairness and the switching share; ``any_ue_outage`` adds the
share of the time some UE is below its threshold (a timeline's figure: the union of the UEs'
outages on one clock).

A lost sample (a UE that did not answer, a reading that never came) has no power: it is counted
in ``lost`` and left out of every statistic, never taken as above or below the threshold (a NaN
compares False with everything, so counting it would silently pass it as "not in outage").

Outage here is the share of recorded *samples* below the threshold, as the issue defines it.
``ris_core.model.mobility.timeline_metrics`` (one UE's continuous timeline) weighs each row by the
time it holds instead; on a uniform sample grid the two agree.

Jain's fairness index J(x) = (sum x)^2 / (N sum x^2) lies in [1/N, 1]: 1 when every UE has the
same, 1/N when one has everything. It is computed on the medians in linear mW, not in dBm: J is
invariant to scaling x (a gain common to all UEs, any unit of power) but not to shifting it, and a
dBm value is a logarithm, so a common gain shifts every dBm figure; J over dBm would change with
the reference of the logarithm (dBm vs dBW) and is undefined for negative values, which the
received powers here always are.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

__all__ = ["SCHEMA", "ue_columns", "ue_entry", "jain_index", "switching_share", "any_ue_outage", "across_ues",
           "summarise_multi_ue", "format_multi_ue"]

SCHEMA = "ris-testbed multi-ue summary 1"


# --- input: rows of any of the three shapes to columns -------------------------------------------------


def _column_floats(name: str, values) -> np.ndarray:
    """A column as float64, empty cells and None as NaN; a cell that is not a number: ValueError."""
    arr = np.asarray(values)
    if arr.dtype.kind in "fiub":
        return arr.astype(float)
    out = np.empty(arr.shape, dtype=float)
    for i, cell in enumerate(arr.ravel().tolist()):
        if cell is None or (isinstance(cell, str) and cell.strip() == ""):
            out.flat[i] = math.nan
            continue
        try:
            out.flat[i] = float(cell)
        except (TypeError, ValueError):
            raise ValueError(f"column {name}: {cell!r} is not a number (row {i + 1})") from None
    return out


def _columns(rows) -> dict[str, np.ndarray]:
    if isinstance(rows, np.ndarray) and rows.dtype.names:
        return {n: np.asarray(rows[n]) for n in rows.dtype.names}
    if isinstance(rows, Mapping):
        return {str(k): np.asarray(v) for k, v in rows.items()}
    rows = list(rows)
    names: list[str] = []
    for r in rows:
        for k in r:
            if k not in names:
                names.append(k)
    return {n: np.array([r.get(n) for r in rows], dtype=object) for n in names}


def _ue_key(ue) -> str:
    """UE ids as strings (JSON keys): 3, 3.0 and "3" are one UE."""
    if isinstance(ue, (float, np.floating)) and float(ue).is_integer():
        return str(int(ue))
    if isinstance(ue, (int, np.integer)):
        return str(int(ue))
    return str(ue).strip()


def _ue_order(key: str):
    return (0, int(key), "") if key.lstrip("-").isdigit() else (1, 0, key)


def ue_columns(rows, *, power_column: str = "power_dbm", thresholds_dbm: Mapping | None = None) -> dict:
    """Per UE (in UE order), the arrays the statistics need: ``power_dbm``, ``t_s`` (NaN when the
    rows have no times), ``trials`` (per row, NaN when unknown) and ``threshold_dbm`` (one per UE).

    A UE whose rows give two thresholds, or none (and none in ``thresholds_dbm``), is a ValueError
    with one line naming it."""
    cols = _columns(rows)
    if "ue_id" not in cols:
        raise ValueError("the rows have no ue_id column")
    if power_column not in cols:
        raise ValueError(f"the rows have no {power_column} column")
    ids = np.array([_ue_key(u) for u in np.asarray(cols["ue_id"]).ravel().tolist()], dtype=object)
    n = len(ids)
    power = _column_floats(power_column, cols[power_column])
    t = _column_floats("t_s", cols["t_s"]) if "t_s" in cols else np.full(n, np.nan)
    if "trials" in cols:
        trials = _column_floats("trials", cols["trials"])
    elif "phase" in cols:
        trials = (np.asarray(cols["phase"], dtype=object) == "trial").astype(float)
    else:
        trials = np.full(n, np.nan)
    thr_col = _column_floats("threshold_dbm", cols["threshold_dbm"]) if "threshold_dbm" in cols else None
    given = {_ue_key(k): float(v) for k, v in (thresholds_dbm or {}).items()}
    out: dict = {}
    for key in sorted(set(ids.tolist()), key=_ue_order):
        sel = np.flatnonzero(ids == key)
        if np.isfinite(t[sel]).all():
            sel = sel[np.argsort(t[sel], kind="stable")]  # time order (rows may come interleaved)
        if key in given:
            thr = given[key]
        else:
            found = np.unique(thr_col[sel][np.isfinite(thr_col[sel])]) if thr_col is not None else np.empty(0)
            if found.size != 1:
                what = "no threshold" if found.size == 0 else f"thresholds {', '.join(f'{x:g}' for x in found)}"
                raise ValueError(f"UE {key} has {what} (one threshold_dbm per UE)")
            thr = float(found[0])
        out[key] = {"power_dbm": power[sel], "t_s": t[sel], "trials": trials[sel], "threshold_dbm": thr}
    return out


# --- per UE ---------------------------------------------------------------------------------------------


def _round(value, digits: int):
    return None if value is None or not np.isfinite(value) else round(float(value), digits)


def ue_entry(power_dbm, threshold_dbm: float, *, t_s=None, trials=None, end_s: float | None = None) -> dict:
    """UE_ENTRY (module docstring) of one UE's samples in time order.

    By default every recorded sample weighs the same (``weighting: samples``). With ``end_s`` (and
    ``t_s``) the samples are a timeline instead: sample i's power holds over [t_i, t_{i+1}), the
    last one's until ``end_s``, and outage, median and p10 are time shares
    (``ris_core.model.mobility.timeline_metrics``, the one-UE mobile summary's own figures;
    ``weighting: time``). A simulated timeline needs this: a UE's trials put a row every few
    milliseconds where its holds put one every hold period, so counting rows would weigh an
    adaptation's minutes as hours.

    A drop is a recorded sample below the threshold after one at or above it (or the first
    recorded sample, when below); it is recovered at the next recorded sample at or above it, and
    its time to recover is the time between the two (so it needs ``t_s``). Lost samples are
    skipped: a loss between two samples below the threshold does not end the drop."""
    p = np.asarray(power_dbm, dtype=float)
    known = np.isfinite(p)
    pk = p[known]
    below = pk < threshold_dbm
    entry: dict = {
        "threshold_dbm": float(threshold_dbm), "samples": int(p.size), "lost": int(p.size - pk.size),
        "recorded": int(pk.size), "outage": _round(np.mean(below), 6) if pk.size else None,
        "median_dbm": _round(np.median(pk), 3) if pk.size else None,
        "p10_dbm": _round(np.percentile(pk, 10), 3) if pk.size else None,
        "weighting": "samples",
    }
    if end_s is not None and t_s is not None and pk.size:
        from ris_core.model.mobility import timeline_metrics

        m = timeline_metrics(np.asarray(t_s, dtype=float), p, threshold_dbm, end_s=float(end_s))
        if m["outage"] is not None:  # no time at all (one sample at the end): the samples' figures
            entry.update(outage=m["outage"], median_dbm=m["median_dbm"], p10_dbm=m["p10_dbm"], weighting="time")
    tr = None if trials is None else np.asarray(trials, dtype=float)
    entry["trials"] = int(np.sum(tr[np.isfinite(tr)])) if tr is not None and np.isfinite(tr).any() else None
    prev = np.concatenate([[False], below[:-1]])
    starts = np.flatnonzero(below & ~prev)  # indices (among the recorded samples) where a drop begins
    ends = np.flatnonzero(~below & prev)  # where the UE is back at or above its threshold
    # each drop but possibly the last ends at the next recovery: the k-th start pairs with the k-th end
    recovered = min(len(starts), len(ends))
    entry["drops"] = int(len(starts))
    entry["unrecovered_drops"] = int(len(starts) - recovered)
    t = None if t_s is None else np.asarray(t_s, dtype=float)
    if t is not None and t.size == p.size and np.isfinite(t[known]).all() and pk.size:
        tk = t[known]
        back = tk[ends[:recovered]] - tk[starts[:recovered]]
        entry["mean_recover_s"] = _round(np.mean(back), 6) if recovered else None
        entry["duration_s"] = _round(tk[-1] - tk[0], 6)
    else:
        entry["mean_recover_s"] = None
        entry["duration_s"] = None
    return entry


# --- across UEs ---------------------------------------------------------------------------------------


def jain_index(values) -> float | None:
    """Jain's fairness index (sum x)^2 / (N sum x^2) of non-negative values (NaN ones left out):
    in [1/N, 1]; None when there is no value or all are zero (0/0). Give it linear quantities
    (mW), never dB (module docstring)."""
    x = np.asarray(values, dtype=float).ravel()
    x = x[np.isfinite(x)]
    if np.any(x < 0):
        raise ValueError("Jain's index needs non-negative values (linear power, not dBm)")
    if x.size == 0:
        return None
    top = float(np.max(x))
    if top == 0:
        return None
    x = x / top  # J is scale-invariant; normalising keeps the squares of tiny mW values away from underflow
    j = float(np.sum(x)) ** 2 / (x.size * float(np.sum(x * x)))
    return min(1.0, max(1.0 / x.size, j))  # rounding can leave [1/N, 1] by an ulp


def switching_share(switches: int, slot_s: float, switching_time_s: float, *, slots: int | None = None,
                    within_slots: bool = False) -> float | None:
    """Share of the surface's time spent switching between UEs' configurations.

    ``switches`` switches of ``switching_time_s`` each, over ``slots`` slots of ``slot_s`` (default:
    one slot per switch). By default the switching time is charged on top of the slots (the clock
    runs ``slots * slot_s + switches * switching_time_s``); ``within_slots=True`` when it is taken
    out of the slots instead (the share is then capped at 1: a slot shorter than a switch shows
    nothing). ``joint`` never switches between UEs: 0. None when there is no time at all.

    ``controller.sharing: time_shared`` (ris_controller/time_shared.py) is the second case with
    its own count of slots: its ``slots`` counter includes the first slot, which opens with no
    switch, and a slot whose UE's configuration is the one shown has none either, so ``switches``
    < ``slots``; its slot boundaries are anchored to the frame's origin, so a switch eats into its
    slot. ``simulate`` passes ``slots=counters["slots"], within_slots=True`` and the mean switch,
    ``switching_s / switches``."""
    if switches < 0 or slot_s < 0 or switching_time_s < 0 or (slots is not None and slots < 0):
        raise ValueError("switches, slots, slot_s and switching_time_s must be >= 0")
    slots = switches if slots is None else slots
    switching = switches * switching_time_s
    total = slots * slot_s + (0.0 if within_slots else switching)
    if total <= 0:
        return 0.0 if switches == 0 and slots > 0 else None
    return min(1.0, switching / total)


def any_ue_outage(timelines: Mapping) -> float | None:
    """Share of the run's time during which some UE is below its threshold.

    ``timelines``: UE id -> (t_s, power_dbm, threshold_dbm, end_s), rows in time order, each row's
    power holding until the next (the last one's until ``end_s``). The run's time is from the
    first UE's first row to the last UE's end; a UE counts only on its own path (from its first
    row to its end: a UE that arrived is not in outage) and a lost sample (NaN) counts as not
    below. The UEs' rows come at their own instants, so every UE's step function is read at the
    union of the instants. With one UE it is that UE's outage; with UEs of one duration it is at
    least the weakest UE's. None without any time."""
    if not timelines:
        return None
    series = [(np.asarray(t, dtype=float), np.asarray(p, dtype=float), float(thr), max(float(end), float(t[-1])))
              for t, p, thr, end in timelines.values() if len(t)]
    if not series:
        return None
    lo = min(float(t[0]) for t, *_ in series)
    hi = max(end for *_, end in series)
    if hi <= lo:
        return None
    grid = np.unique(np.concatenate([[lo], *[np.append(t, end) for t, *_, end in series]]))
    grid = grid[grid < hi]
    below = np.zeros(grid.size, dtype=bool)
    for t, p, thr, end in series:
        at = np.searchsorted(t, grid, side="right") - 1  # the row in force at each instant
        on_path = (at >= 0) & (grid < end)
        below |= on_path & (p[np.maximum(at, 0)] < thr)
    w = np.diff(np.append(grid, hi))
    return round(float(np.sum(w[below]) / (hi - lo)), 6)


def across_ues(entries: Mapping, *, share: float | None = None) -> dict:
    """The across-UE figures of per-UE entries (UE id -> a dict with ``outage`` and
    ``median_dbm``, as ``ue_entry`` or the one-UE summary's entry gives): ``ue_count``,
    ``weakest_ue_outage`` (max over the UEs' outages) and ``weakest_ue`` (the first UE with it),
    ``jain_fairness`` (Jain's index of the medians, in mW) and ``switching_share`` (``share``, as
    ``switching_share`` computed it; None when not known)."""
    outages = [(e["outage"], key) for key, e in entries.items() if e.get("outage") is not None]
    weakest = max(outages, key=lambda o: o[0]) if outages else (None, None)
    # the median in dBm maps to the median in mW (a monotone map; the mean of the two middle
    # samples of an even count differs by a fraction of their spacing)
    medians_mw = [10.0 ** (e["median_dbm"] / 10.0) for e in entries.values() if e.get("median_dbm") is not None]
    return {
        "ue_count": len(entries), "weakest_ue_outage": weakest[0], "weakest_ue": weakest[1],
        "jain_fairness": _round(jain_index(medians_mw), 6) if medians_mw else None,
        "switching_share": _round(share, 6) if share is not None else None,
    }


def summarise_multi_ue(rows, *, power_column: str = "power_dbm", thresholds_dbm: Mapping | None = None,
                       switches: int | None = None, slot_s: float | None = None,
                       switching_time_s: float | None = None, slots: int | None = None,
                       within_slots: bool = False) -> dict:
    """The multi-UE summary (schema above) of ``rows``. ``switching_share`` is computed when
    ``switches``, ``slot_s`` and ``switching_time_s`` are all given (see ``switching_share``)."""
    per = ue_columns(rows, power_column=power_column, thresholds_dbm=thresholds_dbm)
    ues = {key: ue_entry(a["power_dbm"], a["threshold_dbm"], t_s=a["t_s"], trials=a["trials"])
           for key, a in per.items()}
    share = None
    if switches is not None and slot_s is not None and switching_time_s is not None:
        share = switching_share(switches, slot_s, switching_time_s, slots=slots, within_slots=within_slots)
    across = across_ues(ues, share=share)
    return {"schema": SCHEMA, "power_column": power_column, "ue_count": across.pop("ue_count"), "ues": ues,
            **across}


def format_multi_ue(summary: Mapping) -> str:
    """The console table: one line per UE, then the across-UE figures, then what the columns mean."""
    with_oracle = any("oracle" in e for e in summary["ues"].values())
    head = (f"{'UE':<10}{'P_TS':>7}{'samples':>9}{'lost':>6}{'outage':>9}" + (f"{'oracle':>9}" if with_oracle else "")
            + f"{'median':>9}{'p10':>9}{'trials':>8}{'recover s':>11}{'drops':>7}{'unrec':>7}")
    lines = [head, "-" * len(head)]

    def num(v, w, f="{:.2f}"):
        return f"{'' if v is None else f.format(v):>{w}}"

    def pct(v, w):
        return num(None if v is None else 100 * v, w - 1, "{:.1f}") + ("%" if v is not None else " ")

    for key, e in summary["ues"].items():
        lines.append(
            f"{key:<10}{e['threshold_dbm']:>7g}{e['samples']:>9}{e['lost']:>6}{pct(e['outage'], 9)}"
            + (pct(e.get("oracle", {}).get("outage"), 9) if with_oracle else "") +
            f"{num(e['median_dbm'], 9)}{num(e['p10_dbm'], 9)}{num(e['trials'], 8, '{:d}')}"
            f"{num(e['mean_recover_s'], 11, '{:.3f}')}{e['drops']:>7}{e['unrecovered_drops']:>7}")
    lines.append("-" * len(head))
    weakest = summary.get("weakest_ue_outage")
    parts = [f"weakest UE's outage {'-' if weakest is None else f'{100 * weakest:.1f} %'}"
             + (f" (UE {summary['weakest_ue']})" if summary.get("weakest_ue") is not None else "")]
    jain = summary.get("jain_fairness")
    parts.append(f"Jain's fairness of the median powers {'-' if jain is None else f'{jain:.3f}'} "
                 f"(linear mW, 1/N..1, N = {summary['ue_count']})")
    share = summary.get("switching_share")
    if share is not None:
        parts.append(f"switching {100 * share:.1f} % of the time")
    anyone = summary.get("any_ue_outage")
    if anyone is not None:
        parts.append(f"some UE in outage {100 * anyone:.1f} % of the time")
    lines.append("; ".join(parts))
    weighting = {e.get("weighting") for e in summary["ues"].values()}
    share_of = "time" if weighting == {"time"} else "the recorded samples"
    oracle = "; oracle = the UE's own exact optimum at the same instants" if with_oracle else ""
    lines.append(f"powers in dBm ({summary.get('power_column', 'power_dbm')}); outage = share of {share_of} "
                 f"below the UE's P_TS{oracle}; lost = samples with no power (left out of every figure); "
                 "recover s = mean time back at P_TS after a drop; unrec = drops never recovered")
    return "\n".join(lines)

