"""Secure by default, one validation everywhere, operator commands that behave (issue 16).

Authentication is on unless a config says ``network.require_auth: false``; ``deploy/testbed.yaml``
names the file ``ris-testbed keygen`` writes; ``config --check`` runs every start check;
``status`` works on hardware configs, watches, and turns OS errors into one line.
"""

from __future__ import annotations

import copy
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from daemon_harness import run_main, small_config
from ris_core.config import DEFAULT_KEY_FILE, DEFAULTS, load_config, validate_config
from ris_core.shell.daemon import Network
from ris_core.errors import ConfigError
from ris_core.net.protocol import Apply, Role, encode
from ris_testbed.cli import main as cli_main
from ris_testbed.procs import DaemonSet, run_config
from ris_testbed.status import query_status, targets
from test_reliability_support import LineReader, wait_for

ROOT = Path(__file__).resolve().parent.parent
CLI = [sys.executable, "-m", "ris_testbed.cli"]


def _cli(*args, timeout=60, **kw):
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL, **kw)


def _here(capsys, *args):
    """The CLI in this process (tests/daemon_harness.py: run_main): for what ends in a line or a report."""
    return run_main(cli_main, list(args), capsys)


def _one_line(run, code):
    assert run.returncode == code, (run.returncode, run.stdout[-400:], run.stderr[-800:])
    assert "Traceback" not in run.stderr
    lines = [ln for ln in run.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    return lines[0]


def _write(tmp_path, name, doc) -> Path:
    p = tmp_path / name
    p.write_text(yaml.safe_dump(doc))
    return p


# --- 3. secure by default -------------------------------------------------------------------------

def test_authentication_is_on_unless_the_config_says_false(tmp_path):
    assert DEFAULTS["network"]["require_auth"] is True
    assert DEFAULTS["network"]["key_file"] == DEFAULT_KEY_FILE
    shipped = yaml.safe_load((ROOT / "deploy" / "testbed.yaml").read_text())["network"]
    assert shipped["key_file"] == DEFAULT_KEY_FILE and shipped["require_auth"] is True
    key = tmp_path / "k"
    key.write_text("ab" * 32 + "\n")
    key.chmod(0o600)
    # a key and require_auth left out: tags are required
    cfg = validate_config({"network": {"key_file": str(key)}}, "<t>")
    assert Network.from_config(cfg, "controller").require_auth is True
    # no key and require_auth left out: one line that says to run keygen
    with pytest.raises(ConfigError, match="ris-testbed keygen"):
        Network.from_config(validate_config({"network": {"key_file": None}}, "<t>"), "controller")
    # only an explicit false runs without
    off = Network.from_config(validate_config({"network": {"key_file": None, "require_auth": False}}, "<t>"),
                              "controller")
    assert off.key is None and off.require_auth is False


def test_a_key_file_readable_by_group_or_others_is_refused(tmp_path):
    key = tmp_path / "k"
    key.write_text("ab" * 32 + "\n")
    for mode in (0o644, 0o640, 0o604):
        key.chmod(mode)
        with pytest.raises(ConfigError, match=f"permissions {mode:04o} are too open.*chmod 600"):
            Network.from_config(validate_config({"network": {"key_file": str(key)}}, "<t>"), "ue_agent")


def test_the_shipped_config_after_keygen_drops_and_counts_an_untagged_forgery(tmp_path, monkeypatch, capsys):
    """deploy/testbed.yaml as shipped, the key `ris-testbed keygen` writes by default (home is a
    test directory, tests/conftest.py): an untagged Apply from a process that is no peer changes
    nothing on the emulator and is counted as unauthenticated."""
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    made = _here(capsys, "keygen")
    assert made.returncode == 0, made.stderr
    assert Path(os.path.expanduser(DEFAULT_KEY_FILE)).exists()
    cfg = load_config(ROOT / "deploy" / "testbed.yaml")
    cfg["scan"]["points"] = [2, 2]
    path = run_config(cfg, tmp_path / "run.yaml")
    assert yaml.safe_load(path.read_text())["network"]["key_file"] == os.path.expanduser(DEFAULT_KEY_FILE)
    run_cfg = load_config(path)
    with DaemonSet(path, tmp_path / "logs") as d:
        d.start("emulator")
        import asyncio

        before = asyncio.run(query_status(run_cfg, ("emulator",), timeout_s=2.0))["emulator"]
        forged = encode(Apply(99, np.ones(127, dtype=np.uint8)), role=Role.CONTROLLER, boot_id=1 << 40,
                        seq=1, txn_id=7)  # the paper's 127 elements, all on: untagged
        emu = run_cfg["network"]["emulator"]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            s.sendto(forged, (emu["host"], emu["port"]))
        got = {}

        def counted() -> bool:
            got["after"] = asyncio.run(query_status(run_cfg, ("emulator",), timeout_s=2.0))["emulator"]
            return got["after"]["counters"]["unauthenticated"] > before["counters"]["unauthenticated"]

        wait_for(counted, 20, "the emulator to count the forgery")
        after = got["after"]
    assert after["counters"]["unauthenticated"] == before["counters"]["unauthenticated"] + 1
    assert after["config_id"] == before["config_id"] and after["configuration"] == before["configuration"]


def test_a_missing_key_is_one_line_that_says_to_run_keygen(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("HOME", str(tmp_path / "home"))  # no key at the default place
    cfg = _write(tmp_path, "c.yaml", {"network": {n: {"port": 0} for n in ("emulator", "controller", "ue_agent", "tool")}})
    from ris_controller.daemon import main as controller_main

    line = _one_line(run_main(controller_main, ["--config", str(cfg)], capsys), 2)
    assert "network.key_file" in line and "ris-testbed keygen" in line and str(cfg) in line


def test_key_file_on_the_command_line_is_the_key_the_daemon_uses(tmp_path, monkeypatch):
    """--key-file (what a systemd unit passes: its credential) replaces network.key_file and is
    checked as it would be: a daemon starts with it, and refuses a missing or too open one."""
    import argparse

    from ris_core.shell import daemon

    monkeypatch.setenv("HOME", str(tmp_path / "home"))  # no key at the default place
    cfg_path = _write(tmp_path, "c.yaml", {"network": {n: {"port": 0} for n in ("emulator", "controller", "ue_agent", "tool")}})
    key = tmp_path / "cred" / "testbed.key"
    key.parent.mkdir()
    key.write_text("cd" * 32 + "\n")
    key.chmod(0o400)  # as systemd's LoadCredential= leaves it
    seen = {}

    async def serve(args, cfg, stop):
        seen["key"] = Network.from_config(cfg, "emulator").key
        return 0

    def run(*argv):
        parser = argparse.ArgumentParser(prog="t")
        daemon.common_arguments(parser)
        return daemon.run_daemon("t", parser, serve, ["--config", str(cfg_path), *argv], network_name="emulator")

    assert run("--key-file", str(key)) == 0
    assert seen["key"] == bytes.fromhex("cd" * 32)
    assert run() == 2  # the config's own (default) key file does not exist
    assert run("--key-file", str(tmp_path / "nowhere.key")) == 2
    key.chmod(0o644)
    assert run("--key-file", str(key)) == 2


# --- 4. one validation everywhere -----------------------------------------------------------------

def _check_cases(tmp_path):
    shared = tmp_path / "shared.key"
    shared.write_text("ab" * 32 + "\n")
    shared.chmod(0o644)
    return {
        "layout typo": ({"scenario": {"ris": {"layout": "hexagonal127"}}}, "scenario.ris.layout"),
        "driver typo": ({"drivers": {"ris": {"type": "emulater"}}}, "drivers.ris.type: unknown ris driver 'emulater'"),
        "missing layout file": ({"scenario": {"ris": {"layout": "nowhere.yaml"}}}, "scenario.ris.layout"),
        "driver argument": ({"drivers": {"positioner": {"type": "emulator", "sped": 3}}},
                            "drivers.positioner.sped: unknown argument"),
        "huge scan": ({"scan": {"points": [100000, 100000]}}, "scan.points: needs arrays of"),
        "missing key": ({"network": {"key_file": str(tmp_path / "none.key")}}, "ris-testbed keygen"),
        "open key": ({"network": {"key_file": str(shared)}}, "too open"),
    }


def test_config_check_runs_every_start_check_in_one_line(tmp_path, capsys):
    key = tmp_path / "ok.key"
    key.write_text("ab" * 32 + "\n")
    key.chmod(0o600)
    for case, (doc, message) in _check_cases(tmp_path).items():
        doc = copy.deepcopy(doc)
        doc.setdefault("network", {}).setdefault("key_file", str(key))
        path = _write(tmp_path, f"{case.replace(' ', '-')}.yaml", doc)
        code = cli_main(["config", "--check", str(path)])
        out, err = capsys.readouterr()
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and str(path) in lines[0] and message in lines[0], (case, err)
        assert "ok" not in out
    good = _write(tmp_path, "good.yaml", {"network": {"key_file": str(key)}})
    assert cli_main(["config", "--check", str(good)]) == 0
    assert capsys.readouterr().out.strip().endswith(": ok")


def test_the_memory_bound_is_configurable_and_names_key_and_size(tmp_path, capsys):
    key = tmp_path / "ok.key"
    key.write_text("ab" * 32 + "\n")
    key.chmod(0o600)
    doc = {"network": {"key_file": str(key)}, "limits": {"max_array_bytes": 1_000_000}}
    path = _write(tmp_path, "tight.yaml", doc)
    assert cli_main(["config", "--check", str(path)]) == 2  # 1380 positions x 127 elements: 2.8 MB
    err = capsys.readouterr().err
    assert "scan.points: needs arrays of 0.0 GiB (1380 positions x 127 elements)" in err
    assert "limits.max_array_bytes" in err


# --- 5. operator commands -------------------------------------------------------------------------

def _hardware(tmp_path) -> Path:
    key = tmp_path / "hw.key"
    key.write_text("ab" * 32 + "\n")
    key.chmod(0o600)
    ports = {n: {"host": "127.0.0.1", "port": p} for n, p in
             zip(("emulator", "controller", "ue_agent", "tool"), _free_ports(4))}
    return _write(tmp_path, "hw.yaml", {
        "network": {**ports, "key_file": str(key)},
        "drivers": {"ris": {"type": "opensourceris", "port": "/dev/ttyUSB0"},
                    "power_sensor": {"type": "scpi", "url": "tcp://192.0.2.1:5025"},
                    "positioner": {"type": "grbl", "port": "/dev/ttyUSB1"}},
    })


def _free_ports(n):
    from ris_testbed.procs import free_udp_ports

    return free_udp_ports(n)


def test_status_on_a_hardware_config_does_not_ask_for_an_emulator(tmp_path, capsys):
    cfg = load_config(_hardware(tmp_path))
    assert targets(cfg) == ("controller", "ue_agent")
    assert targets(small_config()) == ("emulator", "controller", "ue_agent")
    run = _here(capsys, "status", "--config", str(_hardware(tmp_path)), "--timeout-s", "0.2")
    assert "channel-emulator" not in run.stdout and "ris-controller" in run.stdout and "Traceback" not in run.stderr


def test_status_watch_repeats_until_ctrl_c(tmp_path):
    proc = subprocess.Popen([*CLI, "status", "--config", str(_hardware(tmp_path)), "--timeout-s", "0.1",
                             "--watch", "0.2"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # Ctrl-C once the second report is out: a slow start (a loaded machine) cannot cut it short.
    reader = LineReader(proc.stdout)
    try:
        wait_for(lambda: reader.text().count("ris-controller") >= 2, 60, "two status reports")
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(20)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    err = proc.stderr.read()
    out = reader.join(5)
    assert proc.returncode == 0 and "Traceback" not in err, err
    assert out.count("ris-controller") >= 2


def test_status_with_its_port_in_use_or_a_nan_timeout_is_one_line(tmp_path, capsys):
    path = _hardware(tmp_path)
    tool = yaml.safe_load(path.read_text())["network"]["tool"]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((tool["host"], tool["port"]))
        line = _one_line(_here(capsys, "status", "--config", str(path)), 2)
    assert "network.tool" in line and "cannot bind" in line
    for value in ("nan", "inf", "1e400", "-1"):
        line = _one_line(_here(capsys, "status", "--config", str(path), "--timeout-s", value), 2)
        assert "--timeout-s" in line
