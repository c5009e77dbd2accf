"""What an operator meets: the README's three terminals and its watch, as written; Ctrl-C, SIGHUP
and a peer restart on a ue-agent; status after a finished scan; a port in use; a continuous
ue-agent against stop-and-go peers; every default in --help."""

from __future__ import annotations

import argparse
import json
import re
import signal
import time
from pathlib import Path

import yaml

from ris_core.shell.daemon import one_line_errors
from daemon_harness import run_main
from ris_testbed.cli import build_parser
from ris_testbed.cli import main as cli_main
from ris_testbed.procs import DAEMONS, free_udp_ports
from test_reliability_support import DaemonSet, fast_config, run_config, wait_positions
from watch_harness import Watch

REPO = Path(__file__).resolve().parents[1]
MODULES = {"channel-emulator": "channel_emulator.daemon", "ris-controller": "ris_controller.daemon",
           "ue-agent": "ue_agent.daemon"}


def _readme_terminals() -> list[list[str]]:
    """The commands of the README's "Three daemons in three terminals" block, as written."""
    text = (REPO / "README.md").read_text()
    block = text.split("## Three daemons in three terminals", 1)[1].split("```", 2)[1]
    return [line.split("#", 1)[0].split() for line in block.splitlines() if line.startswith(".venv/bin/")]


def test_the_readme_three_terminals_and_watch_work_as_written(tmp_path, capsys):
    """deploy/testbed.yaml as shipped, on free ports, with a key from keygen and a smaller scan:
    the three daemons with the README's arguments and `watch --config` the same file; then status
    says the ue-agent finished and exits 0."""
    commands = _readme_terminals()
    assert [c[0] for c in commands] == [".venv/bin/ris-testbed", ".venv/bin/channel-emulator",
                                        ".venv/bin/ris-controller", ".venv/bin/ue-agent", ".venv/bin/ris-testbed"]
    assert commands[0][1:] == ["keygen"]
    watch_args = commands[4][1:]
    assert watch_args == ["watch", "--config", "deploy/testbed.yaml"]
    doc = yaml.safe_load((REPO / "deploy" / "testbed.yaml").read_text())
    assert doc["network"]["monitor"]["host"] == "127.0.0.1"  # watch --config needs it: shipped so
    key = tmp_path / "testbed.key"
    # keygen and status are the command line's main in this process (their file and their output
    # are what is checked); the daemons and watch are processes, as in the README's terminals
    assert run_main(cli_main, ["keygen", "--out", str(key)], capsys).returncode == 0
    for name, port in zip(("emulator", "controller", "ue_agent", "tool", "monitor"), free_udp_ports(5)):
        doc["network"][name]["port"] = port
    doc["network"]["key_file"] = str(key)
    doc["scan"]["points"] = [4, 5]
    config = tmp_path / "testbed.yaml"
    config.write_text(yaml.safe_dump(doc, sort_keys=False))
    out = tmp_path / "out" / "run1"

    def args_of(command):
        assert command[1:3] == ["--config", "deploy/testbed.yaml"], command
        return [str(out) if a == "out/run1" else a for a in command[3:]]

    # the README's watch, on a free HTTP port (the harness adds --http 127.0.0.1:0)
    with Watch(*watch_args[1:2], str(config), log=tmp_path / "watch.log") as watch:
        with DaemonSet(config, tmp_path / "logs") as d:
            for command, name in zip(commands[1:4], ("emulator", "controller", "ue_agent")):
                assert DAEMONS[name] == MODULES[command[0].rsplit("/", 1)[1]]
                d.start(name, *args_of(command))
            assert d.wait("ue_agent", 120) == 0, d.tail("ue_agent")
            deadline = time.monotonic() + 10
            st = watch.state()
            while st["positions_recorded"] < 20 and time.monotonic() < deadline:
                time.sleep(0.1)  # the agent's last batch
                st = watch.state()
            assert st["positions_recorded"] == st["positions_total"] == 20, st
            assert json.loads((out / "run.json").read_text())["status"] == "complete"
            run = run_main(cli_main, ["status", "--config", str(config), "--out", str(out)], capsys)
    assert run.returncode == 0, run.stdout + run.stderr
    agent = next(line for line in run.stdout.splitlines() if line.startswith("ue-agent"))
    assert "finished: run complete, 20 of 20 positions recorded" in agent, agent


def _log(d: DaemonSet, name: str) -> str:
    return (d.log_dir / f"{name}.log").read_text()


def _start_pair(d: DaemonSet) -> None:
    d.start("emulator")
    d.start("controller")


