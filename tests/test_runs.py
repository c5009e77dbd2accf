"""Runs a researcher can find, compare and show (issue 28, items 4 and 5): ``plot`` on continuous
runs, ``--format pdf|svg``, ``campaign plot``'s defaults, ``runs DIR``, ``compare`` of three runs,
and the git commit and note in run.json."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import time

import pytest

from daemon_harness import small_config, start_all
from ris_core.config import dump_config
from ris_core.records.provenance import git_state
from ris_testbed import cli
from test_mobility import mobile_config

MOBILITY_FIGURES = ("outage_vs_speed", "power_vs_time")


def _simulate(tmp_path, name, cfg, *extra) -> object:
    config = tmp_path / f"{name}.yaml"
    config.write_text(dump_config(cfg))
    out = tmp_path / "out" / name
    assert cli.main(["--log-level", "warning", "simulate", "--config", str(config), "--out", str(out),
                     "--no-plots", "--workers", "1", *extra]) == 0
    return out


def _stop_config():
    cfg = small_config()
    cfg["scan"].update(points=[6, 5], step_m=0.04)
    cfg["experiment"].update(algorithms=["algorithm1"], thresholds_dbm=[-60.0])
    return cfg


def _is_pdf(path) -> bool:
    return path.read_bytes()[:5] == b"%PDF-"


def _is_svg(path) -> bool:
    return b"<svg" in path.read_bytes()[:2000]


@pytest.fixture(scope="module")
def continuous_sim(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("runs")
    return tmp, _simulate(tmp, "moving", mobile_config(), "--note", "moving UE, 0.5 m/s")


def test_plot_draws_a_continuous_simulate_run_as_pdf_and_svg(continuous_sim, capsys):
    _, run = continuous_sim
    assert not (run / "results.csv").exists()  # a continuous run: timeline.csv only
    assert cli.main(["plot", str(run), "--format", "pdf"]) == 0
    printed = capsys.readouterr().out.split()
    for name in MOBILITY_FIGURES:
        pdf = run / "figures" / f"{name}.pdf"
        assert str(pdf) in printed and _is_pdf(pdf)
        assert not (run / "figures" / f"{name}.png").exists()
    assert cli.main(["plot", str(run), "--format", "svg"]) == 0
    svg = (run / "figures" / "power_vs_time.svg").read_text()
    assert _is_svg(run / "figures" / "power_vs_time.svg")
    assert "power (dBm)" in svg  # text kept as text: the labels of a vector figure can be edited


def test_plot_draws_a_continuous_ue_agent_run_complete_or_interrupted(tmp_path, capsys):
    cfg = mobile_config(speed_m_s=1.0)
    cfg["network"].update(require_auth=False, key_file=None)
    _, d = start_all(tmp_path, cfg, "--note=-agent on the rail", threshold=-50.0)
    with d:
        assert d.wait("ue_agent", 60) == 0
    run = tmp_path / "out"
    manifest = json.loads((run / "run.json").read_text())
    assert manifest["note"] == "-agent on the rail"  # a note may start with a dash
    assert manifest["git"] == git_state()
    assert cli.main(["plot", str(run), "--format", "pdf"]) == 0
    for name in MOBILITY_FIGURES:
        assert _is_pdf(run / "figures" / f"{name}.pdf")
    # an interrupted continuous run has no summary.json: its figures come from timeline.csv
    cut = tmp_path / "cut"
    cut.mkdir()
    lines = (run / "timeline.csv").read_text().splitlines(keepends=True)
    (cut / "timeline.csv").write_text("".join(lines[: len(lines) // 2]))
    assert cli.main(["plot", str(cut)]) == 0
    for name in MOBILITY_FIGURES:
        assert (cut / "figures" / f"{name}.png").read_bytes()[:4] == b"\x89PNG"
    capsys.readouterr()
    assert cli.main(["runs", str(tmp_path), "--json"]) == 0
    entries = {e["path"]: e for e in json.loads(capsys.readouterr().out)}
    agent = entries[str(run)]
    assert (agent["kind"], agent["status"], agent["mode"], agent["algorithm"], agent["threshold_dbm"]) == (
        "ue-agent", "complete", "continuous", manifest["algorithm"], [-50.0])
    assert agent["note"] == "-agent on the rail" and agent["run_hash"] == manifest["run_hash"]
    assert "without run.json" in entries[str(cut)]["problem"]


def test_plot_format_applies_to_every_stop_and_go_figure(tmp_path, capsys):
    from test_plots import write_run

    write_run(tmp_path, thresholds=[-70.0])
    assert cli.main(["plot", str(tmp_path), "--format", "svg"]) == 0
    written = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith(str(tmp_path))]
    assert len(written) >= 3
    for line in written:
        assert line.endswith(".svg") and _is_svg(tmp_path / "figures" / line.rsplit("/", 1)[1])
    with pytest.raises(SystemExit) as stop:  # not a format: one usage line
        cli.main(["plot", str(tmp_path), "--format", "eps"])
    assert stop.value.code == 2


def test_runs_lists_every_run_with_its_fields(continuous_sim, tmp_path, capsys):
    tmp, moving = continuous_sim
    root = tmp_path / "out"
    stop = _simulate(tmp_path, "stop", _stop_config(), "--note", "baseline [red]scan[/red]")
    shutil.copytree(moving, root / "moving")
    shutil.copytree(stop, root / "stop.20261223T101500")  # a run --fresh moved aside, deeper too
    (root / "broken").mkdir()
    (root / "broken" / "run.json").write_text("{not json")
    (root / "old").mkdir()
    (root / "old" / "results.csv").write_text("x_m\n")
    (root / "logs").mkdir()  # a folder with no records is not listed
    (root / "pipe").mkdir()
    os.mkfifo(root / "pipe" / "run.json")  # read, it would block the listing forever
    capsys.readouterr()
    assert cli.main(["runs", str(root), "--json"]) == 0
    entries = {e["path"]: e for e in json.loads(capsys.readouterr().out)}
    assert set(entries) == {str(root / n) for n in ("broken", "moving", "old", "pipe", "stop", "stop.20261223T101500")}
    m, s = entries[str(root / "moving")], entries[str(root / "stop")]
    assert (m["status"], m["mode"], m["algorithm"], m["threshold_dbm"], m["kind"]) == (
        "complete", "continuous", "algorithm1", [-50.0], "simulate")
    assert (s["mode"], s["threshold_dbm"], s["note"]) == ("stop-and-go", [-60.0], "baseline [red]scan[/red]")
    for e in (m, s):
        assert len(e["run_hash"]) == 64 and e["started"] and e["duration_s"] is not None and e["duration_s"] >= 0
        assert e["git"] == git_state() and e["problem"] is None
    assert m["note"] == "moving UE, 0.5 m/s"
    assert "does not parse" in entries[str(root / "broken")]["problem"]
    assert "without run.json" in entries[str(root / "old")]["problem"]
    assert "not a regular file" in entries[str(root / "pipe")]["problem"]

    assert cli.main(["runs", str(root)]) == 0
    table = capsys.readouterr().out
    line = next(ln for ln in table.splitlines() if ln.startswith("stop "))  # paths relative to DIR
    for cell in ("complete", "stop-and-go", "algorithm1", "-60", s["run_hash"][:12], "baseline [red]scan[/red]"):
        assert cell in line  # the note shown as written, not as markup
    if s["git"]:
        assert s["git"]["commit"][:10] + ("*" if s["git"]["dirty"] else "") in line
    assert table.count("not a run") == 3
    assert cli.main(["runs", str(tmp_path / "nowhere")]) == 2
    empty = tmp_path / "empty"
    empty.mkdir()
    assert cli.main(["runs", str(empty)]) == 0
    assert "no run.json under it" in capsys.readouterr().out


def test_simulate_marks_its_run_interrupted_when_it_fails(tmp_path, monkeypatch):
    import ris_testbed.simulate as simulate

    def failing(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(simulate, "run_simulation", failing)
    config = tmp_path / "c.yaml"
    config.write_text(dump_config(_stop_config()))
    assert cli.main(["simulate", "--config", str(config), "--out", str(tmp_path / "run")]) == 130
    manifest = json.loads((tmp_path / "run" / "run.json").read_text())
    assert manifest["status"] == "interrupted" and manifest["ended"] and manifest["error"] == "KeyboardInterrupt"


def _agent_like(sim, run, *, offset_db: float = 0.0) -> object:
    """A ue-agent-like copy of ``sim``: algorithm1's rows only, model power shifted by ``offset_db``."""
    run.mkdir()
    shutil.copy(sim / "config.yaml", run / "config.yaml")
    with open(sim / "results.csv", newline="") as f:
        reader = csv.DictReader(f)
        rows = [r for r in reader if r["strategy"] == "algorithm1"]
    with open(run / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, reader.fieldnames)
        w.writeheader()
        w.writerows(dict(r, power_dbm=repr(float(r["power_dbm"]) + offset_db)) for r in rows)
    return run


