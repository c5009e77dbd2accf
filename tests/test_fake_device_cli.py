"""``ris-testbed fake-device``: argument handling, the printed addresses, and a clean stop on
SIGTERM/SIGINT, with the real drivers talking to the fakes it started."""

from __future__ import annotations

import argparse
import asyncio
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from ris_core.drivers import create_driver
from ris_testbed import fake_device

ROOT = Path(__file__).resolve().parents[1]


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ris-testbed")
    sub = p.add_subparsers(dest="command", required=True)
    fake_device.register(sub)
    return p


def test_register_adds_the_subcommand_with_its_options():
    args = parser().parse_args(["fake-device", "scpi", "--port", "0"])
    assert args.func is fake_device.run and args.device == "scpi" and args.port == 0
    assert args.config is None and args.host == "127.0.0.1" and args.mode == "normal"
    with pytest.raises(SystemExit):
        parser().parse_args(["fake-device", "toaster"])


def test_bad_port_is_exit_status_2(capsys):
    args = parser().parse_args(["fake-device", "scpi", "--port", "70000"])
    assert fake_device.run(args) == 2
    assert "--port: must be 0..65535" in capsys.readouterr().err


def test_runs_in_process_for_a_duration(capsys):
    args = parser().parse_args(["fake-device", "grbl", "--duration-s", "0.1"])
    assert fake_device.run(args) == 0
    out = capsys.readouterr().out.splitlines()
    assert re.fullmatch(r"grbl: \S+/tty-grbl \(-> /dev/\S+\)", out[0])
    assert out[-2:] == ["ready", "stopped"]


def start(*argv: str) -> tuple[subprocess.Popen, list[str]]:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-m", "ris_testbed.fake_device", "fake-device", *argv],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    lines = []
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line.rstrip("\n"))
        if line.strip() == "ready":
            return proc, lines
    proc.kill()
    out, err = proc.communicate(timeout=10)
    raise AssertionError(f"fake-device did not get ready: {lines} {err}")


def stop(proc: subprocess.Popen, sig: int) -> tuple[int, str]:
    proc.send_signal(sig)
    try:
        out, _ = proc.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        raise
    return proc.returncode, out


def test_scpi_subprocess_serves_the_driver_and_stops_on_sigterm():
    proc, lines = start("scpi", "--port", "0", "--power-dbm", "-55.5")
    try:
        m = re.fullmatch(r"scpi: 127\.0\.0\.1:(\d+)", lines[0])
        assert m, lines
        port = int(m.group(1))

        async def read():
            s = create_driver("power_sensor", {"type": "scpi", "host": "127.0.0.1", "port": port,
                                               "timeout_s": 2.0}, source="cli")
            try:
                return await s.read_dbm(2)
            finally:
                await s.close()

        assert asyncio.run(read()) == [-55.5, -55.5]
    finally:
        rc, out = stop(proc, signal.SIGTERM)
    assert rc == 0 and out.strip().endswith("stopped")


def test_lab_subprocess_prints_a_drivers_section_that_works(tmp_path):
    cfg_path = tmp_path / "lab.yaml"
    cfg_path.write_text(yaml.safe_dump({"drivers": {
        "ris": {"type": "opensourceris", "port": "/dev/null", "bit_map": {"rows": 16, "cols": 16}},
        "positioner": {"type": "grbl", "port": "/dev/null", "origin_m": [0.34, 0.0, 0.0]},
    }}))
    proc, lines = start("lab", "--config", str(cfg_path), "--port", "0", "--link", str(tmp_path))
    try:
        assert lines[0] == f"opensourceris: {tmp_path}/tty-opensourceris (-> {os.readlink(tmp_path / 'tty-opensourceris')})"
        section = "\n".join(lines[lines.index("# drivers section for these fakes:") + 1:-1])
        drivers_cfg = yaml.safe_load(section)["drivers"]
        assert drivers_cfg["ris"]["bit_map"] == {"rows": 16, "cols": 16}
        assert drivers_cfg["positioner"]["origin_m"] == [0.34, 0.0, 0.0]

        async def loop():
            from ris_core.config import load_config
            from ris_core.model.signal_model import layout_from_config

            layout = layout_from_config(load_config(cfg_path))
            ds = {k: create_driver(k, spec | {"timeout_s": 2.0}, source="cli", context={"layout": layout})
                  for k, spec in drivers_cfg.items()}
            try:
                await ds["ris"].apply([1] * layout.num_elements)
                await ds["positioner"].move_to((0.40, 0.1, 0.0))
                on = (await ds["power_sensor"].read_dbm(1))[0]
                await ds["ris"].apply([0] * layout.num_elements)
                return on, (await ds["power_sensor"].read_dbm(1))[0]
            finally:
                for d in ds.values():
                    await d.close()

        on, other = asyncio.run(loop())
        assert -200 < on < 0 and -200 < other < 0
        assert on != other  # the meter follows the pattern on the board
    finally:
        rc, out = stop(proc, signal.SIGINT)
    assert rc == 0 and out.strip().endswith("stopped")
    assert not (tmp_path / "tty-opensourceris").exists()  # links removed on the way out


def test_missing_config_is_exit_status_2(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-m", "ris_testbed.fake_device", "fake-device", "lab",
                        "--config", str(tmp_path / "nope.yaml")], capture_output=True, text=True,
                       env=env, cwd=ROOT, timeout=30)
    assert r.returncode == 2 and "nope.yaml: no such file" in r.stderr
