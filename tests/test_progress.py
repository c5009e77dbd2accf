"""Progress of long runs: n/N on a terminal, ``progress`` log events elsewhere, tables last."""

import errno
import fcntl
import json
import os
import re
import select
import struct
import subprocess
import sys
import termios
import time

import pytest

from daemon_harness import rows, small_config
from ris_core.shell.progress import ProgressReporter, rate_and_eta
from ris_testbed.procs import DaemonSet, run_config


def _read_pty(master: int, proc: subprocess.Popen, timeout_s: float) -> str:
    """Everything the child writes to its terminal until it exits (EIO once the slave closes)."""
    chunks = []
    deadline = time.monotonic() + timeout_s
    exited = False
    while time.monotonic() < deadline:
        # once the child has exited, what it wrote last may still be in the terminal's buffer
        # (written after the previous select timed out): read on until the buffer is empty
        ready, _, _ = select.select([master], [], [], 0 if exited else 0.2)
        if ready:
            try:
                data = os.read(master, 65536)
            except OSError as exc:
                if exc.errno == errno.EIO:
                    break
                raise
            if not data:
                break
            chunks.append(data)
        elif exited:
            break
        else:
            exited = proc.poll() is not None
    return b"".join(chunks).decode("utf-8", errors="replace")


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """An emulator and a controller for a 48-position scan, a few hundred trials at -60 dBm,
    shared by the ue-agent tests below: each runs an agent of its own against them, one after the
    other, as a lab runs scan after scan (a new run each, tests/test_run_identity.py)."""
    tmp = tmp_path_factory.mktemp("pair")
    cfg = small_config()
    cfg["scan"].update(points=[6, 8], step_m=0.08)
    path = run_config(cfg, tmp / "run.yaml")
    with DaemonSet(path, tmp / "logs") as d:
        d.start("emulator")
        d.start("controller")
        yield path
        for name in ("emulator", "controller"):
            assert d.procs[name].poll() is None, d.tail(name)  # both served every scan


def test_ue_agent_on_a_terminal_shows_positions_n_of_N_while_it_runs(tmp_path, pair):
    total = 48
    path = pair
    master, slave = os.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 140, 0, 0))
    # the terminal's own size, as a user's shell gives it: GNU readline, imported by pytest,
    # exports COLUMNS=80 (the size of pytest's pipe) into this process's C environment, where
    # os.environ does not show it; inherited, rich obeys it and cuts "48/48 positions" to
    # "48/48 positio…" on a line as long as a fast run's (over 1,000 trials/s) last one
    env = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "LINES")}
    proc = subprocess.Popen([sys.executable, "-m", "ue_agent.daemon", "--config", str(path),
                             "--threshold-dbm", "-60", "--out", str(tmp_path / "out")],
                            stdin=slave, stdout=slave, stderr=slave, close_fds=True, env=env)
    os.close(slave)
    try:
        text = _read_pty(master, proc, 120)
        assert proc.wait(timeout=30) == 0, text[-2000:]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(master)
    shown = [(int(n), int(t)) for n, t in re.findall(r"ue-agent (\d+)/(\d+) positions", text)]
    assert shown and {t for _, t in shown} == {total}
    done = [n for n, _ in shown]
    assert done == sorted(done)  # redrawn as positions are recorded, never backwards
    assert any(0 < n < total for n in done), done  # seen while the scan ran, not only at the ends
    assert done[-1] == total, repr(text[-1500:])
    last = text[text.rfind(f"ue-agent {total}/{total} positions"):]
    res = rows(tmp_path / "out" / "results.csv")
    trials = sum(int(r["trials"]) for r in res)
    adaptations = sum(int(r["trials"]) > 0 for r in res)
    assert trials > 0
    assert f"{trials:,} trials" in last and f"{adaptations:,} adaptations" in last and "trials/s" in last
    assert "ETA" in last and "Traceback" not in text
    assert "scan_complete" in text  # log lines still reach the terminal, below the progress line


def test_ue_agent_not_on_a_terminal_logs_progress_events(tmp_path, pair):
    with DaemonSet(pair, tmp_path / "logs") as d:  # the agent alone: the pair is running
        d.start("ue_agent", "--threshold-dbm", "-60", "--out", str(tmp_path / "out"), "--progress-s", "0.1")
        assert d.wait("ue_agent", 120) == 0
    events = [json.loads(ln) for ln in (tmp_path / "logs" / "ue_agent.log").read_text().splitlines()
              if ln.startswith("{")]
    progress = [e for e in events if e["event"] == "progress"]
    assert len(progress) >= 2
    for e in progress:
        assert {"position", "positions_total", "trials", "adaptations", "trials_per_s", "eta_s"} <= e.keys()
        assert e["positions_total"] == 48 and e["level"] == "info"
    positions = [e["position"] for e in progress]
    assert positions == sorted(positions) and positions[-1] == 48
    res = rows(tmp_path / "out" / "results.csv")
    assert progress[-1]["trials"] == sum(int(r["trials"]) for r in res) > 0
    assert progress[-1]["adaptations"] == sum(int(r["trials"]) > 0 for r in res)
    assert progress[-1]["eta_s"] == 0
    # the last event comes before the scan's closing line
    names = [e["event"] for e in events]
    assert names.index("scan_complete") > max(i for i, n in enumerate(names) if n == "progress")


