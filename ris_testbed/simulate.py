"""``ris-testbed simulate``: the paper's evaluation, offline.

Baselines with full position knowledge (``off``, ``all_on``, ``mc``, ``optimum``) and, for every
feedback algorithm and threshold, a full stop-and-go scan with the closed loop run in process
through the same controller and UE cores the daemons use, the emulated RIS channel and the
emulated sounder. Each threshold's scan starts from its own seeded state, exactly as a fresh set of
daemons does, so ``ue-agent`` with a lossless link reproduces these rows.
"""

from __future__ import annotations

import argparse
import math
import time
from collections import deque
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from channel_emulator.channel import EmulatedChannel
from channel_emulator.sounder import EmulatedSounder
from ris_controller import core as ctl
from ris_controller.algorithms import available_algorithms
from ris_controller.core import build_controller
from ris_core.config import dump_config, load_config, source_of
from ris_core.errors import ConfigError
from ris_core.optimum import optimum_states
from ris_core.results import RESULT_COLUMNS, TRACE_COLUMNS, CsvAppender, write_atomic, write_json_atomic
from ris_core.scan import scan_positions
from ris_core.signal_model import SignalModel, layout_from_config, lin_to_db
from ue_agent import core as ue

BASELINES = ("off", "all_on", "mc", "optimum")

__all__ = ["run_simulation", "baseline_powers", "run_closed_loop", "summarise", "register", "algorithms_of"]


# --- baselines -----------------------------------------------------------------------------------


