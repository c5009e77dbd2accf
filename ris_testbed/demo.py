"""``ris-testbed demo``: the three daemons as separate processes on 127.0.0.1, one full scan.

Starts channel-emulator, ris-controller and ue-agent on free loopback ports, runs the scan for one
threshold, stops the daemons, then adds the full-knowledge baselines (computed here from the same
model), prints the summary table and writes the figures. This is what ``make demo`` runs (at -60 dBm).
It prints how to open the live view (``ris-testbed watch --config <out>/run-config.yaml``): the
run config names a monitor (the user's ``network.monitor``, else 127.0.0.1:47814).
While the scan runs it shows the ue-agent's progress from its results.csv: a line on a terminal,
a ``progress`` log event every 10 s otherwise; the summary table is the last thing printed.

``--out`` is a run directory (ris_core/records/rundir.py): an interrupted demo there is resumed by the next
one (Ctrl-C says where it stopped); a complete one is moved aside to ``<out>.<start time>`` so the
next demo starts a new run, and ``make demo`` twice always works. Where the config requires
authentication (the default) and its key file does not exist, the demo creates ``<out>/testbed.key``
(mode 0600). A daemon's configuration error is reported as its one line naming the user's file.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import csv
import functools
import json
import subprocess
import time
from pathlib import Path

import numpy as np

from ris_core.config import THRESHOLD_DBM, load_config, option_type, source_of
from ris_controller.algorithms.codebook import codebook_array_needs
from ris_core.shell.daemon import check_shared_config
from ris_core.errors import RisTestbedError
from ris_core.log import get_logger
from ris_core.shell.progress import ProgressReporter, is_interactive
from ris_core.records.results import EX_IOERR, RESULT_COLUMNS, CsvAppender, read_rows, write_json_atomic
from ris_core.records.rundir import RunDir, Status, read_status
from ris_core.model.scan import scan_positions
from ris_core.model.mobility import is_continuous
from ris_core.records.summary import format_summary, run_arrays, summarise
from ris_core.model.signal_model import SignalModel, layout_from_config

from .procs import DaemonSet, ensure_key, run_config
from .sim_run import draw_figures
from .simulate import baseline_powers

__all__ = ["run_demo", "register", "DemoInterrupted", "ChildFailed"]

log = get_logger("ris-testbed demo")
DEMO_MONITOR_PORT = 47814  # network.monitor of the demo's run config where the user's config sets none


class ChildFailed(RisTestbedError):
    """A daemon of the demo failed; ``exit_status`` is what ``ris-testbed`` exits with (2 for a
    configuration or run-directory error, 74 for a file that could not be written, else 1)."""

    def __init__(self, message: str, exit_status: int = 1) -> None:
        super().__init__(message)
        self.exit_status = exit_status


class DemoInterrupted(RisTestbedError):
    exit_status = 130


def _child_error(daemons: DaemonSet, name: str, code: int | None, cfg: dict, config_path: Path) -> ChildFailed:
    """The child's own one-line error, naming the user's config file instead of the generated
    run-config.yaml, with the exit status that kind of error has."""
    line = ""
    try:
        text = (daemons.log_dir / f"{name}.log").read_text(errors="replace")
        errors = [ln for ln in text.splitlines() if ": error: " in ln and not ln.startswith("{")]
        line = errors[-1].split(": error: ", 1)[1] if errors else ""
    except OSError:
        pass
    line = line.replace(str(config_path), source_of(cfg))
    if code == 2 and line:
        return ChildFailed(line, 2)
    if code == EX_IOERR and line:
        return ChildFailed(line, EX_IOERR)
    return ChildFailed(f"{name.replace('_', '-')} exited with status {code}: {line or daemons.tail(name)}")


def _prepare(cfg: dict, out: Path, fresh: bool, echo) -> None:
    """Decide what ``out`` holds before the daemons start: an interrupted run of the same
    configuration is resumed by the ue-agent; a complete run (or one written before run.json
    existed, which the demo always started afresh) is moved aside; ``fresh`` moves any run aside."""
    manifest = read_status(out)
    with RunDir(out) as rd:
        legacy = manifest is None and rd.holds_run()
        if rd.holds_run() and (fresh or legacy or (manifest or {}).get("status") == Status.COMPLETE):
            moved = rd.move_aside()
            echo(f"demo: the previous run in {out} was moved to {moved}")


class _RecordedSoFar:
    """What the ue-agent has recorded, read from the new whole lines of its results.csv (written
    and fsynced in groups of whole positions): positions, trials, adaptations (positions with trials).
    The agent is another process with its log in a file; its records are what it has done."""

    def __init__(self, path: Path, strategy: str) -> None:
        self.path, self.strategy, self._offset, self._header = path, strategy, 0, None
        self.positions = self.trials = self.adaptations = 0
        self.read()

    def read(self) -> tuple[int, int, int]:
        try:
            with open(self.path, "rb") as f:
                f.seek(self._offset)
                data = f.read()
        except OSError:
            return self.positions, self.trials, self.adaptations
        whole = data[: data.rfind(b"\n") + 1]  # a line being written waits for the next look
        self._offset += len(whole)
        lines = whole.decode("utf-8", errors="replace").splitlines()
        if self._header is None and lines:
            self._header, lines = lines[0].split(","), lines[1:]
        if self._header and {"strategy", "trials"} <= set(self._header):
            i, j = self._header.index("trials"), self._header.index("strategy")
            for row in csv.reader(lines):
                if len(row) != len(self._header) or row[j] != self.strategy:
                    continue  # a baseline's row (an interrupted demo's), or not a row at all
                self.positions += 1
                with contextlib.suppress(ValueError):
                    n = int(float(row[i]))
                    self.trials += n
                    self.adaptations += n > 0
        return self.positions, self.trials, self.adaptations


def _wait_showing_progress(daemons: DaemonSet, total: int, recorded: _RecordedSoFar,
                           timeout_s: float, interactive: bool) -> int:
    """Wait for the ue-agent, showing what it has recorded (a line on a terminal, a ``progress``
    event every 10 s otherwise); its exit status."""
    deadline = time.monotonic() + timeout_s
    with ProgressReporter("demo", total, start=recorded.positions, interactive=interactive, log=log) as progress:
        start_trials, start_adaptations = recorded.trials, recorded.adaptations
        while True:
            try:
                return daemons.wait("ue_agent", min(0.25, max(0.0, deadline - time.monotonic())))
            except subprocess.TimeoutExpired:
                if time.monotonic() >= deadline:
                    raise
            finally:  # the records up to the agent's exit too
                positions, trials, adaptations = recorded.read()
                progress.update(positions, trials - start_trials, adaptations - start_adaptations)


def run_demo(cfg: dict, out: Path, threshold_dbm: float | None = None, *, plots: bool = True,
             timeout_s: float = 3600.0, echo=print, fresh: bool = False, progress: bool | None = None,
             note: str | None = None) -> dict:
    """``progress``: draw a progress line (default: when stderr is a terminal); otherwise a
    ``progress`` log event every 10 s. ``note``: the ue-agent's ``--note`` (run.json)."""
    threshold = cfg["experiment"]["thresholds_dbm"][0] if threshold_dbm is None else THRESHOLD_DBM.check(
        threshold_dbm, "--threshold-dbm")
    strategy = cfg["controller"]["algorithm"]
    out.mkdir(parents=True, exist_ok=True)
    _prepare(cfg, out, fresh, echo)
    # Every check a daemon runs at start, here, on the user's file: an error names it and its key.
    had_key = bool(cfg["network"]["key_file"] or cfg["network"]["key_env"])
    key = ensure_key(cfg, out)
    checked = copy.deepcopy(cfg)
    checked["network"]["key_file"] = key
    check_shared_config(checked, codebook_array_needs)
    if key and (not had_key or key.startswith(str(out.resolve()))):
        echo(f"demo: authenticating with the key {key} (mode 0600; `ris-testbed keygen` makes one for a testbed)")
    run_cfg = cfg
    if cfg["network"]["monitor"]["host"] is None:
        # The live view: the daemons hold their telemetry until a monitor greets them, so this
        # costs nothing when no `ris-testbed watch` runs, and one started mid-scan catches up.
        run_cfg = copy.deepcopy(cfg)
        run_cfg["network"]["monitor"] = {"host": "127.0.0.1", "port": DEMO_MONITOR_PORT}
    config_path = run_config(run_cfg, out / "run-config.yaml")
    echo(f"demo: live view: run `ris-testbed watch --config {config_path}` in another terminal and open "
         f"http://127.0.0.1:8642/ (one watch follows every demo run in {out})")
    t0 = time.perf_counter()
    with DaemonSet(config_path, out / "logs") as daemons:
        def start(name, *extra):
            try:
                daemons.start(name, *extra)
            except RuntimeError:
                proc = daemons.procs.get(name)
                raise _child_error(daemons, name, proc.poll() if proc else None, cfg, config_path) from None

        start("emulator")
        start("controller")
        echo(f"daemons up: channel-emulator, ris-controller (logs in {out / 'logs'}); scanning at P_TS = {threshold:g} dBm")
        t_scan = time.perf_counter()
        recorded = _RecordedSoFar(out / "results.csv", strategy)  # what a resumed run already holds
        try:
            start("ue_agent", "--threshold-dbm", repr(float(threshold)), "--out", str(out),
                  *((f"--note={note}",) if note is not None else ()))  # one word even if it starts with -
            code = _wait_showing_progress(daemons, len(scan_positions(cfg)), recorded, timeout_s,
                                          is_interactive() if progress is None else progress)
        except KeyboardInterrupt:
            daemons.stop()
            raise DemoInterrupted(_where(out)) from None
        scan_s = time.perf_counter() - t_scan
        if code != 0:
            raise _child_error(daemons, "ue_agent", code, cfg, config_path)
        codes = daemons.stop()
    bad = {k: v for k, v in codes.items() if v not in (0, None)}
    if bad:
        raise ChildFailed(f"daemons did not stop cleanly: {bad}")
    if is_continuous(cfg):
        # a moving UE: the ue-agent's summary of its timeline is the demo's (no positions to
        # add baselines to; `simulate` runs them on the same trajectory)
        summary = json.loads((out / "summary.json").read_text())
        summary["wall_time_s"] = round(time.perf_counter() - t0, 3)
        summary["scan_time_s"] = round(scan_s, 3)
        summary["trials_per_second"] = round(summary["trials"] / scan_s, 1) if scan_s > 0 else None
        summary["mode"] = "demo (three daemons over UDP on 127.0.0.1, continuous)"
        write_json_atomic(out / "summary.json", summary)
        if plots:
            from .plots_mobility import plot_mobility

            draw_figures(plot_mobility, out, "demo")
        return summary
    # baselines with full position knowledge, appended beside the ue-agent's rows
    layout = layout_from_config(cfg)
    model = SignalModel.from_config(cfg, layout=layout)
    positions = scan_positions(cfg)
    baselines = baseline_powers(model, model.element_phasors(positions), cfg)
    with CsvAppender(out / "results.csv", RESULT_COLUMNS, append=True) as results:
        results.append([[*positions[i], name, None, float(p[i]), None, None]
                        for name, p in baselines.items() for i in range(len(positions))])
    arrays = run_arrays(read_rows(out / "results.csv"), positions, strategy, float(threshold))
    summary = summarise(positions, {(strategy, threshold): arrays}, baselines=baselines)
    trials = int(np.nansum(arrays["trials"]))
    summary["wall_time_s"] = round(time.perf_counter() - t0, 3)
    summary["scan_time_s"] = round(scan_s, 3)
    summary["trials"] = trials
    summary["trials_per_second"] = round(trials / scan_s, 1) if scan_s > 0 else None
    summary["mode"] = "demo (three daemons over UDP on 127.0.0.1)"
    write_json_atomic(out / "summary.json", summary)
    if plots:
        from .plots import plot_results

        draw_figures(plot_results, out, "demo")
    return summary


