"""A light install (issue 26, item 5): the base distribution runs the three daemons; a command
whose extra is missing says so in one line (exit 2).

The optional packages are hidden by a ``sitecustomize`` on PYTHONPATH whose import finder raises
``ModuleNotFoundError`` for them, so every process a test starts (the CLI, the daemons a demo
starts) runs as on an install without extras, though this venv has them all.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
import yaml

from daemon_harness import run_main, small_config
from ris_core.extras import EXTRAS, MissingExtra, require_extra
from ris_testbed.cli import main
from ris_testbed.procs import run_config

ROOT = Path(__file__).resolve().parent.parent

# What the daemons need: a Raspberry Pi that only runs one installs nothing else.
BASE = {"numpy", "pyyaml", "structlog", "pyserial", "rich"}
# Top-level modules of every extra's packages (and scipy, which nothing may need any more).
HIDDEN = ("matplotlib", "pyvisa", "pyvisa_py", "aiohttp", "prometheus_client", "dask", "distributed", "bokeh",
          "pyarrow", "cryptography", "scipy")

_SITECUSTOMIZE = f'''
import sys

HIDDEN = {HIDDEN!r}


class _NotInstalled:
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in HIDDEN:
            raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
        return None


sys.meta_path.insert(0, _NotInstalled())
'''


_RUN_EACH = """
import contextlib, io, json, runpy, sys, traceback

done = []
for argv in json.loads(sys.argv[1]):
    out, err = io.StringIO(), io.StringIO()
    sys.argv = list(argv)
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:  # as `python -m MODULE ARGS` runs it: its exit status, or 1 and the traceback
            runpy.run_module(argv[0], run_name="__main__", alter_sys=True)
            code = 0
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        except BaseException:
            traceback.print_exc()
            code = 1
    done.append({"returncode": code, "stdout": out.getvalue(), "stderr": err.getvalue()})
print(json.dumps(done))
"""


@pytest.fixture(scope="module")
def bare(tmp_path_factory):
    """Run a command as on a base install: (argv) -> CompletedProcess."""
    where = tmp_path_factory.mktemp("bare")
    site = where / "bare-site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(_SITECUSTOMIZE)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), str(ROOT), os.environ.get("PYTHONPATH", "")])}

    def run(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=timeout, env=env,
                              stdin=subprocess.DEVNULL, cwd=where)

    probe = run("-c", "import matplotlib")
    assert probe.returncode == 1 and "No module named 'matplotlib'" in probe.stderr  # the hiding works
    return run


def _each(bare, *argvs: tuple[str, ...], timeout: float = 120) -> list[subprocess.CompletedProcess]:
    """Several ``-m MODULE ARGS`` commands one after another in one base-install process, each
    as ``python -m`` runs it (for the commands that end at a check or a refusal, or run in one
    process anyway, where a Python start-up each is all a process of its own would add)."""
    done = bare("-c", _RUN_EACH, json.dumps([list(a) for a in argvs]), timeout=timeout)
    assert done.returncode == 0, done.stderr[-1500:]
    return [subprocess.CompletedProcess(argv, r["returncode"], r["stdout"], r["stderr"])
            for argv, r in zip(argvs, json.loads(done.stdout.splitlines()[-1]))]


def _one_line(run: subprocess.CompletedProcess, code: int) -> str:
    assert run.returncode == code, (run.returncode, run.stdout[-400:], run.stderr[-800:])
    assert "Traceback" not in run.stderr
    lines = [ln for ln in run.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    return lines[0]


def test_the_daemons_and_the_command_start_without_any_extra(bare):
    modules = ("channel_emulator.daemon", "ris_controller.daemon", "ue_agent.daemon", "ris_testbed.cli")
    for module, run in zip(modules, _each(bare, *((m, "--help") for m in modules))):
        assert run.returncode == 0 and "usage:" in run.stdout, (module, run.stderr[-800:])
    assert "campaign" in run.stdout and "watch" in run.stdout  # the CLI's parser imports every command's module


ARGVS = [
    (("campaign", "--config", "base.yaml", "--grid", "grid.yaml", "--out", "c"), "campaign", "campaign"),
    (("campaign",), "campaign", "campaign"),
    (("campaign", "plot", "c", "--x", "experiment.seed", "--y", "median_dbm"), "campaign plot", "plots"),
    (("plot", "."), "plot", "plots"),
    (("compare", "a", "b"), "compare", "plots"),
    (("watch",), "watch", "watch"),
    (("watch", "run"), "watch", "watch"),
]


@pytest.fixture(scope="module")
def refused(bare):
    """Each of ARGVS's commands, as on a base install, one after another in one process."""
    return dict(zip((a for a, _, _ in ARGVS), _each(bare, *(("ris_testbed.cli", *a) for a, _, _ in ARGVS))))


@pytest.mark.parametrize("argv, feature, extra", ARGVS)
def test_a_command_without_its_extra_names_it_in_one_line(refused, argv, feature, extra):
    line = _one_line(refused[argv], 2)
    assert refused[argv].stdout == ""  # the one line is all it says: nothing ran
    assert line.startswith(f"ris-testbed: error: {feature} needs the [{extra}] extra: "
                           f"pip install 'ris-testbed[{extra}]' ("), line


