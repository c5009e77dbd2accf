"""Runs a lab can trust (issue 16), with the real daemon processes on 127.0.0.1.

A run directory is a record (another run is refused, a second owner is refused), result files
survive a full disk (a small tmpfs; skipped with the reason where it cannot be mounted), and the
demo resumes what Ctrl-C interrupted. The unit-level half is tests/test_rundir.py.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import uuid
from pathlib import Path

import pytest
import yaml

from ris_core.records.results import RESULT_COLUMNS, TRACE_COLUMNS, read_records

from test_reliability_support import (
    DaemonSet, count_results, fast_config, interrupt, pause, reference_rows, rows, run_config, start_three, wait_for,
    wait_positions,
)

UE = [sys.executable, "-m", "ue_agent.daemon"]
CLI = [sys.executable, "-m", "ris_testbed.cli"]


def _ue(config_path, out, threshold, *extra, timeout=60):
    return subprocess.run([*UE, "--config", str(config_path), "--log-format", "json", "--threshold-dbm",
                           str(threshold), "--out", str(out), *extra],
                          capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)


class _Done:
    """What a command run in this process left: its exit status and stderr (as ``subprocess.run``'s)."""

    def __init__(self, returncode: int, stderr: str) -> None:
        self.returncode, self.stderr = returncode, stderr


def _in_process(main, argv, capsys) -> _Done:
    """``main(argv)`` here instead of in a child: the exit status (argparse's SystemExit too) and
    stderr. For the refusals, which end before any socket or signal matters; a traceback here
    fails the test as surely as one on a child's stderr."""
    capsys.readouterr()
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 2
    return _Done(code, capsys.readouterr().err)


def _ue_here(capsys, config_path, out, threshold, *extra) -> _Done:
    from ue_agent.daemon import main as ue_main

    return _in_process(ue_main, ["--config", str(config_path), "--log-format", "json", "--threshold-dbm",
                                 str(threshold), "--out", str(out), *extra], capsys)


def _demo_here(capsys, config, out, *extra) -> _Done:
    from ris_testbed.cli import main as cli_main

    return _in_process(cli_main, ["demo", "--config", str(config), "--out", str(out), "--no-plots", *extra], capsys)


def _error_lines(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ": error: " in ln and not ln.startswith("{")]


def _one_line(run, code: int) -> str:
    err = run.stderr
    assert run.returncode == code, (run.returncode, err[-800:])
    assert "Traceback" not in err, err[-800:]
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("{")]
    assert len(lines) == 1, lines
    return lines[0]


def _slow(points=(3, 4), **sections) -> dict:
    """A scan slow enough (2 ms per reading) to act on it while it runs."""
    return fast_config(points=points, max_trials=12, emulator={"measurement_time_s": 0.002}, **sections)


# --- 1. a run directory is a record ---------------------------------------------------------------

def test_a_run_at_minus_65_into_an_interrupted_minus_60_run_leaves_every_row(tmp_path, capsys):
    cfg = _slow()
    path = run_config(cfg, tmp_path / "run.yaml")
    out = tmp_path / "run2"
    with DaemonSet(path, tmp_path / "logs") as d:
        start_three(d, out, -60.0)
        wait_positions(out, 2)
        d.procs["ue_agent"].send_signal(signal.SIGTERM)
        assert d.wait("ue_agent", 30) == 0
        before = {n: (out / n).read_bytes() for n in ("results.csv", "trace.csv")}
        assert json.loads((out / "run.json").read_text())["status"] == "interrupted"
        refused = _ue_here(capsys, path, out, -65.0)
        line = _one_line(refused, 2)
        assert "threshold_dbm -60.0 -> -65.0" in line and "--fresh" in line and str(out) in line
        assert {n: (out / n).read_bytes() for n in before} == before  # every -60 dBm row intact
        # --fresh moves the -60 dBm run aside, whole, and starts the -65 dBm one (against the same
        # emulator and controller: a new run, as after any agent's restart)
        d.start("ue_agent", "--threshold-dbm", "-65.0", "--out", str(out), "--fresh")
        assert d.wait("ue_agent", 120) == 0, d.tail("ue_agent")
    aside = [p for p in tmp_path.iterdir() if p.name.startswith("run2.")]
    assert len(aside) == 1 and (aside[0] / "results.csv").read_bytes() == before["results.csv"]
    assert {r["threshold_dbm"] for r in rows(out / "results.csv")} == {"-65.000000"}
    assert json.loads((out / "run.json").read_text())["status"] == "complete"


