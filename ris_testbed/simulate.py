"""``ris-testbed simulate``: the paper's evaluation, offline.

Baselines with full position knowledge (``off``, ``all_on``, ``mc``, ``optimum``) and, for every
feedback algorithm and threshold, a full stop-and-go scan with the closed loop run in process
through the daemons' own nodes (ris_testbed/in_process.py: the controller, the UE and the
channel emulator with its RIS, channel and sounder), on a virtual clock. Each
threshold's scan starts from its own seeded state, exactly as a fresh set of daemons does, so
``ue-agent`` with a lossless link reproduces these rows. Being independent, the scans of a large
run go to forked worker processes, one per free CPU; the files are the same whatever runs where.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import threading
import time
from collections.abc import Callable, Mapping
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from channel_emulator.core import EmulatorCore, EmulatorTimings
from channel_emulator.sounder import EmulatedSounder
from ris_controller.algorithms import available_algorithms
from ris_controller.core import build_controller
from ris_core.node import loop
from ris_core.records import summary as shared_summary
from ris_core.config import dump_config, load_config, source_of
from ris_core.errors import ConfigError
from ris_core.model.layout import Layout
from ris_core.model.mobility import is_continuous
from ris_core.model.optimum import block_rows, optimum_states
from ris_core.records.results import (
    RESULT_COLUMNS, TRACE_COLUMNS, CsvAppender, ScanLines, csv_cell, fmt_float, write_atomic,
    xyz_cells,
)
from ris_core.model.scan import scan_positions
from ris_core.model.signal_model import ScanPhasors, SignalModel, layout_from_config, lin_to_db
from ue_agent import core as ue

from .in_process import run_closed_loop
from .sim_run import ScanProgress, finish_run, result_showing_progress

BASELINES = ("off", "all_on", "mc", "optimum")

__all__ = ["run_simulation", "baseline_powers", "run_closed_loop", "summarise", "register", "algorithms_of"]


# --- baselines -----------------------------------------------------------------------------------


def baseline_powers(model: SignalModel, phasors: np.ndarray | ScanPhasors, cfg: Mapping) -> dict[str, np.ndarray]:
    """Model power (dBm) per position of each full-knowledge baseline.

    ``phasors``: the scan's element phasors, an array or a :class:`ScanPhasors` (then block by
    block, for a large RIS; the values are the same bit for bit)."""
    p = len(phasors)
    out = {"off": np.empty(p), "all_on": np.empty(p), "mc": np.empty(p), "optimum": np.empty(p)}
    gamma = model.state_coefficients()  # (M, K)
    if isinstance(phasors, ScanPhasors):
        blocks, rows_of = phasors.blocks(), phasors.rows
    else:
        blocks, rows_of = [(0, p, phasors)], lambda lo, hi: phasors[lo:hi]
    off_gamma, all_on = model.off_coefficients(), np.zeros((1, model.m), dtype=np.int64)
    for lo, hi, v in blocks:
        out["off"][lo:hi] = lin_to_db(model.signal_mw_from_h(v @ off_gamma) + model.noise_mw)
        out["all_on"][lo:hi] = model.power_dbm(phasors=v, states=all_on)[:, 0]
        _, h_opt = optimum_states(v, gamma)  # exact for any alphabet (ris_core.model.optimum)
        out["optimum"][lo:hi] = lin_to_db(model.signal_mw_from_h(h_opt) + model.noise_mw)
    # mc: the paper's Monte Carlo benchmark, fresh random configurations at every position
    exp = cfg["experiment"]
    k = exp["mc_iterations"]
    rng = np.random.default_rng([exp["seed"], 0x3C])
    best = np.full(p, -np.inf)
    # Positions per batch: temporaries of ~1 MB stay in cache and below malloc's mmap threshold
    # (tens of MB were mapped and page-faulted anew per batch). The batches draw the same stream
    # and each position's sums are the same, so the values do not depend on the batch size.
    chunk = max(1, 65_536 // (k * model.m))
    rows = np.arange(model.m)
    for lo in range(0, p, chunk):
        hi = min(p, lo + chunk)
        s = rng.integers(0, gamma.shape[1], size=(hi - lo, k, model.m))
        h = np.einsum("nm,nkm->nk", rows_of(lo, hi), gamma[rows, s])
        best[lo:hi] = np.max(np.abs(h), axis=1)
    out["mc"] = lin_to_db(model.bs_power_mw * best**2 + model.noise_mw)
    return out


# --- the closed loop in process: the daemons' own nodes (ris_testbed/in_process.py) ------------------


def make_sounder(cfg: Mapping, model: SignalModel, *, cache_blocks: int = 16) -> EmulatedSounder:
    return EmulatedSounder(model.noise_mw, cfg["sounder"]["samples"], cfg["sounder"]["seed"], cache_blocks=cache_blocks)


def trace_row(strategy: str, threshold: float, pos, rec: loop.RecordTrial) -> list:
    return [strategy, threshold, rec.position_index, *pos, rec.trial, rec.label, rec.worse,
            rec.measured_dbm, rec.reference_dbm, rec.kept, rec.truth_dbm]


def result_row(strategy: str, threshold: float | None, rec: loop.RecordPosition) -> list:
    return [*rec.position_m, strategy, threshold, rec.truth_dbm, rec.measured_dbm, rec.trials]


# --- one scan, in this process or a worker -----------------------------------------------------------

# A scan's noise blocks, for the sounder of a whole run: a position needs one block per 32
# measurements, so this holds every block of a default scan (1380 positions, 4 kB a block, at
# most 16 MB), and the scans after the first draw none.
_RUN_CACHE_BLOCKS = 4096


@dataclass
class _Run:
    """What every scan of a run shares. Forked workers inherit it instead of receiving a copy."""

    cfg: dict
    layout: Layout
    model: SignalModel
    positions: np.ndarray
    phasors: ScanPhasors  # v[i] of position i
    sounder: EmulatedSounder
    xyz_cells: list[str]  # the x, y, z cells of each position, formatted once for all rows
    timings: EmulatorTimings  # the emulator's modelled durations (the virtual clock's steps)


_worker_run: _Run | None = None  # set in each worker by _init_worker


def _init_worker(run: _Run) -> None:
    global _worker_run
    _worker_run = run


def _scan_in_worker(alg: str, thr) -> tuple[str, str, dict[str, np.ndarray]]:
    assert _worker_run is not None
    return _scan(_worker_run, alg, thr)


def _baselines_in_worker() -> dict[str, np.ndarray]:
    assert _worker_run is not None
    return baseline_powers(_worker_run.model, _worker_run.phasors, _worker_run.cfg)


def _scan(run: _Run, alg: str, thr) -> tuple[str, str, dict[str, np.ndarray]]:
    """One (algorithm, threshold) scan from its own seeded state, as a fresh set of daemons runs it.

    Returns the results and trace CSV lines and the per-position arrays for the summary. The lines
    are the ones ``CsvAppender.append`` writes for ``result_row``/``trace_row``, formatted here
    with one f-string per row because per-cell formatting cost as much as the scan itself.
    """
    n = len(run.positions)
    arrays = {k: np.full(n, np.nan) for k in ("power_dbm", "measured_dbm", "trials")}
    power, measured, trials = arrays["power_dbm"], arrays["measured_dbm"], arrays["trials"]
    lines = ScanLines(alg, thr, run.positions, xyz=run.xyz_cells)
    trace_lines: list[str] = []
    result_lines: list[str] = []

    def on_trial(rec: loop.RecordTrial) -> None:
        trace_lines.append(lines.trial_line(rec))

    def on_position(rec: loop.RecordPosition) -> None:
        i = rec.position_index
        result_lines.append(lines.position_line(rec))
        power[i] = rec.truth_dbm
        measured[i] = rec.measured_dbm
        trials[i] = rec.trials

    controller = build_controller(run.cfg, run.layout, algorithm=alg)
    ue_core = ue.UeCore(run.positions, thr, run.cfg["scan"]["repeats"])
    run_closed_loop(
        controller, ue_core, EmulatorCore(run.model, run.sounder, run.timings), run.phasors,
        on_trial=on_trial, on_position=on_position,
    )
    return "".join(result_lines), "".join(trace_lines), arrays


def _usable_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _running_elsewhere() -> int | None:
    """Tasks the machine runs besides this process, at this instant (Linux), else None."""
    try:
        with open("/proc/loadavg") as f:
            running = int(f.read().split()[3].split("/")[0])  # "0.52 0.58 0.59 3/144 2687": 3 now
    except (OSError, ValueError, IndexError):
        return None
    return max(0, running - 1)


def _auto_workers(scans: int, positions: int, running_elsewhere: int | None) -> int:
    """Worker processes for ``scans`` scans: one per CPU that other work leaves free.

    None (in process) for small runs, where starting workers costs more than it saves, and
    where fork is unavailable or unsafe. With the CPUs busy elsewhere, workers do not help and
    even hurt: the scheduler (autogroup) gives this session the same share however many
    processes it runs, and the longest scan, which bounds the run, then gets a part of it.
    """
    if scans < 2 or scans * positions < 2000:
        return 1
    if not sys.platform.startswith("linux") or threading.active_count() > 1:
        # Workers are forked: they inherit the run instead of re-importing and rebuilding it, which
        # would cost what they save. Forking a process with other threads may copy a lock one of
        # them holds, and fork is not safe on macOS; run in process there.
        return 1
    return max(1, min(scans, _usable_cpus() - (running_elsewhere or 0)))


# --- summary -------------------------------------------------------------------------------------
# The schema and the table are ris_core.records.summary's, shared with the demo and the ue-agent.


def summarise(
    positions: np.ndarray,
    baselines: Mapping[str, np.ndarray],
    runs: Mapping[tuple[str, float], Mapping[str, np.ndarray]],
    *,
    row_x_m: float = 0.92,
) -> dict:
    """Summary statistics (ris_core.records.summary's schema) with the full-knowledge baselines.
    ``runs[(algorithm, threshold)]`` has arrays ``power_dbm``, ``measured_dbm`` and ``trials`` in
    scan order."""
    return shared_summary.summarise(positions, runs, baselines=baselines, row_x_m=row_x_m)


format_summary = shared_summary.format_summary


# --- the command -----------------------------------------------------------------------------------


def algorithms_of(cfg: Mapping) -> list[str]:
    """``experiment.algorithms`` with ``all`` expanded to every built-in algorithm, in order."""
    out: list[str] = []
    for name in cfg["experiment"]["algorithms"]:
        if name != "all" and name not in available_algorithms() and ":" not in name:
            raise ConfigError(
                f"{source_of(cfg)}: experiment.algorithms: unknown algorithm {name!r} "
                f"(built-in: all, {', '.join(available_algorithms())})"
            )
        for alg in available_algorithms() if name == "all" else [name]:
            if alg not in out:
                out.append(alg)
    return out


def run_simulation(cfg: dict, out_dir: Path, *, plots: bool = True, log=print, workers: int | None = None,
                   progress: bool | None = False) -> dict:
    """The whole evaluation: baselines, then every (algorithm, threshold) scan.

    The scans are independent (each starts from its own seeded state), so with ``workers`` > 1
    they run in that many forked worker processes; ``None`` picks one per CPU left free by other
    work, for large runs (see ``_auto_workers``). The files are the same whatever the number of
    workers: rows are written in the serial order. ``progress``: scans finished, trials,
    adaptations, rate and ETA, as a line on a terminal (None: there, else log events) or not (False).
    """
    t0 = time.perf_counter()
    # what else runs, sampled during the setup; the least seen is what will keep running
    elsewhere = [_running_elsewhere()]
    algorithms = algorithms_of(cfg)  # a typo fails before any work
    if cfg.get("ues"):  # several UEs on one RIS (issue 30): their own run, rows with a ue_id column
        from .simulate_multi import run_multi_simulation

        return run_multi_simulation(cfg, out_dir, algorithms=algorithms, plots=plots, workers=workers,
                                    progress=progress)
    if is_continuous(cfg):  # the UE moves while the loop runs: its own sweep (simulate_mobile)
        from .simulate_mobile import run_mobile_simulation

        return run_mobile_simulation(cfg, out_dir, algorithms=algorithms, plots=plots,
                                     workers=workers if workers is not None else min(2, _usable_cpus()),
                                     progress=progress)
    out_dir.mkdir(parents=True, exist_ok=True)
    layout = layout_from_config(cfg)
    model = SignalModel.from_config(cfg, layout=layout)
    positions = scan_positions(cfg)
    # whole, or block by block for a large RIS (memory per point bounded, the same values); the
    # blocks align with the optimum's so its values do not depend on them
    phasors = ScanPhasors(model, positions, align=block_rows(len(positions), model.state_coefficients()))
    elsewhere.append(_running_elsewhere())
    tasks = [(alg, thr) for alg in algorithms for thr in cfg["experiment"]["thresholds_dbm"]]
    for alg in algorithms:
        # fails on a bad algorithm option here rather than in a worker, and loads the codebook
        # once: forked workers inherit the memoised one
        build_controller(cfg, layout, algorithm=alg)
    elsewhere.append(_running_elsewhere())
    run = _Run(cfg, layout, model, positions, phasors, make_sounder(cfg, model, cache_blocks=_RUN_CACHE_BLOCKS),
               xyz_cells(positions), EmulatorTimings.from_config(cfg))
    if workers is None:
        seen = [n for n in elsewhere if n is not None]
        workers = _auto_workers(len(tasks), len(positions), min(seen) if seen else None)
    workers = max(1, min(workers, len(tasks)))
    pool = None
    scans: dict[int, object] = {}
    if workers > 1:
        pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("fork"),
                                   initializer=_init_worker, initargs=(run,))
        # Higher thresholds trigger more adaptations, so their scans take longer: start those first
        # (longest first keeps the workers evenly busy). The baselines go to the first worker
        # done with its first scan; in this process they would take CPU from the longest scan.
        # Rows are still written in task order.
        order = sorted(range(len(tasks)), key=lambda i: -float(tasks[i][1]))
        for i in order[:workers]:
            scans[i] = pool.submit(_scan_in_worker, *tasks[i])
        baselines_job = pool.submit(_baselines_in_worker)
        for i in order[workers:]:
            scans[i] = pool.submit(_scan_in_worker, *tasks[i])
    # after the fork: the workers must not inherit the display
    shown = ScanProgress(len(tasks), len(positions), progress)
    try:
        baselines = baselines_job.result() if pool else baseline_powers(model, phasors, cfg)
        write_atomic(out_dir / "config.yaml", dump_config(cfg))
        runs: dict[tuple[str, float], dict[str, np.ndarray]] = {}
        with CsvAppender(out_dir / "results.csv", RESULT_COLUMNS) as results, CsvAppender(
            out_dir / "trace.csv", TRACE_COLUMNS
        ) as trace:
            results.append_text("".join(
                f"{run.xyz_cells[i]},{csv_cell(name)},,{fmt_float(float(p[i]))},,\n"
                for name, p in baselines.items() for i in range(len(positions))
            ))
            for i, (alg, thr) in enumerate(tasks):
                result_text, trace_text, arrays = (result_showing_progress(scans[i], scans, shown) if pool
                                                   else _scan(run, alg, thr))
                shown.done(i, arrays)
                results.append_text(result_text)
                trace.append_text(trace_text)
                runs[(alg, float(thr))] = arrays
    finally:
        shown.close()
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    figures = (".plots", "plot_results") if plots else None
    return finish_run(out_dir, summarise(positions, baselines, runs), cfg, t0, workers, figures)


def cmd_simulate(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    if args.threshold_dbm is not None:
        cfg["experiment"]["thresholds_dbm"] = [args.threshold_dbm]
    if args.algorithms:
        cfg["experiment"]["algorithms"] = [a.strip() for a in args.algorithms.split(",") if a.strip()]
    out = Path(args.out)
    from .sweep_record import sweep_record

    with sweep_record(out, cfg, algorithms_of(cfg), note=args.note):  # run.json: status, git, note
        summary = run_simulation(cfg, out, plots=not args.no_plots, workers=args.workers, progress=None)
    if summary.get("ues_sweep"):  # several (N, sharing) points of a ues: list, each its own directory
        from .simulate_multi import format_sweep

        print(format_sweep(summary))
    elif summary.get("ues"):
        from .simulate_multi import format_ues

        print(format_ues(summary))
    else:
        print(format_summary(summary))
    files = (("timeline.csv", "kept.csv") if summary.get("ues") else ("timeline.csv",) if summary.get("mobility") else
             () if summary.get("ues_sweep") else ("results.csv", "trace.csv"))
    print(f"wrote {', '.join(str(out / f) for f in (*files, 'summary.json'))} in {summary['wall_time_s']:.2f} s")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("simulate", help="run the paper's evaluation offline (baselines and closed loop)")
    p.add_argument("--config", default=None, help="YAML config (default: the embedded paper scenario)")
    p.add_argument("--out", default="out/simulate", help="output directory")
    p.add_argument("--threshold-dbm", type=float, default=None, help="run only this threshold")
    p.add_argument("--algorithms", default=None, help="comma-separated algorithms to compare (default: experiment.algorithms)")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.add_argument("--note", default=None, metavar="TEXT", help="a note on this run, kept in run.json")
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes for the scans (default: one per free CPU for large runs; 1 = in process)")
    p.set_defaults(func=cmd_simulate)