def test_compare_takes_three_runs(tmp_path, capsys):
    sim = _simulate(tmp_path, "sim", _stop_config())
    a = _agent_like(sim, tmp_path / "a")
    b = _agent_like(sim, tmp_path / "b", offset_db=-1.5)
    c = _agent_like(sim, tmp_path / "c")
    capsys.readouterr()
    assert cli.main(["compare", str(a), str(b), str(c), "--format", "pdf"]) == 0
    out = capsys.readouterr().out
    for other in (b, c):
        assert f"B = {other}" in out
        assert _is_pdf(a / "figures" / f"compare_{other.name}.pdf")
    tables = [ln.split() for ln in out.splitlines() if ln.startswith("algorithm1")]
    assert len(tables) == 2 and all(int(t[2]) == 30 for t in tables)  # 6 x 5 positions in common
    assert float(tables[0][5]) == pytest.approx(1.5) and float(tables[0][6]) == pytest.approx(1.5)
    assert float(tables[1][5]) == 0.0 and float(tables[1][6]) == 0.0  # c is a copy of a
    with pytest.raises(SystemExit):
        cli.main(["compare", str(a)])  # one run is not a comparison
    assert cli.main(["compare", str(a), str(b), str(c), "--out", str(tmp_path / "x.png")]) == 2


