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
id the timeline's entry (``ris_core.records.multi_ue.ue_entry``, time-weighted as one UE's mobile
summary) beside that UE's oracle (its exact optimum at the instants of its own rows: no UE can do
better, whatever the sharing); ``across`` (``across_ues``: the weakest UE's outage, Jain's
fairness of the medians, the switching share; and the share of the time some UE is in outage);
``bounds`` (ris_testbed/multi_bounds.py: the oracles', the per-UE optima's joint bound and, under
joint, the joint search).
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
from ris_core.records import multi_ue
from ris_core.records import summary as shared_summary
from ris_core.net.telemetry import encode_states
from ris_core.records.results import KEPT_TIMELINE_COLUMNS, CsvAppender, csv_cell
from ue_agent.mobile import MovingUeCore

from . import multi_bounds
from .simulate_mobile import baseline_timelines

__all__ = ["MULTI_TIMELINE_COLUMNS", "ue_trajectory", "ue_specs", "multi_scan", "run_multi_simulation"]

# The single-UE timeline's columns and the UE's id. Only a config with a `ues:` list writes this
# column: a config without one runs simulate_mobile/simulate as before, so a single UE's rows,
# files and run hashes stay byte for byte what they were.
MULTI_TIMELINE_COLUMNS = (*TIMELINE_COLUMNS, "ue_id")
# kept.csv of a simulate run of several UEs: a ue-agent's continuous kept.csv (t_s, tick, kept),
# for each experiment and UE (the live view's replay shows the configuration from it)
MULTI_KEPT_COLUMNS = ("strategy", "threshold_dbm", "ue_id", *KEPT_TIMELINE_COLUMNS)


def _controller_for(cfg: Mapping, layout, alg: str, instance: int):
    """UE ``instance``'s own core (time_shared): its own seeded initial configuration; the
    first UE's is the one-UE controller's."""
    return build_controller(cfg, layout, algorithm=alg, instance=instance)


def multi_scan(cfg: Mapping, model: SignalModel, layout, specs: list[dict], alg: str, thr: float,
               timings: EmulatorTimings, *, sounders: dict | None = None,
               kept: list[str] | None = None) -> tuple[str, dict, dict]:
    """One experiment of every UE: its timeline lines (with ue_id), per UE the arrays for the
    summary, and the controller's sharing counters; ``kept`` gets its kept.csv lines (each UE's
    kept configuration where it changed, as a ue-agent writes its own)."""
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

    last_kept: dict[int, str] = {}

    def on_kept(i: int, cmd) -> None:
        text = encode_states(cmd.states)
        if kept is not None and text != last_kept.get(i):
            last_kept[i] = text
            s = by_instance[i]
            own_thr = thr if s["threshold_dbm"] is None else float(s["threshold_dbm"])
            kept.append(f"{csv_cell(alg)},{csv_cell(own_thr)},{csv_cell(s['id'])},{cmd.t_s!r},{cmd.tick},{text}\n")

    by_instance = {s["instance"]: s for s in specs}
    from .in_process import run_multi_ue

    sharing = ctl["sharing"]
    per_ue = None
    if sharing == "time_shared":
        per_ue = {s["instance"]: _controller_for(cfg, layout, alg, s["instance"]) for s in specs}
        controller = per_ue[specs[0]["instance"]]
    else:
        controller = build_controller(cfg, layout, algorithm=alg)
    _, counters = run_multi_ue(controller, cores, lanes, sharing=sharing, joint_rule=ctl["joint_rule"],
                               slot_s=float(ctl["slot_s"]), cores=per_ue, on_sample=on_sample, on_kept=on_kept)
    arrays = {}
    for i, c in cols.items():
        arrays[i] = {k: (np.asarray(v) if k == "phase" else np.asarray(v, dtype=float)) if isinstance(v, list) else v
                     for k, v in c.items()}
    return "".join(text), arrays, counters


def _switching_share(counters: Mapping, slot_s: float) -> float | None:
    """The share of the surface's time spent switching between the UEs' configurations.

    time_shared counts ``slots`` begun (the first included, which opens with no switch),
    ``switches`` (slots whose configuration differed from the one shown) and their total time
    ``switching_s``; its slots are anchored to the frame's origin, so a switch is taken out of
    its slot, not added to it: ``within_slots``. joint never switches between UEs: 0."""
    slots = counters.get("slots")
    if not slots:
        return 0.0
    switches = int(counters["switches"])
    per_switch = counters["switching_s"] / switches if switches else 0.0
    return multi_ue.switching_share(switches, float(slot_s), per_switch, slots=int(slots), within_slots=True)


