"""``ris-testbed status --watch S`` on a clock the test controls: the loop asks, prints, waits S,
asks again, and a Ctrl-C (during the wait or during a query) ends it with exit 0, with no daemon,
no socket and no wall-clock wait. The OS half (a real SIGINT to a real process) is
tests/test_secure_defaults.py::test_status_watch_repeats_until_ctrl_c."""

from __future__ import annotations

import json
from types import SimpleNamespace

import pytest

from daemon_harness import small_config
from ris_testbed import status
from ris_testbed.cli import main as cli_main
from ris_testbed.procs import run_config

CONTROLLER = {"state": "idle", "config_id": 3, "counters": {"rx": 7}}
UE = {"state": "scanning", "counters": {"rx": 5}}


class Clock:
    """A virtual clock for the watch loop: ``sleep`` advances it at once and records the wait;
    a Ctrl-C lands during the ``ctrl_c_at``-th wait (1-based), or during a query if the queries
    run out first."""

    def __init__(self, answers, ctrl_c_at=None):
        self.now_s = 0.0
        self.sleeps: list[float] = []
        self.asked_at: list[float] = []
        self.answers = list(answers)
        self.ctrl_c_at = ctrl_c_at

    def sleep(self, seconds):
        self.sleeps.append(seconds)
        if len(self.sleeps) == self.ctrl_c_at:
            raise KeyboardInterrupt
        self.now_s += seconds

    def ask(self, cfg, names, timeout_s):
        self.asked_at.append(self.now_s)
        if not self.answers:
            raise KeyboardInterrupt  # Ctrl-C while waiting for the daemons' replies
        return {n: v for n, v in zip(names, self.answers.pop(0))}


@pytest.fixture
def config(tmp_path):
    return str(run_config(small_config(), tmp_path / "run.yaml"))


def watch(monkeypatch, clock, *args):
    monkeypatch.setattr(status, "_ask", clock.ask)
    monkeypatch.setattr(status, "time", SimpleNamespace(sleep=clock.sleep))
    return cli_main(["status", *args])


def test_watch_asks_every_period_until_ctrl_c_during_the_wait(monkeypatch, capsys, config, tmp_path):
    clock = Clock([(None, CONTROLLER, UE)] * 5, ctrl_c_at=4)
    code = watch(monkeypatch, clock, "--config", config, "--watch", "0.5", "--out", str(tmp_path / "none"))
    out = capsys.readouterr().out
    assert code == 0  # Ctrl-C is how a watch ends, not a fault
    assert clock.sleeps == [0.5] * 4 and clock.asked_at == [0.0, 0.5, 1.0, 1.5]  # one query per period
    assert out.count("ris-controller") == 4 and out.count("ue-agent") == 4
    assert out.count("channel-emulator") == 4 and out.count("no answer") == 4  # the silent emulator each time
    assert out.count("config_id") == 4 and "Traceback" not in out


def test_ctrl_c_during_a_query_ends_the_watch_with_exit_0(monkeypatch, capsys, config, tmp_path):
    clock = Clock([(None, None, None), (None, CONTROLLER, UE)])  # a daemon down is no reason to stop
    code = watch(monkeypatch, clock, "--config", config, "--watch", "2", "--json", "--out", str(tmp_path / "none"))
    out = capsys.readouterr().out
    assert code == 0 and clock.sleeps == [2.0, 2.0] and clock.asked_at == [0.0, 2.0, 4.0]
    reports = [json.loads(chunk) for chunk in out.replace("}\n{", "}\x00{").split("\x00")]
    assert [r["controller"] for r in reports] == [None, CONTROLLER]
    assert reports[1]["ue_agent"] == UE


def test_without_watch_one_report_its_exit_status_and_ctrl_c_is_not_swallowed(monkeypatch, capsys, config,
                                                                                tmp_path):
    none = str(tmp_path / "none")
    clock = Clock([(None, CONTROLLER, UE)])
    assert watch(monkeypatch, clock, "--config", config, "--out", none) == 1  # the emulator did not answer
    assert clock.sleeps == [] and capsys.readouterr().out.count("ris-controller") == 1
    clock = Clock([({"state": "running"}, CONTROLLER, UE)])
    assert watch(monkeypatch, clock, "--config", config, "--out", none) == 0  # every daemon answered
    # a single query interrupted is not swallowed: the CLI's usual Ctrl-C, exit 130
    assert watch(monkeypatch, Clock([]), "--config", config, "--out", none) == 130
