"""ris-testbed simulate on the default scenario: the paper's evaluation reproduced offline."""

import csv
import json

import numpy as np
import pytest

from ris_core.config import load_config
from ris_core.records.results import RESULT_COLUMNS, TRACE_COLUMNS
from ris_testbed.simulate import run_simulation

import shared_runs


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    # the paper's experiment, run once for the session (tests/test_algorithms.py reads it too)
    out, summary = shared_runs.paper_run(tmp_path_factory)
    with (out / "results.csv").open() as f:
        rows = list(csv.DictReader(f))
    return out, summary, rows


def powers(rows, strategy, threshold=None):
    sel = [r for r in rows if r["strategy"] == strategy and (threshold is None or float(r["threshold_dbm"]) == threshold)]
    return {(r["x_m"], r["y_m"]): float(r["power_dbm"]) for r in sel}


def test_files_and_columns(default_run):
    out, summary, rows = default_run
    with (out / "results.csv").open() as f:
        assert tuple(next(csv.reader(f))) == RESULT_COLUMNS
    with (out / "trace.csv").open() as f:
        assert tuple(next(csv.reader(f))) == TRACE_COLUMNS
    assert json.loads((out / "summary.json").read_text())["positions"] == 1380
    counts = {}
    for r in rows:
        counts[(r["strategy"], r["threshold_dbm"])] = counts.get((r["strategy"], r["threshold_dbm"]), 0) + 1
    assert all(n == 1380 for n in counts.values())
    assert {s for s, _ in counts} == {"off", "all_on", "mc", "optimum", "algorithm1"}
    assert len([k for k in counts if k[0] == "algorithm1"]) == 4
    baseline = next(r for r in rows if r["strategy"] == "mc")
    assert baseline["threshold_dbm"] == "" and baseline["measured_dbm"] == "" and baseline["trials"] == ""


def test_algorithm1_never_beats_the_optimum_and_mc_neither(default_run):
    _, _, rows = default_run
    opt = powers(rows, "optimum")
    for thr in (-75.0, -70.0, -65.0, -60.0):
        alg = powers(rows, "algorithm1", thr)
        assert all(alg[k] <= opt[k] + 1e-6 for k in opt)
    mc = powers(rows, "mc")
    assert all(mc[k] <= opt[k] + 1e-6 for k in opt)


def test_higher_threshold_gives_higher_median(default_run, tmp_path):
    _, summary, _ = default_run
    per = summary["algorithms"]["algorithm1"]
    medians = [per[f"{t:g}"]["median_dbm"] for t in (-70.0, -65.0, -60.0)]
    assert medians == sorted(medians) and medians[0] < medians[-1]
    # At -75 dBm only a handful of the 1380 positions trigger, so one seed's median mostly reflects
    # which configuration happens to be carried along; the claim holds on average over seeds.
    low = []
    for seed in (1, 2, 3, 4, 5, 6):
        cfg = load_config(None)
        cfg["experiment"].update(algorithms=["algorithm1"], thresholds_dbm=[-75.0, -70.0])
        if seed == cfg["controller"]["seed"]:  # the default seed: the shared run has these two scans
            s = per  # (each scan starts from its own seeded state, whatever else its run scans)
        else:
            cfg["controller"]["seed"] = seed
            s = run_simulation(cfg, tmp_path / str(seed), plots=False)["algorithms"]["algorithm1"]
        low.append((s["-75"]["median_dbm"], s["-70"]["median_dbm"]))
    assert np.mean([a for a, _ in low]) < np.mean([b for _, b in low])


def test_trace_is_consistent_with_results(default_run):
    out, _, rows = default_run
    with (out / "trace.csv").open() as f:
        trace = list(csv.DictReader(f))
    trials = {}
    for t in trace:
        assert t["strategy"] == "algorithm1"
        key = (t["threshold_dbm"], t["x_m"], t["y_m"])
        trials[key] = trials.get(key, 0) + 1
        assert t["kept"] == ("0" if t["worse"] == "1" else "1")
    for r in rows:
        if r["strategy"] == "algorithm1":
            assert int(r["trials"]) == trials.get((r["threshold_dbm"], r["x_m"], r["y_m"]), 0)
            assert int(r["trials"]) <= 100