def _ue_summary(model, specs, runs: Mapping, slot_s: float, search: Mapping | None) -> dict:
    """``ues`` block: per (algorithm, threshold) and UE id the timeline's entry
    (``ris_core.records.multi_ue.ue_entry``, time-weighted, with its speed and adaptations) beside
    its oracle's; ``across``: the across-UE figures (``across_ues``), the share of the time some UE
    is in outage and the sharing counters; ``bounds`` (ris_testbed/multi_bounds.py)."""
    block: dict = {"ids": [s["id"] for s in specs], "algorithms": {}}
    for (alg, thr), (per, counters) in runs.items():
        entry, timelines, oracles = {}, {}, {}
        for s in specs:
            a = per[s["instance"]]
            own_thr, end = a["threshold_dbm"], a["end_s"]
            e = multi_ue.ue_entry(a["power_dbm"], own_thr, t_s=a["t_s"], trials=a["phase"] == "trial", end_s=end)
            e["speed_m_s"] = s["speed_m_s"]
            e["adaptations"] = int(np.sum((a["phase"] == "trial") & (a["trial"] == 1)))
            best = multi_bounds.oracle_at(model, s["trajectory"], a["t_s"])
            e["oracle"] = multi_ue.ue_entry(best, own_thr, t_s=a["t_s"], end_s=end)
            entry[s["id"]] = e
            timelines[s["id"]] = (a["t_s"], a["power_dbm"], own_thr, end)
            oracles[s["id"]] = (a["t_s"], best, own_thr, end)
        across = multi_ue.across_ues(entry, share=_switching_share(counters, slot_s))
        across["any_ue_outage"] = multi_ue.any_ue_outage(timelines)
        across["sharing"] = {k: v for k, v in counters.items() if k != "served"}
        block["algorithms"].setdefault(alg, {})[f"{thr:g}"] = {
            "per_ue": entry, "across": across, "bounds": multi_bounds.ue_bounds(entry, timelines, oracles, search)}
    return block


def sweep_points(cfg: Mapping) -> list[tuple[int, str]]:
    """The (N, sharing) points of ``experiment.ues_counts`` x ``experiment.sharing_modes`` (empty:
    every UE; ``controller.sharing``)."""
    exp = cfg["experiment"]
    counts = exp.get("ues_counts") or [len(cfg["ues"])]
    modes = exp.get("sharing_modes") or [cfg["controller"]["sharing"]]
    return [(int(n), str(m)) for n in counts for m in modes]


def point_config(cfg: Mapping, n: int, sharing: str) -> dict:
    """The config of one point of the sweep: the first ``n`` UEs of the list, that sharing."""
    import copy

    out = copy.deepcopy(dict(cfg))
    out["ues"] = out["ues"][:n]
    out["controller"]["sharing"] = sharing
    out["experiment"]["ues_counts"] = [n]
    out["experiment"]["sharing_modes"] = [sharing]
    return out


def run_multi_simulation(cfg: dict, out_dir: Path, *, algorithms: list[str], plots: bool = False,
                         workers: int | None = None, progress: bool | None = False) -> dict:
    """Every (algorithm, threshold) experiment of the UEs; returns the summary. A sweep of several
    (N, sharing) points (``sweep_points``) runs each into ``out_dir/n{N}-{sharing}/`` and writes the
    sweep's summary (``ues_sweep``: per point its across-UE figures and bounds) in ``out_dir``."""
    points = sweep_points(cfg)
    if len(points) == 1:
        return _run_point(point_config(cfg, *points[0]), out_dir, algorithms=algorithms)
    from .sim_run import finish_run

    t0 = time.perf_counter()
    out_dir.mkdir(parents=True, exist_ok=True)
    block: dict = {"points": []}
    for n, sharing in points:
        name = f"n{n}-{sharing}"
        one = _run_point(point_config(cfg, n, sharing), out_dir / name, algorithms=algorithms)
        block["points"].append({"ue_count": n, "sharing": sharing, "dir": name, "ids": one["ues"]["ids"],
                                "algorithms": {alg: {thr: _point_figures(e) for thr, e in per.items()}
                                               for alg, per in one["ues"]["algorithms"].items()}})
    summary = {"mode": "continuous", "ues_sweep": block}
    return finish_run(out_dir, summary, cfg, t0, 1, None)


def _point_figures(e: Mapping) -> dict:
    """A sweep point's experiment in the sweep's summary: its across-UE figures (not the
    controller's counters) and its bounds (not their per-UE entries, which its own summary has)."""
    return {"across": {k: v for k, v in e["across"].items() if k != "sharing"},
            "bounds": {k: {kk: vv for kk, vv in b.items() if kk != "per_ue"} for k, b in e["bounds"].items()}}