def _summary_csv(directory) -> None:
    """A campaign's summary.csv: an algorithm a few dB from the optimum, RIS off 44 dB away."""
    directory.mkdir()
    cols = ["scenario.impairments.phase_std_deg", "strategy", "kind", "threshold_dbm", "speed_m_s", "metric", "n",
            "failed", "mean", "std", "median", "ci95_low", "ci95_high"]
    with (directory / "summary.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for x in (0, 10, 20):
            for name, kind, thr, gap in (("algorithm1", "algorithm", -60, 3 + x / 4), ("mc", "baseline", "", 1.0),
                                         ("off", "baseline", "", 44.0)):
                w.writerow([x, name, kind, thr, "", "median_gap_to_optimum_db", 3, 0, gap, 0.5, gap,
                            gap - 0.5, gap + 0.5])


def test_campaign_plot_leaves_out_far_baselines_and_labels_in_words(tmp_path, capsys):
    _summary_csv(tmp_path / "c")
    args = ["campaign", "plot", str(tmp_path / "c"), "--x", "scenario.impairments.phase_std_deg",
            "--y", "median_gap_to_optimum_db"]
    assert cli.main([*args, "--format", "svg"]) == 0
    out = capsys.readouterr().out
    assert "left out the baselines off" in out and "--baselines all" in out
    svg = (tmp_path / "c" / "median_gap_to_optimum_db_vs_scenario.impairments.phase_std_deg.svg").read_text()
    assert "median gap to the optimum (dB)" in svg and "phase std (deg)" in svg
    assert "algorithm1, P_TS -60 dBm" in svg and ">mc<" in svg and ">off<" not in svg
    assert cli.main([*args, "--baselines", "all", "--output", str(tmp_path / "all.pdf")]) == 0
    assert _is_pdf(tmp_path / "all.pdf")
    assert "left out" not in capsys.readouterr().out
    assert cli.main([*args, "--baselines", "all", "--output", str(tmp_path / "all.svg")]) == 0
    assert ">off<" in (tmp_path / "all.svg").read_text()


def _git(repo, *args):
    subprocess.run(["git", "-C", str(repo), *args], check=True, capture_output=True,
                   env={"GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t",
                        "GIT_COMMITTER_EMAIL": "t@t", "PATH": "/usr/bin:/bin", "HOME": str(repo)})


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_git_state_is_the_checkouts_commit_and_dirty_flag(tmp_path, monkeypatch):
    repo = tmp_path / "repo"
    repo.mkdir()
    _git(repo, "init", "-q")
    (repo / "a.py").write_text("x = 1\n")
    _git(repo, "add", "a.py")
    _git(repo, "commit", "-q", "-m", "one")
    head = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    git_state.cache_clear()
    assert git_state(repo) == {"commit": head, "dirty": False}
    (repo / "new.csv").write_text("untracked\n")  # a run directory in the checkout: still clean
    git_state.cache_clear()
    assert git_state(repo)["dirty"] is False
    (repo / "a.py").write_text("x = 2\n")
    git_state.cache_clear()
    assert git_state(repo) == {"commit": head, "dirty": True}
    (repo / "sub").mkdir()  # a package inside another repository is not that repository's commit
    git_state.cache_clear()
    assert git_state(repo / "sub") is None
    git_state.cache_clear()
    assert git_state(tmp_path) is None  # not a checkout
    monkeypatch.setenv("PATH", str(tmp_path / "nothing"))
    git_state.cache_clear()
    assert git_state(repo) is None  # no git: None, at once (nothing to wait for: no program to run)
    assert shutil.which("git") is None
    git_state.cache_clear()


def test_simulate_on_a_run_directory_in_use_exits_2_and_writes_nothing(tmp_path, capsys):
    from ris_core.records.rundir import RunDir

    out = tmp_path / "busy"
    config = tmp_path / "c.yaml"
    config.write_text(dump_config(_stop_config()))
    with RunDir(out):  # another process (here another open file) owns it
        (out / "results.csv").write_text("recorded\n")
        assert cli.main(["simulate", "--config", str(config), "--out", str(out), "--no-plots"]) == 2
    assert "another process" in capsys.readouterr().err
    assert (out / "results.csv").read_text() == "recorded\n" and not (out / "run.json").exists()
