"""``ris-testbed simulate`` for several UEs on one RIS (a config with a ``ues:`` list, issue 30).

Every feedback algorithm at every threshold of ``experiment.thresholds_dbm`` (a UE with its own
``threshold_dbm`` keeps it) runs as one experiment: N moving UEs, one controller sharing the RIS
between them (``controller.sharing``), one emulator with a lane per UE (its trajectory, its
sounder), all the daemons' own nodes in process (ris_testbed/in_process.py ``run_multi_ue``) on
one virtual clock.

Files. One run directory, not one per UE: the UEs share one RIS, one controller and one clock,
so their rows are one experiment (a flip kept for one UE is the configuration the others
measure next); a per-UE file would split what only makes sense together, and one UE's rows are a
filter on the ``ue_id`` column away. ``timeline.csv`` has the single-UE columns plus ``ue_id``
(last, so readers that go by name read it unchanged); a config without ``ues:`` never comes here,
so its rows and hashes are today's. ``summary.json`` has ``ues``: per algorithm, threshold and UE
id the timeline's metrics beside that UE's oracle (the exact optimum at every instant of its own
path: with one configuration for all, no UE can do better than its own optimum).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from channel_emulator.core import Clock, EmulatorCore, EmulatorTimings, Motion
from channel_emulator.sounder import EmulatedSounder
from ris_controller.core import build_controller
from ris_core.config import dump_config
from ris_core.model.mobility import MOBILE_BASELINES, TIMELINE_COLUMNS, TimelineLines
from ris_core.model.scan import scan_positions
from ris_core.model.signal_model import SignalModel, layout_from_config
from ris_core.model.ues import ue_specs, ue_trajectory
from ris_core.records import summary as shared_summary
from ris_core.records.results import CsvAppender, csv_cell
from ue_agent.mobile import MovingUeCore

from .simulate_mobile import baseline_timelines

__all__ = ["MULTI_TIMELINE_COLUMNS", "ue_trajectory", "ue_specs", "multi_scan", "run_multi_simulation"]

# The single-UE timeline's columns and the UE's id. Only a config with a `ues:` list writes this
# column: a config without one runs simulate_mobile/simulate as before, so a single UE's rows,
# files and run hashes stay byte for byte what they were.
MULTI_TIMELINE_COLUMNS = (*TIMELINE_COLUMNS, "ue_id")


def _controller_for(cfg: Mapping, layout, alg: str, instance: int):
    """UE ``instance``'s own core (time_shared): its own seeded initial configuration; the
    first UE's is the one-UE controller's."""
    return build_controller(cfg, layout, algorithm=alg, instance=instance)


def multi_scan(cfg: Mapping, model: SignalModel, layout, specs: list[dict], alg: str, thr: float,
               timings: EmulatorTimings, *, sounders: dict | None = None) -> tuple[str, dict, dict]:
    """One experiment of every UE: its timeline lines (with ue_id), per UE the arrays for the
    summary, and the controller's sharing counters."""
    scan = cfg["scan"]
    hold = float(scan["hold_period_s"])
    ctl = cfg["controller"]
    lanes, cores, lines = {}, {}, {}
    cols: dict[int, dict[str, list]] = {}
    for s in specs:
        i = s["instance"]
        traj = s["trajectory"]
        sounder = (sounders or {}).get(i) or EmulatedSounder(model.noise_mw, cfg["sounder"]["samples"],
                                                              s["sounder_seed"], cache_blocks=64)
        # the wall clock of the lanes is the net's virtual clock: one timeline for all UEs
        lanes[i] = EmulatorCore(model, sounder, timings, Motion(traj, hold, Clock.WALL))
        own_thr = thr if s["threshold_dbm"] is None else float(s["threshold_dbm"])
        cores[i] = MovingUeCore.from_config(traj, own_thr, scan)
        lines[i] = (TimelineLines(alg, own_thr, s["speed_m_s"]), f",{csv_cell(s['id'])}\n")
        cols[i] = {"t_s": [], "power_dbm": [], "measured_dbm": [], "phase": [], "trial": [],
                   "threshold_dbm": own_thr, "end_s": traj.duration_s}
    text: list[str] = []

    def on_sample(i: int, rec) -> None:
        tl, tail = lines[i]
        text.append(tl.line(rec.t_s, rec.position_m, rec.phase, rec.trial, rec.truth_dbm, rec.measured_dbm)[:-1] + tail)
        c = cols[i]
        c["t_s"].append(rec.t_s)
        c["power_dbm"].append(rec.truth_dbm)
        c["measured_dbm"].append(rec.measured_dbm)
        c["phase"].append(rec.phase)
        c["trial"].append(rec.trial)

    from .in_process import run_multi_ue

    sharing = ctl["sharing"]
    per_ue = None
    if sharing == "time_shared":
        per_ue = {s["instance"]: _controller_for(cfg, layout, alg, s["instance"]) for s in specs}
        controller = per_ue[specs[0]["instance"]]
    else:
        controller = build_controller(cfg, layout, algorithm=alg)
    _, counters = run_multi_ue(controller, cores, lanes, sharing=sharing, joint_rule=ctl["joint_rule"],
                               slot_s=float(ctl["slot_s"]), cores=per_ue, on_sample=on_sample)
    arrays = {}
    for i, c in cols.items():
        arrays[i] = {k: (np.asarray(v) if k == "phase" else np.asarray(v, dtype=float)) if isinstance(v, list) else v
                     for k, v in c.items()}
    return "".join(text), arrays, counters