def _run_point(cfg: dict, out_dir: Path, *, algorithms: list[str]) -> dict:
    """Every (algorithm, threshold) experiment of one point's UEs; returns its summary."""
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
    from ris_core.records.results import write_atomic

    write_atomic(out_dir / "config.yaml", dump_config(cfg))
    with CsvAppender(out_dir / "timeline.csv", MULTI_TIMELINE_COLUMNS) as timeline, \
            CsvAppender(out_dir / "kept.csv", MULTI_KEPT_COLUMNS) as kept_log:
        for s in specs:
            traj = s["trajectory"]
            t, base = baseline_timelines(model, traj, hold)
            pos = traj.positions_at(t)
            tail = f",{csv_cell(s['id'])}\n"
            for name, p in base.items():
                tl = TimelineLines(name, None, s["speed_m_s"])
                timeline.append_text("".join(tl.line(ti, xyz, "hold", 0, pi, float("nan"))[:-1] + tail
                                             for ti, xyz, pi in zip(t.tolist(), pos.tolist(), p.tolist())))
        for alg in algorithms:
            for thr in thresholds:
                kept: list[str] = []
                text, per, counters = multi_scan(cfg, model, layout, specs, alg, thr, timings, sounders=sounders,
                                                 kept=kept)
                timeline.append_text(text)
                kept_log.append_text("".join(kept))
                runs[(alg, thr)] = (per, counters)
    summary = shared_summary.summarise(scan_positions(cfg), {})
    summary["mode"] = "continuous"
    search = None
    if cfg["controller"]["sharing"] == "joint":  # the search is joint's reference (multi_bounds)
        own = [s["threshold_dbm"] for s in specs]
        search = multi_bounds.joint_reference(model, specs, hold, None if None in own or len(set(own)) == 1 else own)
    summary["ues"] = _ue_summary(model, specs, runs, cfg["controller"]["slot_s"], search)
    summary["ues"]["sharing"] = cfg["controller"]["sharing"]
    summary["ues"]["baselines"] = list(MOBILE_BASELINES)
    return finish_run(out_dir, summary, cfg, t0, 1, None)


def format_ues(summary: Mapping) -> str:
    """The console report of a several-UE run: per (algorithm, P_TS) ``format_multi_ue``'s table
    (each UE beside its oracle, then the across-UE figures), then the bounds."""
    block = summary["ues"]
    out = []
    for alg, per in block["algorithms"].items():
        for thr, exp in per.items():
            out.append(f"{alg}, P_TS {thr} dBm, sharing {block['sharing']}")
            out.append(multi_ue.format_multi_ue({"ues": exp["per_ue"], **exp["across"]}))
            out.append(multi_bounds.format_bounds(exp["bounds"], exp["across"]))
            out.append("")
    return "\n".join(out).rstrip()



def format_sweep(summary: Mapping) -> str:
    """The console table of a sweep: per (N, sharing, algorithm, P_TS) the across-UE figures and
    the bounds beside them."""
    head = (f"{'N':>3} {'sharing':<12}{'strategy':<14}{'P_TS':>6}{'weakest':>9}{'oracle':>9}{'some UE':>9}"
            f"{'bound':>9}{'search':>9}{'Jain':>7}{'switch':>8}")
    lines = [head, "-" * len(head)]

    def pct(v):
        return f"{'-' if v is None else f'{100 * v:.1f}%':>9}"

    for p in summary["ues_sweep"]["points"]:
        for alg, per in p["algorithms"].items():
            for thr, e in per.items():
                a, b = e["across"], e["bounds"]
                found = b.get("search", {}).get("weakest_ue_outage")
                jain = "-" if a["jain_fairness"] is None else f"{a['jain_fairness']:.3f}"
                lines.append(f"{p['ue_count']:>3} {p['sharing']:<12}{alg:<14}{thr:>6}{pct(a['weakest_ue_outage'])}"
                             f"{pct(b['oracle']['weakest_ue_outage'])}{pct(a['any_ue_outage'])}"
                             f"{pct(b['bound']['any_ue_outage'])}{pct(found)}{jain:>7}{pct(a['switching_share'])[1:]}")
    lines.append("weakest = the weakest UE's outage (oracle: of the UEs' own optima, a lower bound); some UE = share "
                 "of the time some UE is in outage (bound: of min_u(P_u* - T_u), a lower bound); search = the "
                 "weakest UE's outage under the joint search (joint only; a search, not a bound)")
    return "\n".join(lines)