def _where(out: Path) -> str:
    st = read_status(out) or {}
    done, total = st.get("positions_recorded"), st.get("positions_total")
    at = f"after {done} of {total} positions" if done is not None and total else "before the first position"
    return (f"interrupted {at}; {out} keeps every recorded position; run the same command again "
            "to resume (--fresh starts a new run)")


def cmd_demo(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    out = Path(args.out)
    # flushed: in order with the log lines on stderr when both go to one file
    echo = functools.partial(print, flush=True)
    try:
        summary = run_demo(cfg, out, args.threshold_dbm, plots=not args.no_plots, fresh=args.fresh, echo=echo,
                           note=args.note)
    except KeyboardInterrupt:  # between the daemons (the scan itself raises DemoInterrupted)
        raise DemoInterrupted(_where(out)) from None
    echo(format_summary(summary))
    echo(
        f"demo: {summary['positions']} positions, {summary['trials']} trials in {summary['scan_time_s']:.1f} s "
        f"({summary['trials_per_second']} trials/s); wall time {summary['wall_time_s']:.1f} s; "
        f"results, trace, summary and figures in {out}"
    )
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("demo", help="run the three daemons on 127.0.0.1 for one full scan")
    p.add_argument("--config", default="deploy/testbed.yaml" if Path("deploy/testbed.yaml").exists() else None,
                   help="YAML config (default: deploy/testbed.yaml, else the embedded defaults)")
    p.add_argument("--out", default="out/demo",
                   help="run directory: an interrupted run there is resumed, a complete one moved aside")
    p.add_argument("--threshold-dbm", type=option_type(THRESHOLD_DBM, "--threshold-dbm"), default=None,
                   help="P_TS (default: first of experiment.thresholds_dbm)")
    p.add_argument("--fresh", action="store_true", help="move any run in --out aside and start a new one")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.add_argument("--note", default=None, metavar="TEXT", help="a note on this run, kept in run.json")
    p.set_defaults(func=cmd_demo)