def test_a_second_agent_exits_2_and_the_first_records_one_trace_row_per_trial(tmp_path):
    # The race cannot be lost: the emulator is held (SIGSTOP) from before the first agent starts,
    # so the first cannot measure, let alone finish, until the second has tried; the first is
    # held too while the second runs. Nobody's patience runs out meanwhile (600 s timeouts).
    cfg = _slow(points=(3, 4), controller={"ue_timeout_s": 600.0}, network={"peer_timeout_s": 600.0})
    path = run_config(cfg, tmp_path / "run.yaml")
    out = tmp_path / "out"
    with DaemonSet(path, tmp_path / "logs") as d:
        d.start("emulator")
        with pause(d, "emulator"):
            d.start("controller")
            first = d.start("ue_agent", "--threshold-dbm", "-50.0", "--out", str(out))
            # the first owns the run directory: its pid in .lock, written with run.json
            wait_for(lambda: (out / "run.json").exists() and (out / ".lock").read_text().strip() == str(first.pid),
                     60, "the first agent to claim the run directory")
            with pause(d, "ue_agent"):
                second = _ue(path, out, -50.0)
                assert first.poll() is None and count_results(out) == 0  # the first is still scanning
        assert d.wait("ue_agent", 120) == 0, d.tail("ue_agent")
    line = _one_line(second, 2)
    assert "another process" in line and f"(pid {first.pid})" in line and str(out) in line
    results = rows(out / "results.csv")
    trace = rows(out / "trace.csv")
    assert len(results) == 12
    assert len(trace) == sum(int(r["trials"]) for r in results)


def test_a_corrupted_results_line_is_one_error_and_nothing_is_rewritten(tmp_path, capsys):
    cfg = fast_config(network={"require_auth": False, "key_file": None})
    path = run_config(cfg, tmp_path / "run.yaml")
    out = tmp_path / "out"
    with DaemonSet(path, tmp_path / "logs") as d:
        start_three(d, out, -50.0)
        assert d.wait("ue_agent", 60) == 0
    data = (out / "results.csv").read_bytes()
    lines = data.splitlines(keepends=True)
    bad = lines[0] + lines[1] + b"0.3,0.0,0.0,algorithm1,-50.000000,oops,-1,3\n" + b"".join(lines[2:])
    (out / "results.csv").write_bytes(bad)
    line = _one_line(_ue_here(capsys, path, out, -50.0), 2)
    assert f"{out / 'results.csv'}: line 3: power_dbm is not a number" in line
    assert (out / "results.csv").read_bytes() == bad


# --- 2. files that survive faults -----------------------------------------------------------------

@contextlib.contextmanager
def small_tmpfs(tmp_path: Path, size: str):
    where = tmp_path / f"tmpfs-{uuid.uuid4().hex[:6]}"
    where.mkdir()
    if shutil.which("mount") is None or os.geteuid() != 0:
        pytest.skip("a full disk needs a small tmpfs: not root or no mount(8) here")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True)


def test_a_full_disk_is_one_line_exit_74_and_results_keep_every_row(tmp_path):
    cfg = fast_config(points=(4, 6), max_trials=40)
    path = run_config(cfg, tmp_path / "run.yaml")
    with small_tmpfs(tmp_path, "48k") as disk:
        out = disk / "out"
        with DaemonSet(path, tmp_path / "logs") as d:
            start_three(d, out, -50.0)
            code = d.wait("ue_agent", 120)
            log = (tmp_path / "logs" / "ue_agent.log").read_text()
        assert code == 74, log[-800:]
        errors = _error_lines(log)
        assert len(errors) == 1 and "No space left on device" in errors[0] and str(out) in errors[0], errors
        assert "Traceback" not in log
        for name, columns in (("results.csv", RESULT_COLUMNS), ("trace.csv", TRACE_COLUMNS)):
            data = (out / name).read_bytes()
            assert data.endswith(b"\n")  # no torn line
            read_records(out / name, columns)  # every line parses
        got = rows(out / "results.csv")
        ref, _ = reference_rows(path, tmp_path / "ref")
    assert 0 < len(got) < len(ref)
    assert got == ref[: len(got)]  # every row written before the disk filled, as measured


def test_a_full_disk_under_the_controller_state_file_is_one_line_and_exit_74(tmp_path):
    with small_tmpfs(tmp_path, "16k") as disk:
        with contextlib.suppress(OSError), open(disk / "filler", "wb") as f:
            while True:
                f.write(b"\0" * 4096)
                f.flush()
        cfg = fast_config(controller={"state_file": str(disk / "controller.json")})
        path = run_config(cfg, tmp_path / "run.yaml")
        with DaemonSet(path, tmp_path / "logs") as d:
            start_three(d, tmp_path / "out", -50.0)
            wait_for(lambda: d.procs["controller"].poll() is not None, 60, "the controller to stop")
            code = d.procs["controller"].returncode
        log = (tmp_path / "logs" / "controller.log").read_text()
    assert code == 74, log[-800:]
    errors = _error_lines(log)
    assert len(errors) == 1 and "controller.json" in errors[0] and "No space left" in errors[0], errors
    assert "Traceback" not in log


# --- 5. the demo: Ctrl-C, resume, a new run after a complete one; keys; one-line errors -------------

def _demo_config(tmp_path: Path, name: str, **emulator) -> Path:
    cfg = fast_config(points=(3, 4), max_trials=12, emulator=emulator)
    doc = {k: v for k, v in cfg.items() if not k.startswith("_")}
    p = tmp_path / name
    p.write_text(yaml.safe_dump(doc))
    return p


