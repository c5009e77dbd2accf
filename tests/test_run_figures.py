"""Runs from the daemons and from hardware as results: summary.json, plot, compare."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from daemon_harness import small_config, start_all
from ris_core.records.results import RESULT_COLUMNS
from ris_core.model.scan import scan_positions
from ris_core.records.summary import format_summary, run_arrays, summarise
from ris_testbed import cli
from ris_testbed.plots import plot_results
from ris_testbed.simulate import run_simulation


def _write_run(run_dir, rows, config_text, *, blank_power=False, offset_db=0.0):
    """A ue-agent-like run directory: one strategy at one threshold, no baselines."""
    run_dir.mkdir()
    (run_dir / "config.yaml").write_text(config_text)
    with open(run_dir / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, RESULT_COLUMNS)
        w.writeheader()
        for r in rows:
            r = dict(r)
            if blank_power:  # a hardware run: no model power, only the UE's reading
                r["power_dbm"] = ""
            r["measured_dbm"] = repr(float(r["measured_dbm"]) + offset_db)
            w.writerow(r)


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    cfg = small_config()
    cfg["scan"].update(points=[6, 5], step_m=0.04)
    cfg["experiment"]["algorithms"] = ["algorithm1"]
    cfg["experiment"]["thresholds_dbm"] = [-60.0]
    out = tmp_path_factory.mktemp("sim") / "sim"
    summary = run_simulation(cfg, out, plots=False)
    with open(out / "results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return cfg, out, summary, rows


def _agent_rows(rows):
    return [r for r in rows if r["strategy"] == "algorithm1"]


def test_plot_ue_agent_run_with_model_power_writes_the_map(sim_run, tmp_path, monkeypatch):
    from ris_testbed import plots

    _, sim, _, rows = sim_run
    real_save = plots._save
    # the map's file is what this test reads; the other figures are built, their names returned
    monkeypatch.setattr(plots, "_save", lambda fig, path, *args: (
        real_save(fig, path, *args) if path.name == "run_map.png" else _not_rendered(fig, path)))
    run = tmp_path / "ue"
    _write_run(run, _agent_rows(rows), (sim / "config.yaml").read_text())
    written = {p.name for p in plot_results(run)}
    assert {"run_map.png", "run_row.png", "run_histogram.png"} <= written
    assert (run / "figures" / "run_map.png").stat().st_size > 10_000


def test_plot_hardware_run_without_power_dbm_maps_measured_dbm(sim_run, tmp_path, monkeypatch):
    from ris_testbed import plots

    _, sim, _, rows = sim_run
    # which figures are drawn is what this test reads: built, not rendered (the test above renders the run's)
    monkeypatch.setattr(plots, "_save", lambda fig, path, *args: _not_rendered(fig, path))
    run = tmp_path / "hw"
    _write_run(run, _agent_rows(rows), (sim / "config.yaml").read_text(), blank_power=True)
    written = {p.name for p in plot_results(run)}
    assert {"run_map.png", "run_row.png", "run_histogram.png"} <= written
    # the simulation itself (with mc) keeps the paper's figures, not the run ones
    assert "run_map.png" not in {p.name for p in plot_results(sim)}


def test_run_map_title_names_the_column_and_layout(sim_run, tmp_path, monkeypatch):
    from ris_testbed import plots

    _, sim, _, rows = sim_run
    run = tmp_path / "hw"
    _write_run(run, _agent_rows(rows), (sim / "config.yaml").read_text(), blank_power=True)
    from ris_testbed import plots_base

    titles = []
    real_save = plots._save
    # the titles are what this test reads: save_titled names the layout in them, then writes no file
    monkeypatch.setattr(plots_base, "save_figure", lambda fig, path, **kw: path)

    def save(fig, path, *args):
        out = real_save(fig, path, *args)
        titles.append((path.name, fig.get_suptitle(), [ax.get_title() for ax in fig.axes]))
        return out

    monkeypatch.setattr(plots, "_save", save)
    plot_results(run)
    name, suptitle, axes = next(t for t in titles if t[0] == "run_map.png")
    assert "hexagonal-127" in suptitle
    assert any("measured power (measured_dbm)" in t for t in axes)
    assert not any("mc" in t.lower() or "off" in t.lower() for t in axes)
    # every figure drawn carries the layout's name, and Fig. 9 names only the series it draws
    assert all("hexagonal-127" in (head + " ".join(axes)) for _, head, axes in titles)
    fig9 = next(t for t in titles if t[0] == "fig9_histograms.png")[2][0]
    assert "RIS off" not in fig9 and "Algorithm 1" in fig9


def test_compare_writes_figure_and_prints_the_table(sim_run, tmp_path, capsys):
    _, sim, _, rows = sim_run
    hw = tmp_path / "hw"
    _write_run(hw, _agent_rows(rows), (sim / "config.yaml").read_text(), blank_power=True, offset_db=-1.5)
    fig = tmp_path / "cmp.png"
    assert cli.main(["compare", str(hw), str(sim), "--out", str(fig)]) == 0
    out = capsys.readouterr().out
    assert fig.stat().st_size > 10_000
    line = next(line for line in out.splitlines() if line.startswith("algorithm1"))
    cells = line.split()
    assert cells[1] == "-60" and int(cells[2]) == 30  # 6 x 5 positions in common
    measured = np.array([float(r["measured_dbm"]) for r in _agent_rows(rows)])
    model = np.array([float(r["power_dbm"]) for r in _agent_rows(rows)])
    assert float(cells[3]) == pytest.approx(np.median(measured - 1.5), abs=0.01)
    assert float(cells[4]) == pytest.approx(np.median(model), abs=0.01)
    diff = np.abs(measured - 1.5 - model)
    assert float(cells[5]) == pytest.approx(np.median(diff), abs=0.01)
    assert float(cells[6]) == pytest.approx(np.max(diff), abs=0.01)
    assert "measured / model" in line


def test_compare_without_anything_in_common_is_one_line(sim_run, tmp_path, capsys):
    _, sim, _, rows = sim_run
    other = tmp_path / "other"
    _write_run(other, [dict(r, strategy="codebook") for r in _agent_rows(rows)], (sim / "config.yaml").read_text())
    assert cli.main(["compare", str(other), str(sim)]) == 1
    assert cli.main(["compare", str(tmp_path / "missing"), str(sim)]) == 2
    err = capsys.readouterr().err
    assert "no strategy, threshold and position in common" in err and "Traceback" not in err


def test_shared_summary_is_simulates_for_the_same_rows(sim_run):
    cfg, _, summary, rows = sim_run
    positions = scan_positions(cfg)
    arrays = run_arrays(rows, positions, "algorithm1", -60.0)
    ue = summarise(positions, {("algorithm1", -60.0): arrays})
    sim_entry = summary["algorithms"]["algorithm1"]["-60"]
    ue_entry = ue["algorithms"]["algorithm1"]["-60"]
    # the ue-agent's entry is simulate's without the fields that need the baselines
    baseline_fields = {"median_gap_to_optimum_db", "median_gap_adapted_db", "max_excess_over_optimum_db",
                       "median_gain_over_off_db", "max_gain_over_off_db", "max_gain_over_off_row_db"}
    assert {k: v for k, v in sim_entry.items() if k not in baseline_fields} == ue_entry
    assert ue_entry["power_column"] == "power_dbm"
    assert ue["positions"] == summary["positions"] and ue["row_x_m"] == summary["row_x_m"]
    assert ue["schema"] == summary["schema"] and ue["baselines"] == {}


def test_summary_of_a_hardware_run_uses_measured_dbm(sim_run):
    cfg, _, _, rows = sim_run
    positions = scan_positions(cfg)
    arrays = run_arrays(rows, positions, "algorithm1", -60.0)
    arrays["power_dbm"][:] = math.nan
    s = summarise(positions, {("algorithm1", -60.0): arrays})
    e = s["algorithms"]["algorithm1"]["-60"]
    assert e["power_column"] == "measured_dbm"
    assert e["median_dbm"] == pytest.approx(np.median(arrays["measured_dbm"]), abs=1e-3)
    assert e["below_threshold_share"] == e["below_threshold_share_measured"]
    table = format_summary(s)
    assert "measured_dbm" in table.splitlines()[-1] and "noise-free" not in table
    # no baselines: no columns that compare with them
    assert "gap opt" not in table and "gain off" not in table
    assert table.splitlines()[2].split() == ["algorithm1", "-60", f"{e['median_dbm']:.2f}", f"{e['p10_dbm']:.2f}",
                                             f"{e['p90_dbm']:.2f}", f"{100 * e['below_threshold_share']:.1f}%",
                                             f"{e['trials_per_position']:.1f}"]


def test_three_daemon_run_leaves_summary_json_and_prints_the_table_last(tmp_path):
    cfg = small_config(controller={"max_trials": 30})
    path, d = start_all(tmp_path, cfg)
    with d:
        assert d.wait("ue_agent", 120) == 0
    out = tmp_path / "out"
    summary = json.loads((out / "summary.json").read_text())
    with open(out / "results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    positions = scan_positions(cfg)
    expected = summarise(positions, {("algorithm1", -50.0): run_arrays(rows, positions, "algorithm1", -50.0)})
    assert summary["algorithms"] == expected["algorithms"] and summary["positions"] == 12
    assert summary["trials"] == sum(int(r["trials"]) for r in rows)
    log = (tmp_path / "logs" / "ue_agent.log").read_text().rstrip("\n").splitlines()
    table = format_summary(summary).splitlines()
    assert log[-len(table):] == table  # the table is the last thing the ue-agent printed


def test_summary_json_that_cannot_be_written_is_one_line_and_exit_74(tmp_path):
    cfg = small_config(controller={"max_trials": 10})
    cfg["scan"].update(points=[6, 8], step_m=0.04)  # 48 positions: the scan outlasts the mkdir below
    path, d = start_all(tmp_path, cfg)
    with d:
        # the agent is listening: its run directory is set up and the scan is under way. A
        # directory where summary.json goes makes the atomic rename fail as a full disk would,
        # after every position is recorded.
        (tmp_path / "out" / "summary.json").mkdir()
        assert d.wait("ue_agent", 120) == 74
    last = (tmp_path / "logs" / "ue_agent.log").read_text().rstrip("\n").splitlines()[-1]
    assert last.startswith("ue-agent: error:") and "summary.json" in last
    assert "Traceback" not in (tmp_path / "logs" / "ue_agent.log").read_text()
    with open(tmp_path / "out" / "results.csv", newline="") as f:
        assert len(list(csv.DictReader(f))) == 48  # the records are intact
    assert json.loads((tmp_path / "out" / "run.json").read_text())["status"] == "complete"


def _not_rendered(fig, path):
    """A figure the test does not look at: built (and its path returned) but not rendered to a
    file, which is most of a full plot's time; rendering every figure is the plot tests' own."""
    import matplotlib.pyplot as plt

    from ris_testbed.figure_format import figure_path

    plt.close(fig)
    return figure_path(path)


def test_fig9_cuts_the_axis_when_ris_off_sits_in_one_bin(sim_run, monkeypatch):
    from ris_testbed import plots

    _, sim, _, rows = sim_run
    off = [float(r["power_dbm"]) for r in rows if r["strategy"] == "off"]
    seen = {}
    real_save = plots._save

    def save(fig, path, *args):
        if path.name == "fig9_histograms.png":
            ax = fig.axes[0]
            seen["ylim"] = ax.get_ylim()[1]
            seen["notes"] = [t.get_text() for t in ax.texts]
            return real_save(fig, path, *args)
        return _not_rendered(fig, path)

    monkeypatch.setattr(plots, "_save", save)
    plots.plot_results(sim)
    assert max(off) - min(off) < 0.5  # no direct path: RIS off is one power everywhere
    assert seen["ylim"] < len(off)  # the others are not squashed under a bar of every position
    assert any(f"RIS off: {len(off)} positions in this bin" in t for t in seen["notes"])


def test_layout_figure_numbers_every_element_per_group_set(sim_run, monkeypatch):
    from ris_testbed import plots

    _, sim, _, _ = sim_run
    seen = {}
    real_save = plots._save

    def save(fig, path, *args):
        if path.name == "layout.png":
            seen["axes"] = [(len(ax.collections[0].get_offsets()), sorted(int(t.get_text()) for t in ax.texts))
                            for ax in fig.axes if ax.collections]
            return real_save(fig, path, *args)
        return _not_rendered(fig, path)

    monkeypatch.setattr(plots, "_save", save)
    assert "layout.png" in {p.name for p in plots.plot_results(sim)}
    layout = plots.run_layout(sim)
    assert len(seen["axes"]) == len(layout.group_sets) >= 1
    for points, numbers in seen["axes"]:
        assert points == layout.num_elements == 127 and numbers == sorted(layout.element_ids)
