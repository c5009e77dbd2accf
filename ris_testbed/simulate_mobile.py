"""``ris-testbed simulate`` for a continuous scan (``scan.mode: continuous``): the UE moves.

Every feedback algorithm runs at every threshold and every speed of ``experiment.speeds_m_s``
(empty: ``scan.speed_m_s``; with ``scan.trajectory_file`` the file's own times, once), through the
same controller core, the continuous UE core (``ue_agent.mobile``) and the emulator core the
daemons use, on the emulator's emulated clock: each scan starts from its own seeded state, as a
fresh set of daemons does, so ``ue-agent`` with ``emulator.clock: emulated`` writes the same
timeline rows. The full-knowledge baselines (``oracle``: the exact optimum at every instant,
``off``, ``all_on``) are evaluated on the hold grid of the same trajectory.

Files: ``timeline.csv`` (one row per measurement, ris_core.model.mobility.TIMELINE_COLUMNS),
``summary.json`` (ris_core.records.summary's schema with its ``mobility`` block), ``config.yaml``.
"""

from __future__ import annotations

import multiprocessing as mp
import time
from collections.abc import Mapping
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from channel_emulator.core import Clock, EmulatorCore, EmulatorTimings, Motion
from channel_emulator.sounder import EmulatedSounder
from ris_controller.core import build_controller
from ris_core.records import summary as shared_summary
from ris_core.config import dump_config
from ris_core.model.layout import Layout
from ris_core.model.mobility import MOBILE_BASELINES, TIMELINE_COLUMNS, TimelineLines, Trajectory
from ris_core.model.optimum import optimum_states
from ris_core.records.results import CsvAppender, write_atomic
from ris_core.model.scan import scan_positions
from ris_core.model.signal_model import SignalModel, layout_from_config, lin_to_db
from ue_agent.mobile import MovingUeCore

__all__ = ["run_mobile_simulation", "speeds_of", "mobile_scan", "baseline_timelines"]

_CHUNK = 4096  # grid positions per batch of phasors (4096 x 127 complex = 8 MB)


def speeds_of(cfg: Mapping) -> list[float]:
    """The speeds a run sweeps; a trajectory file has one, its mean speed."""
    if cfg["scan"].get("trajectory_file"):
        return [round(Trajectory.from_config(cfg).mean_speed_m_s, 6)]
    return [float(v) for v in (cfg["experiment"]["speeds_m_s"] or [cfg["scan"]["speed_m_s"]])]


def _trajectory(cfg: Mapping, speed: float) -> Trajectory:
    return Trajectory.from_config(cfg, speed_m_s=None if cfg["scan"].get("trajectory_file") else speed)


@dataclass
class _MobileRun:
    cfg: dict
    layout: Layout
    model: SignalModel
    sounder: EmulatedSounder
    timings: EmulatorTimings


def baseline_timelines(model: SignalModel, trajectory: Trajectory, hold_period_s: float) -> tuple[np.ndarray, dict]:
    """The hold grid's times and each full-knowledge baseline's model power there (dBm)."""
    t = trajectory.hold_grid(hold_period_s)
    pos = trajectory.positions_at(t)
    gamma = model.state_coefficients()
    out = {name: np.empty(len(t)) for name in MOBILE_BASELINES}
    off = model.off_coefficients()
    on = gamma[:, 0]
    for lo in range(0, len(t), _CHUNK):
        v = model.element_phasors(pos[lo:lo + _CHUNK])
        _, h_opt = optimum_states(v, gamma)
        for name, h in (("oracle", h_opt), ("off", v @ off), ("all_on", v @ on)):
            out[name][lo:lo + _CHUNK] = lin_to_db(model.signal_mw_from_h(h) + model.noise_mw)
    return t, out


def mobile_scan(run: _MobileRun, alg: str, thr: float, speed: float) -> tuple[str, dict]:
    """One (algorithm, threshold, speed) scan: its timeline lines and arrays for the summary."""
    cfg = run.cfg
    scan = cfg["scan"]
    trajectory = _trajectory(cfg, speed)
    lines = TimelineLines(alg, thr, speed)
    text: list[str] = []
    cols: dict[str, list] = {"t_s": [], "power_dbm": [], "measured_dbm": [], "phase": [], "trial": [], "worse": []}
    t_, p_, m_, ph_, tr_ = (cols[k].append for k in ("t_s", "power_dbm", "measured_dbm", "phase", "trial"))

    def on_sample(rec) -> None:
        text.append(lines.line(rec.t_s, rec.position_m, rec.phase, rec.trial, rec.truth_dbm, rec.measured_dbm))
        t_(rec.t_s)
        p_(rec.truth_dbm)
        m_(rec.measured_dbm)
        ph_(rec.phase)
        tr_(rec.trial)

    from .in_process import run_closed_loop  # the daemons' nodes in process, as stop-and-go

    controller = build_controller(cfg, run.layout, algorithm=alg)
    ue_core = MovingUeCore.from_config(trajectory, thr, scan)
    motion = Motion(trajectory, float(scan["hold_period_s"]), Clock.EMULATED)
    emulator = EmulatorCore(run.model, run.sounder, run.timings, motion)
    run_closed_loop(controller, ue_core, emulator, np.empty((0, run.model.m)),
                    on_trial=lambda rec: cols["worse"].append(rec.worse), on_position=lambda rec: None,
                    on_sample=on_sample)
    # the trial bits (one per trial row, in order) say which trials showed a losing candidate
    arrays = {k: np.asarray(v, dtype=float) if k not in ("phase", "worse") else np.asarray(v) for k, v in cols.items()}
    arrays["end_s"] = trajectory.duration_s
    return "".join(text), arrays