# At most 20 trials an adaptation (100 by default): these runs show what a base install runs and
# skips, not how long the loop searches.
SHORT = {"max_trials": 20}


def _visa_config(tmp_path) -> Path:
    cfg = small_config()
    cfg["drivers"]["power_sensor"] = {"type": "scpi", "resource": "TCPIP0::10.0.0.9::inst0::INSTR"}
    return run_config(cfg, tmp_path / "visa.yaml")


def test_a_visa_sensor_without_pyvisa_is_one_line_at_check_and_at_start(bare, tmp_path, capsys):
    path = _visa_config(tmp_path)
    argvs = (("ris_testbed.cli", "config", "--check", str(path)), ("ue_agent.daemon", "--config", str(path)),
             ("channel_emulator.daemon", "--config", str(path)))
    for run in _each(bare, *argvs):
        line = _one_line(run, 2)
        assert str(path) in line and "drivers.power_sensor" in line, line
        assert "needs the [visa] extra: pip install 'ris-testbed[visa]' (pyvisa is not installed)" in line, line
    # the same file is fine where pyvisa is installed (this process has it)
    run = run_main(main, ["config", "--check", str(path)], capsys)
    assert run.returncode == 0, run.stderr


def test_a_demo_runs_the_three_daemons_on_a_base_install(bare, tmp_path):
    # the three daemons over UDP, one short scan; the figures are skipped with one line naming [plots]
    path = run_config(small_config(controller=SHORT), tmp_path / "demo.yaml")
    run = bare("-m", "ris_testbed.cli", "demo", "--config", str(path), "--out", str(tmp_path / "out"),
               "--threshold-dbm", "-50", timeout=180)
    assert run.returncode == 0, (run.stdout[-800:], run.stderr[-1500:])
    assert "Traceback" not in run.stderr
    results = (tmp_path / "out" / "results.csv").read_text().splitlines()
    doc = yaml.safe_load(path.read_text())
    positions = doc["scan"]["points"][0] * doc["scan"]["points"][1]
    assert sum(",algorithm1," in row for row in results) == positions
    skipped = [ln for ln in run.stderr.splitlines() if "figures_skipped" in ln]
    assert len(skipped) == 1 and "pip install 'ris-testbed[plots]'" in skipped[0], run.stderr[-1500:]
    assert not (tmp_path / "out" / "figures").exists() or not list((tmp_path / "out" / "figures").glob("*.png"))


def test_simulate_records_its_run_and_skips_the_figures_in_one_line(bare, tmp_path):
    path = run_config(small_config(controller=SHORT), tmp_path / "sim.yaml")
    run, quiet = _each(bare, 
        ("ris_testbed.cli", "simulate", "--config", str(path), "--out", str(tmp_path / "sim"), "--workers", "1"),
        ("ris_testbed.cli", "simulate", "--config", str(path), "--out", str(tmp_path / "sim2"), "--workers", "1",
         "--no-plots"), timeout=120)
    assert run.returncode == 0, run.stderr[-1500:]
    assert (tmp_path / "sim" / "summary.json").is_file()
    skipped = [ln for ln in run.stderr.splitlines() if "figures_skipped" in ln]
    assert len(skipped) == 1 and "[plots]" in skipped[0], run.stderr[-1500:]
    assert quiet.returncode == 0 and "figures_skipped" not in quiet.stderr, quiet.stderr[-1500:]


def test_the_base_dependencies_are_what_a_daemon_needs():
    # nobody re-adds matplotlib (or Dask ...) to the base silently: each belongs to an extra
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]

    def names(requirements):
        return {r.split(";")[0].split("[")[0].split(">")[0].split("=")[0].split("<")[0].strip().lower()
                for r in requirements}

    assert names(meta["dependencies"]) == BASE
    extras = meta["optional-dependencies"]
    assert names(extras["plots"]) == {"matplotlib"}
    assert names(extras["visa"]) == {"pyvisa", "pyvisa-py"}
    assert names(extras["watch"]) == {"aiohttp", "prometheus_client"}
    assert names(extras["campaign"]) == {"dask", "bokeh", "pyarrow", "cryptography"}
    assert extras["all"] == ["ris-testbed[plots,visa,watch,campaign]"]
    assert set(EXTRAS) == {"plots", "visa", "watch", "campaign"}
    assert "scipy" not in str(meta)
    assert "'.[all,test]'" in (ROOT / "Makefile").read_text()


def test_require_extra_imports_each_extra_here_and_names_a_missing_one():
    for extra in EXTRAS:  # this venv has [all]: the module names are right
        require_extra(extra=extra, feature="x")
    with pytest.raises(MissingExtra) as info:
        require_extra("no_such_module_ris", extra="plots", feature="plot")
    assert str(info.value) == ("plot needs the [plots] extra: pip install 'ris-testbed[plots]' "
                               "(no_such_module_ris is not installed)")