def test_ctrl_c_on_the_ue_agent_exits_130_saying_the_same_command_resumes(tmp_path):
    cfg = fast_config(points=(5, 6), emulator={"measurement_time_s": 0.004})
    path = run_config(cfg, tmp_path / "run.yaml")
    out = tmp_path / "out"
    command = ("--threshold-dbm", "-50", "--out", str(out))
    with DaemonSet(path, tmp_path / "logs") as d:
        _start_pair(d)
        d.start("ue_agent", *command)
        wait_positions(out, 2)
        d.procs["ue_agent"].send_signal(signal.SIGINT)
        assert d.wait("ue_agent", 30) == 130, d.tail("ue_agent")
        said = [ln for ln in _log(d, "ue_agent").splitlines() if ln.startswith("ue-agent: interrupted")]
        manifest = json.loads((out / "run.json").read_text())
        assert len(said) == 1 and "(SIGINT)" in said[0] and "run the same command again to resume" in said[0]
        assert f"after {manifest['positions_recorded']} of 30 positions" in said[0], said
        assert manifest["status"] == "interrupted"
        assert manifest["events"][-1]["event"] == "stopped" and manifest["events"][-1]["signal"] == "SIGINT"
        d.start("ue_agent", *command)  # the same command resumes
        assert d.wait("ue_agent", 120) == 0, d.tail("ue_agent")
    assert json.loads((out / "run.json").read_text())["status"] == "complete"


def test_sighup_stops_the_ue_agent_like_sigterm_and_a_left_out_threshold_is_said(tmp_path):
    cfg = fast_config(points=(5, 6), emulator={"measurement_time_s": 0.004})
    path = run_config(cfg, tmp_path / "run.yaml")
    out = tmp_path / "out"
    with DaemonSet(path, tmp_path / "logs") as d:
        _start_pair(d)
        d.start("ue_agent", "--out", str(out))  # no --threshold-dbm
        wait_positions(out, 2)
        d.procs["ue_agent"].send_signal(signal.SIGHUP)
        assert d.wait("ue_agent", 30) == 0, d.tail("ue_agent")
        text = _log(d, "ue_agent")
        for name in ("emulator", "controller"):
            d.procs[name].send_signal(signal.SIGHUP)
            assert d.wait(name, 30) == 0, d.tail(name)
    manifest = json.loads((out / "run.json").read_text())
    assert manifest["status"] == "interrupted" and manifest["events"][-1]["signal"] == "SIGHUP"
    assert f"ue-agent: P_TS = -50 dBm, the first of experiment.thresholds_dbm in {path}" in text
    assert "(--threshold-dbm not given)" in text


def test_a_controller_restart_mid_scan_is_in_run_json_and_the_summary(tmp_path):
    cfg = fast_config(points=(5, 6), emulator={"measurement_time_s": 0.004})
    path = run_config(cfg, tmp_path / "run.yaml")
    out = tmp_path / "out"
    with DaemonSet(path, tmp_path / "logs") as d:
        _start_pair(d)
        d.start("ue_agent", "--threshold-dbm", "-50", "--out", str(out))
        wait_positions(out, 3)
        d.kill("controller")
        d.start("controller")
        assert d.wait("ue_agent", 120) == 0, d.tail("ue_agent")
        text = _log(d, "ue_agent")
    manifest = json.loads((out / "run.json").read_text())
    restarts = [e for e in manifest["events"] if e["event"] == "peer_restarted"]
    assert manifest["status"] == "complete" and [e["peer"] for e in restarts] == ["ris-controller"]
    assert restarts[0]["positions_recorded"] >= 3
    assert json.loads((out / "summary.json").read_text())["events"] == restarts
    line = f"ue-agent: 1 peer restart during the scan (ris-controller at position {restarts[0]['position_index']})"
    assert line in text


def test_a_port_in_use_says_which_daemon_may_already_be_running(tmp_path, capsys):
    from channel_emulator.daemon import main as emulator_main
    from daemon_harness import run_main

    cfg = fast_config()
    path = run_config(cfg, tmp_path / "run.yaml")
    with DaemonSet(path, tmp_path / "logs") as d:
        d.start("emulator")  # the one already running: a process; the second, refused, in process
        run = run_main(emulator_main, ["--config", str(path)], capsys)
    port = yaml.safe_load(path.read_text())["network"]["emulator"]["port"]
    assert run.returncode == 2
    assert run.stderr.strip() == (
        f"channel-emulator: error: cannot bind 127.0.0.1:{port}: Address already in use ({path}: network.emulator); "
        f"another channel-emulator may already be running there (`ris-testbed status --config {path}` asks it), "
        "or give this one another port")


def test_a_continuous_ue_agent_against_stop_and_go_peers_exits_2_naming_the_section_and_is_never_complete(
        tmp_path, capsys):
    stop_and_go = fast_config(points=(2, 3))
    ports = dict(zip(("emulator", "controller", "ue_agent", "tool"), free_udp_ports(4)))
    peers = run_config(stop_and_go, tmp_path / "peers.yaml", ports=ports)
    moving = fast_config(points=(2, 5), scan={"mode": "continuous", "speed_m_s": 0.1})
    agent = run_config(moving, tmp_path / "agent.yaml", ports=ports)
    out = tmp_path / "out"
    with DaemonSet(peers, tmp_path / "logs") as d:
        _start_pair(d)
        # a stop-and-go scan first (its emulator then has a UE position, as in the report)
        d.start("ue_agent", "--threshold-dbm", "-50", "--out", str(tmp_path / "first"))
        assert d.wait("ue_agent", 120) == 0, d.tail("ue_agent")
        # the refused agent's main in this process: its exit status and its one line are checked
        from ue_agent.daemon import main as ue_agent_main

        run = run_main(ue_agent_main, ["--config", str(agent), "--log-format", "json", "--threshold-dbm", "-50",
                                       "--out", str(out)], capsys)
    # the emulator (asked first) compares the run's experiment with its own: the scan differs
    assert run.returncode == 2, run.stderr[-2000:]
    errors = [ln for ln in run.stderr.splitlines() if ln.startswith("ue-agent: error: ")]
    assert len(errors) == 1, run.stderr[-2000:]
    assert "channel-emulator at 127.0.0.1:" in errors[0] and "differs from the ue-agent's in scan" in errors[0]
    assert "start every daemon with the same config" in errors[0]
    assert json.loads((out / "run.json").read_text())["status"] == "failed"
    assert not (out / "summary.json").exists()
    assert all(len(p.read_text().splitlines()) <= 1 for p in out.glob("*.csv"))  # a header at most: nothing recorded


