"""The bounds beside a several-UE run's results (issue 30, item 4), for ``simulate_multi``.

Each UE's oracle is its exact optimum P_u* (``ris_core.model.multi_ue.per_ue_optimum_dbm``) at the
instants of its own timeline rows, each holding as long as the UE's row does. That makes it an
exact bound, row by row: no configuration gives a UE more than P_u* at any instant, so its power
row i is at most the oracle's row i, the weights are the same, and the UE's outage can never be
below its oracle's (not only up to the sampling of two different grids). It is the time_shared
bound the issue names, "each UE's exact optimum in its slots": a time-shared UE's rows are its
slots' instants (its sounder measures only in its own slots), and in its slot the RIS is its
alone, so the optimum is attained there. With ``joint`` the same P_u* bounds each UE; across UEs:

* ``oracle``: the across-UE figures of the oracles (``across_ues``). Its weakest UE's outage,
  max_u O_u*, is a lower bound on the weakest UE's outage in either mode (each O_u >= O_u*).
* ``bound``: min_u (P_u* - T_u), the per-UE optima's bound on the weakest UE's margin under any
  one configuration (docs/algorithms.md, "Several UEs: bounds"). Its outage -- the share of the
  time some UE is below its threshold even at its own optimum -- is a lower bound on the share of
  the time *some* UE is in outage (``any_ue_outage``), again in either mode. It is not a bound on
  the weakest UE's outage (a max over UEs of each one's share): when the UEs fall below at
  different times, the union of their outages is longer than any one of them.
* ``search`` (joint only): the best joint configuration a coordinate-ascent search found
  (``joint_search_dbm``) at every hold instant while every UE moves, and what each UE receives
  under it. A search, not an optimum: the configuration a controller knowing every channel
  could keep for all at once, a reference for ``joint``, never a bound on it.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from ris_core.model import multi_ue as bounds
from ris_core.records import multi_ue as records

__all__ = ["oracle_at", "joint_reference", "ue_bounds", "format_bounds"]

SEARCH_LABEL = "search (coordinate ascent from each UE's optimum and 3 random starts; not an optimum)"


def oracle_at(model, trajectory, t_s) -> np.ndarray:
    """P_u* in dBm at the instants ``t_s`` of one UE's path."""
    pos = trajectory.positions_at(np.asarray(t_s, dtype=float))
    if len(pos) == 0:
        return np.empty(0)
    return bounds.per_ue_optimum_dbm(model.element_phasors(pos)[None], model.state_coefficients(),
                                     bs_power_mw=model.bs_power_mw, noise_mw=model.noise_mw)[0]


def joint_reference(model, specs: list[dict], hold_period_s: float, thresholds_dbm=None) -> dict:
    """The joint search on the hold grid of the time every UE moves (0 to the shortest path's
    end): the grid ``t_s``, every UE's power under the configuration found (U, N) and the search's
    sweeps. ``thresholds_dbm`` (one per UE) when they differ, so the search protects the margins."""
    end = min(s["trajectory"].duration_s for s in specs)
    n = int(np.floor(end / hold_period_s + 1e-9)) + 1
    t = np.arange(n) * hold_period_s
    pos = np.stack([s["trajectory"].positions_at(t) for s in specs])  # (U, N, 3)
    found = bounds.joint_search_dbm(bounds.ue_phasors(model, pos), model.state_coefficients(),
                                    bs_power_mw=model.bs_power_mw, noise_mw=model.noise_mw,
                                    thresholds_dbm=thresholds_dbm)
    return {"t_s": t, "end_s": float(end), "power_dbm": found.power_dbm, "sweeps": found.sweeps}


def ue_bounds(per_ue: Mapping, timelines: Mapping, oracles: Mapping, search: Mapping | None) -> dict:
    """The ``bounds`` block of one experiment. ``per_ue``: UE id -> its entry (with ``oracle``);
    ``timelines``/``oracles``: UE id -> (t_s, power_dbm, threshold_dbm, end_s) of the UE's rows
    and of its oracle at the same rows; ``search``: ``joint_reference``'s result or None."""
    oracle = records.across_ues({k: e["oracle"] for k, e in per_ue.items()})
    oracle.pop("switching_share")
    out = {
        "oracle": oracle,
        "bound": {"any_ue_outage": records.any_ue_outage(oracles),
                  "note": "min_u (P_u* - T_u): its outage is a lower bound on the share of the time some UE "
                          "is in outage (any_ue_outage), in either mode"},
    }
    if search is not None:
        thr = {k: tl[2] for k, tl in timelines.items()}
        t, end = search["t_s"], search["end_s"]
        entries = {k: records.ue_entry(p, thr[k], t_s=t, end_s=end) for k, p in zip(timelines, search["power_dbm"])}
        found = records.across_ues(entries)
        found.pop("switching_share")
        found["any_ue_outage"] = records.any_ue_outage({k: (t, p, thr[k], end)
                                                        for k, p in zip(timelines, search["power_dbm"])})
        out["search"] = {"label": SEARCH_LABEL, "sweeps": search["sweeps"], "duration_s": round(end, 6),
                         **found, "per_ue": entries}
    return out


def format_bounds(block: Mapping, across: Mapping) -> str:
    """The bounds under the results' table: the oracles' weakest outage and fairness, the bound's
    share of the time some UE is in outage, and (joint) the search's figures."""

    def pct(v):
        return "-" if v is None else f"{100 * v:.1f} %"

    def j(v):
        return "-" if v is None else f"{v:.3f}"

    o, b = block["oracle"], block["bound"]
    lines = [f"bounds: oracles (each UE's exact optimum at its instants): weakest UE's outage "
             f"{pct(o['weakest_ue_outage'])}"
             f" (<= the run's {pct(across.get('weakest_ue_outage'))}), Jain {j(o['jain_fairness'])}; "
             f"per-UE optima min_u(P_u* - T_u): some UE in outage {pct(b['any_ue_outage'])} "
             f"(<= the run's {pct(across.get('any_ue_outage'))})"]
    found = block.get("search")
    if found:
        lines.append(f"joint search (a search, not an optimum; {found['duration_s']:g} s while every UE moves): "
                     f"weakest UE's outage {pct(found['weakest_ue_outage'])}, Jain {j(found['jain_fairness'])}, "
                     f"some UE in outage {pct(found['any_ue_outage'])}")
    return "\n".join(lines)
