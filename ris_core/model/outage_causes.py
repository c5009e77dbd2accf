"""Where a moving UE's outage goes, adaptation by adaptation (issue 29).

A continuous scan's timeline (``ris_core.model.mobility``) is a sequence of rows, each holding its
model power until the next row. Every row below P_TS is outage, and it has one of three causes:

- ``before_trigger``: a hold row (the UE measures the kept configuration on the hold grid) that is
  not the end of an adaptation. The UE is below P_TS and has not asked for help yet, or has asked
  and the first trial is not shown yet: the hold period, the readings and the link to the
  controller and the switching of the first candidate are all in this row's interval;
- ``worse_candidate``: a trial row whose bit said "worse" (the UE's own comparison, the bit it
  sent): the RIS shows a candidate that loses, below P_TS, for a whole trial, only to go back;
- ``until_link_back``: a trial that won but is still below P_TS, or the measurement that ends an
  adaptation (the first hold row after its trials) below P_TS: the loop is climbing back, it has
  not yet found a configuration above P_TS.

The shares add up to the outage. ``per_adaptation`` gives, for each adaptation, its trials and the
seconds of each cause from the end of the previous adaptation to the end of this one, which is what
the figure in the README is made of.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

__all__ = ["CAUSES", "outage_causes", "per_adaptation"]

CAUSES = ("before_trigger", "worse_candidate", "until_link_back")


def _rows(arrays: Mapping, threshold_dbm: float):
    t = np.asarray(arrays["t_s"], dtype=float)
    p = np.asarray(arrays["power_dbm"], dtype=float)
    if not np.isfinite(p).any():
        p = np.asarray(arrays["measured_dbm"], dtype=float)
    phase = np.asarray(arrays["phase"])
    end = arrays.get("end_s")
    end = float(t[-1]) if end is None or t.size == 0 else max(float(end), float(t[-1]))
    w = np.diff(np.append(t, end)) if t.size else np.empty(0)
    trial = phase == "trial"
    worse = np.zeros(len(t), dtype=bool)
    bits = np.asarray(arrays.get("worse", []), dtype=bool)
    if bits.size != int(trial.sum()):
        raise ValueError(f"outage causes: {bits.size} trial bits for {int(trial.sum())} trial rows")
    worse[trial] = bits
    after_trial = np.concatenate([[False], trial[:-1]]) if t.size else trial
    cause = np.full(len(t), -1)
    below = np.isfinite(p) & (p < threshold_dbm)
    cause[below & ~trial & ~after_trial] = 0
    cause[below & trial & worse] = 1
    cause[below & ((trial & ~worse) | (~trial & after_trial))] = 2
    return t, w, np.isfinite(p), trial, cause


def outage_causes(arrays: Mapping, threshold_dbm: float) -> dict:
    """The time share of each cause (``CAUSES``) and their total, the outage. ``arrays`` are the
    timeline arrays of ``ris_core.records.summary.mobile_entry`` plus ``worse``: the trial bits
    in the order of the trial rows."""
    t, w, known, _, cause = _rows(arrays, threshold_dbm)
    total = float(np.sum(w[known]))
    out = {name: (round(float(np.sum(w[cause == i])) / total, 6) if total > 0 else None)
           for i, name in enumerate(CAUSES)}
    out["outage"] = round(float(np.sum(w[cause >= 0])) / total, 6) if total > 0 else None
    return out


def per_adaptation(arrays: Mapping, threshold_dbm: float) -> list[dict]:
    """One dict per adaptation: ``trials`` and the seconds below P_TS of each cause, counted from
    the row after the previous adaptation's end up to this adaptation's end (its final row)."""
    t, w, _, trial, cause = _rows(arrays, threshold_dbm)
    out: list[dict] = []
    acc = {name: 0.0 for name in CAUSES}
    n_trials = 0
    for i in range(len(t)):
        if cause[i] >= 0:
            acc[CAUSES[cause[i]]] += float(w[i])
        if trial[i]:
            n_trials += 1
        elif n_trials:  # the first hold row after trials ends the adaptation
            out.append({"trials": n_trials, **{k: round(v, 6) for k, v in acc.items()}})
            acc = {name: 0.0 for name in CAUSES}
            n_trials = 0
    return out