def _ue_summary(specs, runs: Mapping, baselines: Mapping, slot_s: float) -> dict:
    """``ues`` block: per (algorithm, threshold) and UE id, the timeline's metrics and its oracle's.

    Across-UE figures (Jain's index, the weakest UE, per-UE optimum bounds) come from
    ris_core.records.multi_ue and ris_core.model.multi_ue (issue 30, built apart): they are called
    here, on these per-UE entries, once they exist."""
    block: dict = {"ids": [s["id"] for s in specs], "algorithms": {}}
    for (alg, thr), (per, counters) in runs.items():
        entry = {}
        for s in specs:
            i = s["instance"]
            a = per[i]
            e = shared_summary.mobile_entry(a, a["threshold_dbm"], s["speed_m_s"])
            e["oracle"] = shared_summary.mobile_entry(baselines[i]["oracle"], a["threshold_dbm"], s["speed_m_s"])
            entry[s["id"]] = e
        across = {"sharing": {k: v for k, v in counters.items() if k != "served"}}
        if "slots" in counters and counters["slots"]:
            # the share of the slots' time the RIS spent switching between the UEs' configurations
            across["switching_share"] = round(counters["switching_s"] / (counters["slots"] * float(slot_s)), 6)
        try:  # the analysis functions of issue 30 (ris_core/records/multi_ue.py), when present
            from ris_core.records import multi_ue  # type: ignore[attr-defined]
        except ImportError:
            multi_ue = None
        if multi_ue is not None and hasattr(multi_ue, "across_ues"):
            across.update(multi_ue.across_ues(entry))
        block["algorithms"].setdefault(alg, {})[f"{thr:g}"] = {"per_ue": entry, "across": across}
    return block


def run_multi_simulation(cfg: dict, out_dir: Path, *, algorithms: list[str], plots: bool = False,
                         workers: int | None = None, progress: bool | None = False) -> dict:
    """Every (algorithm, threshold) experiment of the UEs; returns the summary."""
    from .sim_run import finish_run

    t0 = time.perf_counter()
    out_dir.mkdir(parents=True, exist_ok=True)
    layout = layout_from_config(cfg)
    model = SignalModel.from_config(cfg, layout=layout)
    for alg in algorithms:
        build_controller(cfg, layout, algorithm=alg)  # a bad option fails here
    specs = ue_specs(cfg)
    timings = EmulatorTimings.from_config(cfg)
    hold = float(cfg["scan"]["hold_period_s"])
    thresholds = [float(v) for v in cfg["experiment"]["thresholds_dbm"]]
    if all(s["threshold_dbm"] is not None for s in specs):
        thresholds = thresholds[:1]  # every UE keeps its own: the sweep would repeat one experiment
    # one sounder per UE for the whole run (its noise blocks are drawn once, shared by the scans)
    sounders = {s["instance"]: EmulatedSounder(model.noise_mw, cfg["sounder"]["samples"], s["sounder_seed"],
                                               cache_blocks=64) for s in specs}
    runs: dict = {}
    baselines: dict = {}
    from ris_core.records.results import write_atomic

    write_atomic(out_dir / "config.yaml", dump_config(cfg))
    with CsvAppender(out_dir / "timeline.csv", MULTI_TIMELINE_COLUMNS) as timeline:
        for s in specs:
            traj = s["trajectory"]
            t, base = baseline_timelines(model, traj, hold)
            pos = traj.positions_at(t)
            baselines[s["instance"]] = {}
            tail = f",{csv_cell(s['id'])}\n"
            for name, p in base.items():
                tl = TimelineLines(name, None, s["speed_m_s"])
                timeline.append_text("".join(tl.line(ti, xyz, "hold", 0, pi, float("nan"))[:-1] + tail
                                             for ti, xyz, pi in zip(t.tolist(), pos.tolist(), p.tolist())))
                baselines[s["instance"]][name] = {"t_s": t, "power_dbm": p, "measured_dbm": np.full(len(t), np.nan),
                                                  "phase": np.full(len(t), "hold"), "trial": np.zeros(len(t)),
                                                  "end_s": traj.duration_s}
        for alg in algorithms:
            for thr in thresholds:
                text, per, counters = multi_scan(cfg, model, layout, specs, alg, thr, timings, sounders=sounders)
                timeline.append_text(text)
                runs[(alg, thr)] = (per, counters)
    summary = shared_summary.summarise(scan_positions(cfg), {})
    summary["mode"] = "continuous"
    summary["ues"] = _ue_summary(specs, runs, baselines, cfg["controller"]["slot_s"])
    summary["ues"]["sharing"] = cfg["controller"]["sharing"]
    summary["ues"]["baselines"] = list(MOBILE_BASELINES)
    return finish_run(out_dir, summary, cfg, t0, 1, None)


def format_ues(summary: Mapping) -> str:
    """The table of a several-UE run: one line per (algorithm, P_TS, UE), its oracle beside it."""
    block = summary["ues"]
    head = f"{'strategy':<16}{'P_TS':>7}{'UE':>8}{'outage':>9}{'oracle':>9}{'median':>9}{'p10':>9}{'adapt':>7}{'trials':>8}"
    lines = [f"sharing: {block['sharing']}", head, "-" * len(head)]

    def pct(v):
        return f"{'' if v is None else f'{100 * v:.1f}%':>9}"

    def num(v):
        return f"{'' if v is None else f'{v:.2f}':>9}"

    for alg, per in block["algorithms"].items():
        for thr, entry in per.items():
            for ue, e in entry["per_ue"].items():
                lines.append(f"{alg:<16}{thr:>7}{ue:>8}{pct(e['outage'])}{pct(e['oracle']['outage'])}"
                             f"{num(e['median_dbm'])}{num(e['p10_dbm'])}{e['adaptations']:>7}{e['trials']:>8}")
    lines.append("outage = time share of each UE's timeline with model power below its P_TS; oracle = its own "
                 "exact optimum at every instant")
    return "\n".join(lines)