def test_rate_and_eta_extrapolate_what_this_process_did():
    # resumed at 100 of 1000, 50 more positions and 600 trials in 30 s: 900 positions left at 5/3 per s
    per_s, eta = rate_and_eta(150, 1000, 100, 600, 30.0)
    assert per_s == pytest.approx(20.0) and eta == pytest.approx(850 / (50 / 30))
    assert rate_and_eta(100, 1000, 100, 0, 30.0) == (0.0, None)  # nothing done yet: no ETA
    assert rate_and_eta(0, 10, 0, 0, 0.0) == (0.0, None)


class _Log:
    def __init__(self):
        self.events = []

    def info(self, event, **kw):
        self.events.append((event, kw))


def test_reporter_logs_at_most_once_per_interval_and_always_at_the_end():
    now = [0.0]
    log = _Log()
    rep = ProgressReporter("t", 100, log=log, interval_s=10.0, clock=lambda: now[0])
    for i in range(100):
        now[0] = i * 0.5  # 50 s of updates, two a second
        rep.update(i, 3 * i, i // 10)
    rep.close()
    positions = [kw["position"] for _, kw in log.events]
    assert positions == [0, 20, 40, 60, 80, 99]  # t = 0, 10, 20, 30, 40 s, then the close
    assert all(e == "progress" for e, _ in log.events)
    assert log.events[-1][1]["trials"] == 297 and log.events[-1][1]["adaptations"] == 9
    rep.update(100, 300, 10)  # after close: nothing more is written
    assert len(log.events) == 6


def test_demo_piped_ends_with_its_summary_table_and_logs_progress_before_it(tmp_path):
    from ris_core.config import dump_config

    # 48 positions as above, at most 20 trials an adaptation (100 by default): what is checked
    # is the output's order and its last counts, not how long the loop searches
    cfg = small_config(controller={"max_trials": 20})
    cfg["scan"].update(points=[6, 8], step_m=0.08)
    config = tmp_path / "small.yaml"
    config.write_text(dump_config(cfg))
    # stdout and stderr into one pipe, as `ris-testbed demo > demo.txt 2>&1` would
    run = subprocess.run([sys.executable, "-m", "ris_testbed.cli", "demo", "--config", str(config),
                          "--out", str(tmp_path / "demo"), "--threshold-dbm", "-60"],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                         text=True, timeout=300)
    assert run.returncode == 0, run.stdout[-2000:]
    lines = run.stdout.splitlines()
    head = next(i for i, ln in enumerate(lines) if ln.startswith("strategy") and "P_TS" in ln)
    table = lines[head + 1:]
    strategies = ("off", "all_on", "mc", "optimum", "algorithm1")
    for ln in table:  # the table, its legend and the demo's closing line: no log line among them
        assert (set(ln) == {"-"} or ln.split()[0] in strategies or ln.startswith("powers in dBm")
                or ln.startswith("demo: ")), ln
    assert lines[-1].startswith("demo: 48 positions")
    assert (tmp_path / "demo" / "figures").is_dir() and any((tmp_path / "demo" / "figures").iterdir())
    assert "figure written" not in run.stdout and "figure skipped" not in run.stdout  # routine: debug
    progress = [json.loads(ln) for ln in lines[:head] if ln.startswith("{") and '"progress"' in ln]
    assert progress and progress[-1]["position"] == progress[-1]["positions_total"] == 48
    res = rows(tmp_path / "demo" / "results.csv", "algorithm1")
    assert progress[-1]["trials"] == sum(int(r["trials"]) for r in res) > 0


@pytest.mark.parametrize("workers", [1, 2])
def test_simulate_reports_each_finished_scan(tmp_path, workers):
    from structlog.testing import capture_logs

    from ris_testbed.simulate import run_simulation

    cfg = small_config()
    cfg["experiment"]["thresholds_dbm"] = [-70.0, -60.0]
    cfg["experiment"]["algorithms"] = ["algorithm1"]
    with capture_logs() as logs:
        run_simulation(cfg, tmp_path / "sim", plots=False, workers=workers, progress=None)
    progress = [e for e in logs if e["event"] == "progress"]
    assert progress[0]["scan"] == 0 and progress[-1]["scan"] == progress[-1]["scans_total"] == 2
    res = rows(tmp_path / "sim" / "results.csv", "algorithm1")
    assert progress[-1]["positions"] == len(res) == 24
    assert progress[-1]["trials"] == sum(int(r["trials"]) for r in res) > 0
    assert progress[-1]["adaptations"] == sum(int(r["trials"]) > 0 for r in res)
    with capture_logs() as logs:  # the library default: no progress (bench, tests)
        run_simulation(cfg, tmp_path / "quiet", plots=False, workers=workers)
    assert not [e for e in logs if e["event"] == "progress"]