def baseline_powers(model: SignalModel, phasors: np.ndarray, cfg: Mapping) -> dict[str, np.ndarray]:
    """Model power (dBm) per position of each full-knowledge baseline."""
    p = len(phasors)
    out = {}
    h_off = phasors @ model.off_coefficients()
    out["off"] = lin_to_db(model.signal_mw_from_h(h_off) + model.noise_mw)
    out["all_on"] = model.power_dbm(phasors=phasors, states=np.zeros((1, model.m), dtype=np.int64))[:, 0]
    # mc: the paper's Monte Carlo benchmark, fresh random configurations at every position
    exp = cfg["experiment"]
    k = exp["mc_iterations"]
    gamma = model.state_coefficients()  # (M, K)
    rng = np.random.default_rng([exp["seed"], 0x3C])
    best = np.full(p, -np.inf)
    chunk = max(1, 2_000_000 // (k * model.m))  # bound memory: positions per batch
    for lo in range(0, p, chunk):
        hi = min(p, lo + chunk)
        s = rng.integers(0, gamma.shape[1], size=(hi - lo, k, model.m))
        h = np.einsum("nm,nkm->nk", phasors[lo:hi], gamma[np.arange(model.m), s])
        best[lo:hi] = np.max(np.abs(h), axis=1)
    out["mc"] = lin_to_db(model.bs_power_mw * best**2 + model.noise_mw)
    if gamma.shape[1] == 2:
        _, h_opt = optimum_states(phasors, gamma)
        out["optimum"] = lin_to_db(model.signal_mw_from_h(h_opt) + model.noise_mw)
    return out


# --- the closed loop in process --------------------------------------------------------------------


def run_closed_loop(
    controller: ctl.ControllerCore,
    ue_core: ue.UeCore,
    channel: EmulatedChannel,
    sounder: EmulatedSounder,
    phasors: np.ndarray,
    *,
    on_trial: Callable[[ue.RecordTrial], None],
    on_position: Callable[[ue.RecordPosition], None],
) -> None:
    """Drive the two cores against the emulated RIS and sounder until the scan completes.

    Every message that would cross the network is one event here, in the same order as in the
    daemons: the controller's actions are carried out before the UE hears of them.
    """
    for act in controller.start():
        channel.apply(act.states)
    todo = deque(ue_core.start())

    def controller_event(event) -> None:
        for act in controller.handle(event):
            if isinstance(act, ctl.ApplyConfiguration):
                channel.apply(act.states)
            elif isinstance(act, ctl.TrialReady):
                todo.extend(ue_core.handle(ue.TrialReady(act.adaptation, act.trial, act.label)))
            elif isinstance(act, ctl.AdaptationFinished):
                todo.extend(ue_core.handle(ue.Finished(act.adaptation, act.trials, int(act.reason))))

    while todo:
        act = todo.popleft()
        if isinstance(act, ue.Measure):
            readings = sounder.readings_dbm(channel.signal_mw, act.position_index, act.measurement_index, act.n)
            event = ue.Readings(act.position_index, act.measurement_index, tuple(readings), channel.power_dbm)
            todo.extend(ue_core.handle(event))
        elif isinstance(act, ue.SendFeedback):
            controller_event(ctl.Feedback(act.adaptation_id, act.trial, act.worse, act.above_threshold))
        elif isinstance(act, ue.SendTrigger):
            controller_event(ctl.Trigger(act.adaptation_id))
        elif isinstance(act, ue.RecordTrial):
            on_trial(act)
        elif isinstance(act, ue.MoveTo):
            channel.move(act.position_m, phasors[act.position_index])
            todo.extend(ue_core.handle(ue.Arrived(act.position_index)))
        elif isinstance(act, ue.RecordPosition):
            on_position(act)
        elif isinstance(act, ue.ScanComplete):
            return
        else:  # pragma: no cover - a new action type without a handler is a programming error
            raise TypeError(f"unhandled UE action {act!r}")


def make_sounder(cfg: Mapping, model: SignalModel) -> EmulatedSounder:
    return EmulatedSounder(model.noise_mw, cfg["sounder"]["samples"], cfg["sounder"]["seed"])


def trace_row(strategy: str, threshold: float, pos, rec: ue.RecordTrial) -> list:
    return [strategy, threshold, rec.position_index, *pos, rec.trial, rec.label, rec.worse,
            rec.measured_dbm, rec.reference_dbm, rec.kept, rec.truth_dbm]


def result_row(strategy: str, threshold: float | None, rec: ue.RecordPosition) -> list:
    return [*rec.position_m, strategy, threshold, rec.truth_dbm, rec.measured_dbm, rec.trials]


# --- summary -------------------------------------------------------------------------------------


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


def summarise(
    positions: np.ndarray,
    baselines: Mapping[str, np.ndarray],
    runs: Mapping[tuple[str, float], Mapping[str, np.ndarray]],
    *,
    row_x_m: float = 0.92,
) -> dict:
    """Summary statistics. ``runs[(algorithm, threshold)]`` has arrays ``power_dbm``,
    ``measured_dbm`` and ``trials`` in scan order."""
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
        p = r["power_dbm"]
        entry = {"threshold_dbm": thr, **_stats(p)}
        entry["below_threshold_share"] = round(float(np.mean(p < thr)), 4)
        entry["below_threshold_share_measured"] = round(float(np.mean(r["measured_dbm"] < thr)), 4)
        trials = r["trials"]
        entry["trials_per_position"] = round(float(np.mean(trials)), 3)
        entry["triggered_share"] = round(float(np.mean(trials > 0)), 4)
        if opt is not None:
            gap = opt - p
            entry["median_gap_to_optimum_db"] = round(float(np.median(gap)), 3)
            # right after an adaptation: what the algorithm found, apart from how far the UE then
            # walks on a configuration that is still above the threshold
            adapted = trials > 0
            entry["median_gap_adapted_db"] = round(float(np.median(gap[adapted])), 3) if adapted.any() else None
            entry["max_excess_over_optimum_db"] = round(float(np.max(-gap)), 6)
        if off is not None:
            gain = p - off
            entry["median_gain_over_off_db"] = round(float(np.median(gain)), 3)
            entry["max_gain_over_off_db"] = round(float(np.max(gain)), 3)
            if on_row.any():
                entry["max_gain_over_off_row_db"] = round(float(np.max(gain[on_row])), 3)
        summary["algorithms"].setdefault(alg, {})[f"{thr:g}"] = entry
    summary["row_x_m"] = row_x
    return summary


def format_summary(summary: Mapping) -> str:
    lines = []
    head = (f"{'strategy':<22}{'P_TS':>7}{'median':>9}{'p10':>9}{'p90':>9}{'gap opt':>9}{'below':>8}{'trials':>8}"
            f"{'gain off':>10}{'row gain':>10}{'gap adapt':>11}")
    lines.append(head)
    lines.append("-" * len(head))

    def num(v, w, f="{:.2f}"):
        return f"{'' if v is None else f.format(v):>{w}}"

    for name, e in summary["baselines"].items():
        lines.append(
            f"{name:<22}{'':>7}{num(e['median_dbm'], 9)}{num(e['p10_dbm'], 9)}{num(e['p90_dbm'], 9)}"
            f"{num(e.get('median_gap_to_optimum_db'), 9)}"
        )
    for alg, per in summary["algorithms"].items():
        for thr, e in per.items():
            lines.append(
                f"{alg:<22}{thr:>7}{num(e['median_dbm'], 9)}{num(e['p10_dbm'], 9)}{num(e['p90_dbm'], 9)}"
                f"{num(e.get('median_gap_to_optimum_db'), 9)}{num(100 * e['below_threshold_share'], 7, '{:.1f}')}%"
                f"{num(e['trials_per_position'], 8, '{:.1f}')}{num(e.get('median_gain_over_off_db'), 10)}"
                f"{num(e.get('max_gain_over_off_row_db'), 10)}{num(e.get('median_gap_adapted_db'), 11)}"
            )
    lines.append(
        "powers in dBm (model, noise-free); gap opt = median dB below the exact optimum; below = share of "
        "positions under P_TS after adaptation; gain off = median gain over RIS off; row gain = max gain over "
        f"off along x = {summary.get('row_x_m', math.nan) * 100:.0f} cm; gap adapt = median gap at the positions "
        "that adapted, right after the adaptation"
    )
    return "\n".join(lines)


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


def run_simulation(cfg: dict, out_dir: Path, *, plots: bool = True, log=print) -> dict:
    t0 = time.perf_counter()
    algorithms = algorithms_of(cfg)  # a typo fails before any work
    out_dir.mkdir(parents=True, exist_ok=True)
    layout = layout_from_config(cfg)
    model = SignalModel.from_config(cfg, layout=layout)
    positions = scan_positions(cfg)
    phasors = model.element_phasors(positions)
    baselines = baseline_powers(model, phasors, cfg)
    write_atomic(out_dir / "config.yaml", dump_config(cfg))
    runs: dict[tuple[str, float], dict[str, np.ndarray]] = {}
    sounder = make_sounder(cfg, model)
    with CsvAppender(out_dir / "results.csv", RESULT_COLUMNS) as results, CsvAppender(
        out_dir / "trace.csv", TRACE_COLUMNS
    ) as trace:
        results.append(
            [[*positions[i], name, None, float(p[i]), None, None] for name, p in baselines.items() for i in range(len(positions))]
        )
        for alg in algorithms:
            for thr in cfg["experiment"]["thresholds_dbm"]:
                trace_rows: list = []
                result_rows: list = []
                arrays = {k: np.full(len(positions), np.nan) for k in ("power_dbm", "measured_dbm", "trials")}

                def on_trial(rec, alg=alg, thr=thr, rows=trace_rows):
                    rows.append(trace_row(alg, thr, positions[rec.position_index], rec))

                def on_position(rec, alg=alg, thr=thr, rows=result_rows, arrays=arrays):
                    rows.append(result_row(alg, thr, rec))
                    arrays["power_dbm"][rec.position_index] = rec.truth_dbm
                    arrays["measured_dbm"][rec.position_index] = rec.measured_dbm
                    arrays["trials"][rec.position_index] = rec.trials

                controller = build_controller(cfg, layout, algorithm=alg)
                ue_core = ue.UeCore(positions, thr, cfg["scan"]["repeats"])
                run_closed_loop(
                    controller, ue_core, EmulatedChannel(model), sounder, phasors,
                    on_trial=on_trial, on_position=on_position,
                )
                results.append(result_rows)
                trace.append(trace_rows)
                runs[(alg, float(thr))] = arrays
    summary = summarise(positions, baselines, runs)
    summary["wall_time_s"] = round(time.perf_counter() - t0, 3)
    summary["config"] = source_of(cfg)
    write_json_atomic(out_dir / "summary.json", summary)
    if plots:
        try:
            from .plots import plot_results
        except ImportError:  # figures are optional for headless minimal installs
            pass
        else:
            plot_results(out_dir)
    return summary


def cmd_simulate(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    if args.threshold_dbm is not None:
        cfg["experiment"]["thresholds_dbm"] = [args.threshold_dbm]
    if args.algorithms:
        cfg["experiment"]["algorithms"] = [a.strip() for a in args.algorithms.split(",") if a.strip()]
    out = Path(args.out)
    summary = run_simulation(cfg, out, plots=not args.no_plots)
    print(format_summary(summary))
    print(f"wrote {out / 'results.csv'}, {out / 'trace.csv'}, {out / 'summary.json'} in {summary['wall_time_s']:.2f} s")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("simulate", help="run the paper's evaluation offline (baselines and closed loop)")
    p.add_argument("--config", default=None, help="YAML config (default: the embedded paper scenario)")
    p.add_argument("--out", default="out/simulate", help="output directory")
    p.add_argument("--threshold-dbm", type=float, default=None, help="run only this threshold")
    p.add_argument("--algorithms", default=None, help="comma-separated algorithms to compare (default: experiment.algorithms)")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.set_defaults(func=cmd_simulate)