def test_ctrl_c_on_demo_says_where_it_stopped_and_the_next_demo_resumes_then_starts_anew(tmp_path, capsys):
    slow = _demo_config(tmp_path, "slow.yaml", measurement_time_s=0.004)
    fast = _demo_config(tmp_path, "fast.yaml")  # the emulator's timing is not part of the run
    out = tmp_path / "demo"
    demo = subprocess.Popen([*CLI, "demo", "--config", str(slow), "--out", str(out), "--no-plots"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL)
    try:
        wait_positions(out, 2, timeout_s=120)
    finally:
        stdout, stderr = interrupt(demo, 60)
    assert demo.returncode == 130, stderr[-800:]
    assert "Traceback" not in stderr
    said = [ln for ln in stderr.splitlines() if "interrupted after" in ln]
    assert len(said) == 1 and "of 12 positions" in said[0] and "again to resume" in said[0], stderr[-800:]
    # no key was configured: the demo made one, private to its owner, in the run directory
    assert (out / "testbed.key").stat().st_mode & 0o777 == 0o600
    recorded = (out / "results.csv").read_bytes()
    n = recorded.count(b"\n") - 1
    assert 2 <= n < 12
    # The demos after the interrupt run in this process (the daemons are its children either way):
    # the Ctrl-C above is what needs a demo process of its own.
    # another threshold into the interrupted run: the ue-agent's one line, the user's file named nowhere wrong
    other = _demo_here(capsys, fast, out, "--threshold-dbm", "-40")
    line = _one_line(other, 2)
    assert "threshold_dbm -50.0 -> -40.0" in line and "--fresh" in line and "run-config.yaml" not in line
    assert (out / "results.csv").read_bytes() == recorded
    # the same run resumes where it stopped
    resumed = _demo_here(capsys, fast, out)
    assert resumed.returncode == 0, resumed.stderr[-800:]
    assert (out / "results.csv").read_bytes().startswith(recorded)
    ours = [r for r in rows(out / "results.csv") if r["threshold_dbm"]]
    assert len(ours) == 12
    assert "resuming" in (out / "logs" / "ue_agent.log").read_text()
    complete = (out / "results.csv").read_bytes()
    # after a complete demo the next one is a new run; the complete one is moved aside, whole
    again = _demo_here(capsys, fast, out)
    assert again.returncode == 0, again.stderr[-800:]
    aside = [p for p in tmp_path.iterdir() if p.name.startswith("demo.")]
    assert len(aside) == 1 and (aside[0] / "results.csv").read_bytes() == complete
    assert json.loads((out / "run.json").read_text())["status"] == "complete"


def test_demo_reports_a_config_error_as_one_line_naming_the_users_file(tmp_path, capsys):
    cfg = yaml.safe_load(_demo_config(tmp_path, "c.yaml").read_text())
    cfg["scenario"]["ris"]["layout"] = "hexagonal127"
    bad = tmp_path / "mine.yaml"
    bad.write_text(yaml.safe_dump(cfg))
    line = _one_line(_demo_here(capsys, bad, tmp_path / "d"), 2)
    assert str(bad) in line and "scenario.ris.layout" in line and "run-config" not in line


@pytest.mark.parametrize("value", ["nan", "inf", "1e400", "-400"])
def test_non_finite_or_absurd_thresholds_are_one_line_and_exit_2(tmp_path, value, capsys):
    cfg = fast_config(network={"require_auth": False, "key_file": None})
    path = run_config(cfg, tmp_path / "run.yaml")
    line = _one_line(_ue_here(capsys, path, tmp_path / "out", value), 2)
    assert "--threshold-dbm" in line
    assert not (tmp_path / "out").exists()  # nothing touched
    line = _one_line(_demo_here(capsys, path, tmp_path / "d", "--threshold-dbm", value), 2)
    assert "--threshold-dbm" in line


def test_a_full_disk_under_the_figures_is_one_line_and_exit_74(tmp_path, capsys):
    from ris_testbed.cli import main as cli_main
    from ris_testbed.simulate import run_simulation

    cfg = fast_config(points=(3, 4))
    cfg["experiment"]["algorithms"] = ["algorithm1"]
    run_simulation(cfg, tmp_path / "sim", plots=False, log=lambda *a, **k: None)
    with small_tmpfs(tmp_path, "256k") as disk:
        for name in ("results.csv", "trace.csv"):
            shutil.copy(tmp_path / "sim" / name, disk / name)
        kept = (disk / "results.csv").read_bytes()
        with contextlib.suppress(OSError), open(disk / "filler", "wb") as f:
            while True:
                f.write(b"\0" * 4096)
                f.flush()
        code = cli_main(["plot", str(disk)])
        err = capsys.readouterr().err
        assert (disk / "results.csv").read_bytes() == kept
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 74 and len(lines) == 1 and "No space left on device" in lines[0] and str(disk) in lines[0], err