def test_scan_lines_write_what_csv_appender_writes(tmp_path):
    """The fast line formatter shared by simulate and the ue-agent gives CsvAppender's bytes,
    NaN (no ground truth from real hardware) and labels that need quoting included."""
    import math

    from ris_core.records.results import RESULT_COLUMNS, TRACE_COLUMNS, CsvAppender, ScanLines
    from ue_agent import core as ue

    positions = [(0.34, 0.0, 0.0), (0.5123456789, 0.9, -0.1)]
    lines = ScanLines("algorithm1", -60.0, positions)
    trials = [ue.RecordTrial(1, 1, "G1,3", True, -61.25, -60.5, -61.0),
              ue.RecordTrial(1, 2, 'say "x"', False, -59.0, -60.5, math.nan)]
    position = ue.RecordPosition(1, positions[1], -59.0, math.nan, 2)
    with CsvAppender(tmp_path / "t_ref.csv", TRACE_COLUMNS) as ref, CsvAppender(tmp_path / "r_ref.csv", RESULT_COLUMNS) as rref:
        ref.append([["algorithm1", -60.0, t.position_index, *positions[t.position_index], t.trial, t.label, t.worse,
                     t.measured_dbm, t.reference_dbm, t.kept, t.truth_dbm] for t in trials])
        rref.append([[*position.position_m, "algorithm1", -60.0, position.truth_dbm, position.measured_dbm,
                      position.trials]])
    with CsvAppender(tmp_path / "t.csv", TRACE_COLUMNS) as fast, CsvAppender(tmp_path / "r.csv", RESULT_COLUMNS) as rfast:
        fast.append_text("".join(lines.trial_line(t) for t in trials))
        rfast.append_text(lines.position_line(position))
    assert (tmp_path / "t.csv").read_bytes() == (tmp_path / "t_ref.csv").read_bytes()
    assert (tmp_path / "r.csv").read_bytes() == (tmp_path / "r_ref.csv").read_bytes()


# --- a 2-bit board: four phases on a rectangular 16 x 16 RIS --------------------------------------------

FOUR_PHASES = [{"amplitude": 1.0, "phase_deg": p} for p in (0.0, 90.0, 180.0, 270.0)]


@pytest.fixture(scope="module")
def two_bit_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim2bit")
    cache = tmp_path_factory.mktemp("codebook-cache")
    cfg = load_config(None)
    ris = cfg["scenario"]["ris"]
    ris["layout"], ris["alphabet"] = "rectangular-16x16", FOUR_PHASES
    cfg["scenario"]["impairments"].update(amplitude_std_db=1.0, phase_std_deg=30.0, failed_elements=0.05, seed=3)
    cfg["scan"].update(points=[4, 6], step_m=0.12)
    cfg["experiment"].update(algorithms=["all"], thresholds_dbm=[-50.0, -35.0])
    cfg["controller"]["max_trials"] = 20  # the bounds hold whatever the budget; every algorithm still adapts
    cfg["controller"]["codebook"].update(angle_step_deg=2.0, cache_dir=str(cache))
    from ris_testbed import plots

    real_save = plots._save

    def save(fig, path, *args):  # the two figures the test reads are rendered; the rest built only
        if path.stem in RENDERED:
            return real_save(fig, path, *args)
        from ris_testbed.figure_format import figure_path

        plots.plt.close(fig)
        return figure_path(path)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(plots, "_save", save)
        summary = run_simulation(cfg, out, plots=True)
    with (out / "results.csv").open() as f:
        rows = list(csv.DictReader(f))
    return out, summary, rows


RENDERED = ("optimum_map", "gap_cdf")


def test_two_bit_board_has_the_optimum_everywhere_and_nothing_beats_it(two_bit_run):
    out, summary, rows = two_bit_run
    opt = powers(rows, "optimum")
    assert len(opt) == summary["positions"] == 24 and all(np.isfinite(list(opt.values())))
    strategies = {r["strategy"] for r in rows} - {"optimum"}
    assert {"off", "all_on", "mc", "algorithm1", "codebook", "random_max", "adaptive_partition"} <= strategies
    for s in strategies:
        for thr in {r["threshold_dbm"] for r in rows if r["strategy"] == s}:
            got = powers(rows, s, float(thr) if thr else None)
            assert set(got) == set(opt), s
            assert all(got[k] <= opt[k] + 1e-9 for k in opt), (s, thr)
    adapted = False
    for alg, per in summary["algorithms"].items():
        for thr, e in per.items():
            assert e["median_gap_to_optimum_db"] is not None and e["max_excess_over_optimum_db"] <= 1e-9
            adapted |= e["triggered_share"] > 0
    assert adapted, "the thresholds must make the algorithms adapt"
    assert summary["baselines"]["mc"]["median_gap_to_optimum_db"] > 0
    for name in RENDERED:
        assert (out / "figures" / f"{name}.png").stat().st_size > 1000
