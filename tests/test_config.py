from pathlib import Path

import pytest

from ris_core.config import DEFAULTS, load_config
from ris_core.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def test_deploy_config_is_the_embedded_default():
    cfg = load_config(ROOT / "deploy" / "testbed.yaml")
    cfg.pop("_source")
    assert cfg == DEFAULTS


@pytest.mark.parametrize(
    "text, message",
    [
        ("scan:\n  stepm: 0.02\n", "scan.stepm: unknown key"),
        ("scan:\n  step_m: -0.02\n", "scan.step_m: must be > 0"),
        ("scan:\n  points: [30]\n", "scan.points: must be a list of 2"),
        ("scan:\n  repeats: 2.5\n", "scan.repeats: must be an integer"),
        ("experiment:\n  thresholds_dbm: []\n", "experiment.thresholds_dbm: needs at least 1"),
        ("scenario:\n  bs:\n    power_dbm: high\n", "scenario.bs.power_dbm: must be a number"),
        ("controller:\n  early_stop: 1\n", "controller.early_stop: must be true or false"),
        ("scan:\n  order: zigzag\n", "scan.order: must be one of serpentine, raster"),
        ("scenario:\n  ris:\n    alphabet: [{amplitude: 1}]\n", "scenario.ris.alphabet: needs at least 2"),
        ("bogus: 1\n", "bogus: unknown key"),
        ("scan: [1, 2]\n", "scan: must be a mapping"),
        ("scan:\n  step_m: [\n", "not valid YAML"),
    ],
)
def test_config_errors_name_file_and_key(tmp_path, text, message):
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_config(f)
    assert str(err.value).startswith(str(f))
    assert message in str(err.value)
    assert "\n" not in str(err.value)


def _simulate_here(capsys, config, out):
    """``ris-testbed simulate`` in this process (tests/daemon_harness.py: run_main): a refused
    config ends in one line before anything is simulated, no child needed to read it."""
    from daemon_harness import run_main
    from ris_testbed.cli import main as cli_main

    return run_main(cli_main, ["simulate", "--config", str(config), "--out", str(out)], capsys)


def test_cli_reports_config_error_in_one_line_with_status_2(tmp_path, capsys):
    f = tmp_path / "bad.yaml"
    f.write_text("scan:\n  step_m: -1\n")
    run = _simulate_here(capsys, f, tmp_path / "o")
    assert run.returncode == 2
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and "scan.step_m" in lines[0] and str(f) in lines[0]
    assert "Traceback" not in run.stderr


def test_unknown_layout_is_a_config_error(tmp_path, capsys):
    f = tmp_path / "c.yaml"
    f.write_text("scenario:\n  ris:\n    layout: triangle-9\n")
    run = _simulate_here(capsys, f, tmp_path / "o")
    assert run.returncode == 2 and "triangle-9" in run.stderr and "Traceback" not in run.stderr


def test_config_reference_doc_is_current():
    from ris_testbed.configref import render_reference

    assert (ROOT / "docs" / "config.md").read_text() == render_reference()
