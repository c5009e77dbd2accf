"""``ris-testbed demo``: the three daemons as separate processes on 127.0.0.1, one full scan.

Starts channel-emulator, ris-controller and ue-agent on free loopback ports, runs the scan for one
threshold, stops the daemons, then adds the full-knowledge baselines (computed here from the same
model), prints the summary table and writes the figures. This is what ``make demo`` runs.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from ris_core.config import load_config
from ris_core.results import RESULT_COLUMNS, CsvAppender, read_rows, write_json_atomic
from ris_core.scan import scan_positions
from ris_core.signal_model import SignalModel, layout_from_config

from .procs import DaemonSet, run_config
from .simulate import baseline_powers, format_summary, summarise

__all__ = ["run_demo", "register"]


def run_demo(cfg: dict, out: Path, threshold_dbm: float | None = None, *, plots: bool = True,
             timeout_s: float = 3600.0, echo=print) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    threshold = cfg["experiment"]["thresholds_dbm"][0] if threshold_dbm is None else float(threshold_dbm)
    strategy = cfg["controller"]["algorithm"]
    config_path = run_config(cfg, out / "run-config.yaml")
    t0 = time.perf_counter()
    with DaemonSet(config_path, out / "logs") as daemons:
        daemons.start("emulator")
        daemons.start("controller")
        echo(f"daemons up: channel-emulator, ris-controller (logs in {out / 'logs'}); scanning at P_TS = {threshold:g} dBm")
        t_scan = time.perf_counter()
        daemons.start("ue_agent", "--threshold-dbm", str(threshold), "--out", str(out), "--fresh")
        code = daemons.wait("ue_agent", timeout_s)
        scan_s = time.perf_counter() - t_scan
        if code != 0:
            raise RuntimeError(f"ue-agent exited with status {code}: {daemons.tail('ue_agent')}")
        codes = daemons.stop()
    bad = {k: v for k, v in codes.items() if v not in (0, None)}
    if bad:
        raise RuntimeError(f"daemons did not stop cleanly: {bad}")
    # baselines with full position knowledge, appended beside the ue-agent's rows
    layout = layout_from_config(cfg)
    model = SignalModel.from_config(cfg, layout=layout)
    positions = scan_positions(cfg)
    baselines = baseline_powers(model, model.element_phasors(positions), cfg)
    with CsvAppender(out / "results.csv", RESULT_COLUMNS, append=True) as results:
        results.append([[*positions[i], name, None, float(p[i]), None, None]
                        for name, p in baselines.items() for i in range(len(positions))])
    rows = [r for r in read_rows(out / "results.csv") if r["strategy"] == strategy]
    index = {tuple(np.round(p, 9)): i for i, p in enumerate(positions)}
    arrays = {k: np.full(len(positions), np.nan) for k in ("power_dbm", "measured_dbm", "trials")}
    for r in rows:
        i = index[(round(float(r["x_m"]), 9), round(float(r["y_m"]), 9), round(float(r["z_m"]), 9))]
        for k in arrays:
            arrays[k][i] = float(r[k]) if r[k] != "" else np.nan
    summary = summarise(positions, baselines, {(strategy, threshold): arrays})
    trials = int(np.nansum(arrays["trials"]))
    summary["wall_time_s"] = round(time.perf_counter() - t0, 3)
    summary["scan_time_s"] = round(scan_s, 3)
    summary["trials"] = trials
    summary["trials_per_second"] = round(trials / scan_s, 1) if scan_s > 0 else None
    summary["mode"] = "demo (three daemons over UDP on 127.0.0.1)"
    write_json_atomic(out / "summary.json", summary)
    if plots:
        from .plots import plot_results

        plot_results(out)
    return summary


def cmd_demo(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    out = Path(args.out)
    summary = run_demo(cfg, out, args.threshold_dbm, plots=not args.no_plots)
    print(format_summary(summary))
    print(
        f"demo: {summary['positions']} positions, {summary['trials']} trials in {summary['scan_time_s']:.1f} s "
        f"({summary['trials_per_second']} trials/s); wall time {summary['wall_time_s']:.1f} s; "
        f"results, trace, summary and figures in {out}"
    )
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("demo", help="run the three daemons on 127.0.0.1 for one full scan")
    p.add_argument("--config", default="deploy/testbed.yaml" if Path("deploy/testbed.yaml").exists() else None,
                   help="YAML config (default: deploy/testbed.yaml, else the embedded defaults)")
    p.add_argument("--out", default="out/demo", help="output directory")
    p.add_argument("--threshold-dbm", type=float, default=None, help="P_TS (default: first of experiment.thresholds_dbm)")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.set_defaults(func=cmd_demo)