_worker: _MobileRun | None = None


def _init(run: _MobileRun) -> None:
    global _worker
    _worker = run


def _scan_in_worker(alg: str, thr: float, speed: float):
    assert _worker is not None
    return mobile_scan(_worker, alg, thr, speed)


def run_mobile_simulation(cfg: dict, out_dir: Path, *, algorithms: list[str], plots: bool = True,
                          workers: int | None = None, progress: bool | None = False) -> dict:
    """The continuous-mobility evaluation (module docstring); returns the summary. ``progress``
    as ``run_simulation``'s: scans finished, trials, adaptations, rate and ETA (a line on a
    terminal, a ``progress`` log event every 10 s elsewhere; False: nothing)."""
    from .sim_run import ScanProgress, result_showing_progress

    t0 = time.perf_counter()
    out_dir.mkdir(parents=True, exist_ok=True)
    layout = layout_from_config(cfg)
    model = SignalModel.from_config(cfg, layout=layout)
    for alg in algorithms:
        build_controller(cfg, layout, algorithm=alg)  # a bad option fails here, not in a worker
    speeds = speeds_of(cfg)
    thresholds = [float(v) for v in cfg["experiment"]["thresholds_dbm"]]
    sounder = EmulatedSounder(model.noise_mw, cfg["sounder"]["samples"], cfg["sounder"]["seed"], cache_blocks=64)
    run = _MobileRun(cfg, layout, model, sounder, EmulatorTimings.from_config(cfg))
    tasks = [(alg, thr, v) for v in speeds for alg in algorithms for thr in thresholds]
    hold = float(cfg["scan"]["hold_period_s"])
    workers = max(1, min(workers or 1, len(tasks)))
    pool = None
    futures = {}
    if workers > 1:
        pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("fork"), initializer=_init, initargs=(run,))
        futures = {i: pool.submit(_scan_in_worker, *task) for i, task in enumerate(tasks)}
    runs: dict = {}
    shown = ScanProgress(len(tasks), 0, progress, arrays_of=lambda result: result[1])
    try:
        write_atomic(out_dir / "config.yaml", dump_config(cfg))
        with CsvAppender(out_dir / "timeline.csv", TIMELINE_COLUMNS) as timeline:
            for v in speeds:
                t, base = baseline_timelines(model, _trajectory(cfg, v), hold)
                pos = _trajectory(cfg, v).positions_at(t)
                for name, p in base.items():
                    lines = TimelineLines(name, None, v)
                    timeline.append_text("".join(lines.line(ti, xyz, "hold", 0, pi, float("nan"))
                                                 for ti, xyz, pi in zip(t.tolist(), pos.tolist(), p.tolist())))
                    arrays = {"t_s": t, "power_dbm": p, "measured_dbm": np.full(len(t), np.nan),
                              "phase": np.full(len(t), "hold"), "trial": np.zeros(len(t)), "end_s": t[-1]}
                    for thr in thresholds:
                        runs[(name, thr, v)] = arrays
            for i, (alg, thr, v) in enumerate(tasks):
                text, arrays = (result_showing_progress(futures[i], futures, shown) if pool
                                else mobile_scan(run, alg, thr, v))
                timeline.append_text(text)
                runs[(alg, thr, v)] = arrays
                shown.done(i, arrays)
    finally:
        shown.close()
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    summary = shared_summary.summarise(scan_positions(cfg), {})
    shared_summary.add_mobility(summary, runs, baselines=MOBILE_BASELINES)
    summary["mode"] = "continuous"
    t = run.timings
    summary["mobility"]["timings"] = {"switching_time_s": t.switching_time_s, "measurement_time_s": t.measurement_time_s,
                                      "link_latency_s": t.link_latency_s, "hold_period_s": hold,
                                      "repeats": cfg["scan"]["repeats"]}
    from .sim_run import finish_run
    return finish_run(out_dir, summary, cfg, t0, workers, (".plots_mobility", "plot_mobility") if plots else None)
