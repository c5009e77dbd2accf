"""The loop on (fake) real hardware, and on a driver written outside the project.

- No driver is `emulator`: ris-controller drives a fake OpenSourceRIS board on a pty, ue-agent
  reads a fake SCPI power meter over TCP and moves a fake GRBL table on a pty; the fakes share one
  process and compute their "power" from the signal model. No channel-emulator runs.
- A custom RIS driver in a module outside the project, named by dotted path in the config.
"""

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from daemon_harness import rows, small_config
from ris_testbed.procs import DaemonSet, run_config

ROOT = Path(__file__).resolve().parents[1]


def start_fake_lab(cfg_path: Path, link_dir: Path, *extra: str) -> tuple[subprocess.Popen, dict]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "ris_testbed.cli", "fake-device", "lab", "--config", str(cfg_path),
         "--link", str(link_dir), "--port", "0", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    lines = []
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        if line.strip() == "ready":
            text = "".join(lines)
            section = text[text.index("drivers:"):text.rindex("ready")]
            return proc, yaml.safe_load(section)["drivers"]
    proc.kill()
    raise AssertionError("fake lab did not start: " + "".join(lines))


def lab_config(base: Path, drivers: dict, tmp_path: Path) -> Path:
    """The run config ``base`` with the fake lab's device addresses as its drivers."""
    doc = yaml.safe_load(base.read_text())
    doc["drivers"] = drivers
    path = tmp_path / "lab.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def test_loop_on_fake_opensourceris_scpi_and_grbl_without_emulator(tmp_path):
    cfg = small_config(controller={"max_trials": 20})
    cfg["drivers"] = {
        "ris": {"type": "opensourceris", "port": "/dev/null", "bit_map": {"rows": 16, "cols": 16}},
        "power_sensor": {"type": "scpi", "host": "127.0.0.1", "port": 1},
        "positioner": {"type": "grbl", "port": "/dev/null", "origin_m": [0.0, 0.0, 0.0]},
    }
    base = run_config(cfg, tmp_path / "base.yaml")
    lab, drivers = start_fake_lab(base, tmp_path / "links")
    try:
        path = lab_config(base, drivers, tmp_path)
        with DaemonSet(path, tmp_path / "logs") as d:
            d.start("controller")
            d.start("ue_agent", "--threshold-dbm", "-50", "--out", str(tmp_path / "out"))
            assert d.wait("ue_agent", 120) == 0, d.tail("ue_agent")
            assert "emulator" not in d.procs
    finally:
        lab.terminate()
        lab.wait(timeout=10)
    res = rows(tmp_path / "out" / "results.csv")
    assert len(res) == 12
    assert all(r["power_dbm"] == "" and r["measured_dbm"] != "" for r in res)  # a real sensor: no ground truth
    adapted = [r for r in res if int(r["trials"]) > 0]
    assert adapted and all(int(r["trials"]) <= 20 for r in res)
    trace = rows(tmp_path / "out" / "trace.csv")
    assert len(trace) == sum(int(r["trials"]) for r in res)
    # the fake meter is noise-free: every adaptation ends at least as high as its trigger reading
    for r in adapted:
        first = next(t for t in trace if (t["x_m"], t["y_m"]) == (r["x_m"], r["y_m"]) and t["trial"] == "1")
        assert float(r["measured_dbm"]) >= float(first["reference_dbm"]) - 1e-6


CUSTOM_DRIVER = '''
"""A lab's own RIS driver: wraps the emulator board and logs every configuration it applies."""
import json

from ris_core.drivers.emulator import EmulatorRis


class LoggingRis:
    def __init__(self, endpoint, emulator_address, network, layout, config, log_file):
        self.inner = EmulatorRis(endpoint, emulator_address, network, layout, config)
        self.log_file = log_file

    async def apply(self, states):
        await self.inner.apply(states)
        with open(self.log_file, "a") as f:
            f.write(json.dumps([int(s) for s in states]) + "\\n")

    async def close(self):
        await self.inner.close()
'''


def test_driver_outside_the_project_by_dotted_path(tmp_path):
    pkg = tmp_path / "mylab"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "ris.py").write_text(CUSTOM_DRIVER)
    applied = tmp_path / "applied.jsonl"
    cfg = small_config(controller={"max_trials": 10})
    cfg["drivers"]["ris"] = {"type": "mylab.ris:LoggingRis", "log_file": str(applied)}
    path = run_config(cfg, tmp_path / "run.yaml")
    env = {"PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])}
    with DaemonSet(path, tmp_path / "logs", env=env) as d:
        d.start("emulator")
        d.start("controller")
        d.start("ue_agent", "--threshold-dbm", "-50", "--out", str(tmp_path / "out"))
        assert d.wait("ue_agent", 120) == 0
    res = rows(tmp_path / "out" / "results.csv")
    trials = sum(int(r["trials"]) for r in res)
    lines = applied.read_text().splitlines()
    # one initial configuration, one per trial, plus one restore per adaptation ending on a revert
    assert trials > 0 and len(lines) >= 1 + trials
    assert all(len(yaml.safe_load(x)) == 127 for x in lines[:3])
    assert np.isin(np.array(yaml.safe_load(lines[0])), [0, 1]).all()