def _parsers():
    top = build_parser()
    yield "ris-testbed", top
    stack = [("ris-testbed", top)]
    while stack:
        prefix, parser = stack.pop()
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    yield f"{prefix} {name}", sub
                    stack.append((f"{prefix} {name}", sub))
    import channel_emulator.daemon
    import ris_controller.daemon
    import ue_agent.daemon

    for module in (channel_emulator.daemon, ris_controller.daemon, ue_agent.daemon):
        yield module.__name__, one_line_errors(module.build_parser())


def test_help_shows_every_default():
    """Every option with a default says it in --help (an option that defaults to nothing says
    what leaving it out means, or has no default to show)."""
    missing = []
    for name, parser in _parsers():
        formatter = parser._get_formatter()
        for action in parser._actions:
            if not action.option_strings or isinstance(action, (argparse._HelpAction, argparse._VersionAction)):
                continue
            if action.default in (None, False, [], ()) or action.help == argparse.SUPPRESS:
                continue
            text = formatter._expand_help(action) if action.help else ""
            if not re.search(r"default", text, re.IGNORECASE):
                missing.append(f"{name} {action.option_strings[0]}")
    assert not missing, missing
    assert "(default: info)" in " ".join(build_parser().format_help().split())


def test_watch_config_names_a_monitor_in_every_shipped_config():
    for path in sorted((REPO / "deploy").glob("*.yaml")):
        doc = yaml.safe_load(path.read_text())
        monitor = doc["network"]["monitor"]
        assert monitor["host"] == "127.0.0.1" and monitor["port"] == 47814, path


def test_a_continuous_simulate_logs_its_progress_when_redirected(tmp_path, capsys):
    cfg = fast_config(points=(2, 4), scan={"mode": "continuous", "speed_m_s": 0.2},
                      experiment={"algorithms": ["algorithm1"], "speeds_m_s": [0.2, 0.4], "thresholds_dbm": [-50.0]})
    path = tmp_path / "moving.yaml"
    path.write_text(yaml.safe_dump({k: v for k, v in cfg.items() if not k.startswith("_")}))
    # in this process, stderr captured: not a terminal, as when redirected
    run = run_main(cli_main, ["simulate", "--config", str(path), "--out", str(tmp_path / "sim"), "--no-plots",
                              "--workers", "1"], capsys)
    assert run.returncode == 0, run.stderr[-2000:]
    events = [json.loads(ln) for ln in run.stderr.splitlines() if ln.startswith("{") and '"progress"' in ln]
    assert events and events[-1]["scan"] == events[-1]["scans_total"] == 2, run.stderr[-2000:]
    assert events[-1]["trials"] > 0 and events[-1]["adaptations"] > 0


def test_each_command_alone_parses_as_in_the_whole_parser(capsys):
    """A run builds only its own command's parser (ris_testbed.cli._COMMANDS names which module
    adds it): each module adds exactly the command the table says, and that command alone parses
    and helps as it does among all of them; --help, no command or an unknown one list them all."""
    from ris_testbed import cli

    whole = build_parser()
    subs = next(a for a in whole._actions if isinstance(a, argparse._SubParsersAction))
    assert list(subs.choices) == list(cli._COMMANDS)
    for name in cli._COMMANDS:
        alone = build_parser(name)
        only = next(a for a in alone._actions if isinstance(a, argparse._SubParsersAction))
        assert list(only.choices) == [name]
        assert only.choices[name].format_help() == subs.choices[name].format_help(), name
    assert cli._command_named(["--log-level", "debug", "demo", "--config", "x"]) == "demo"
    assert cli._command_named(["--log-level=error", "fake-device", "lab"]) == "fake-device"
    for argv in (["--help"], [], ["nope"], ["--log-level"], ["-h", "demo"]):
        assert cli._command_named(argv) is None, argv
    from daemon_harness import run_main

    # the command line's main, in this process: what it prints and its exit status
    top = run_main(cli.main, ["--help"], capsys)
    assert top.returncode == 0 and all(name in top.stdout for name in cli._COMMANDS)
    wrong = run_main(cli.main, ["nope"], capsys)
    assert wrong.returncode == 2 and len(wrong.stderr.strip().splitlines()) == 1 and "demo" in wrong.stderr
