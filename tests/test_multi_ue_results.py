"""A several-UE run's summary (issue 30, items 4-5): its per-UE entries and across-UE figures are
ris_core/records/multi_ue.py's, read off the timeline it wrote; each UE's oracle is an exact bound
(no UE's outage below its oracle's, in either mode, at every speed swept: the Bar's third line);
the joint search is reported, labelled as a search, under joint only."""

from __future__ import annotations

import copy
import csv

import numpy as np
import pytest

from ris_core.config import validate_config
from ris_core.model.mobility import Trajectory
from ris_core.records import multi_ue
from ris_core.records.summary import mobile_entry
from ris_testbed.simulate_multi import format_ues, run_multi_simulation

BASE = {
    "scan": {"mode": "continuous", "hold_period_s": 0.01, "points": [5, 4], "speed_m_s": 0.3},
    "experiment": {"thresholds_dbm": [-50.0], "algorithms": ["algorithm1"]},
    "controller": {"max_trials": 20},
    "network": {"require_auth": False},
}
# three crossing paths through the scan area (deploy/multi-ue.yaml's)
PATHS = {"a": [[0.34, 0.0, 0.0], [0.92, 0.9, 0.0]], "b": [[0.92, 0.0, 0.0], [0.34, 0.9, 0.0]],
         "c": [[0.63, 0.9, 0.0], [0.63, 0.0, 0.0]]}


def _cfg(sharing: str, speed_m_s: float) -> dict:
    doc = copy.deepcopy(BASE)
    doc["controller"]["sharing"] = sharing
    doc["ues"] = [{"id": k, "points_m": p, "speed_m_s": speed_m_s} for k, p in PATHS.items()]
    return validate_config(doc)


# --- the records' functions, by hand ------------------------------------------------------------


def test_a_timeline_entry_is_the_one_ue_summarys_figures():
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.001, 0.05, 300))
    p = -55.0 + 6.0 * rng.standard_normal(300)
    arrays = {"t_s": t, "power_dbm": p, "measured_dbm": p, "phase": np.full(300, "hold"), "trial": np.zeros(300),
              "end_s": t[-1] + 0.02}
    one = mobile_entry(arrays, -58.0, 0.3)
    e = multi_ue.ue_entry(p, -58.0, t_s=t, end_s=t[-1] + 0.02)
    assert e["weighting"] == "time"
    assert (e["outage"], e["median_dbm"], e["p10_dbm"]) == (one["outage"], one["median_dbm"], one["p10_dbm"])
    # by hand: 0.1 s below of 0.4 s
    e = multi_ue.ue_entry([-50.0, -70.0, -50.0], -60.0, t_s=[0.0, 0.1, 0.2], end_s=0.4)
    assert e["outage"] == 0.25
    assert multi_ue.ue_entry([-50.0, -70.0, -50.0], -60.0)["outage"] == pytest.approx(1 / 3, abs=1e-6)


def test_any_ue_outage_is_the_union_of_the_ues_outages_by_hand():
    # UE x below over [1, 2), UE y below over [1.5, 3): some UE below over [1, 3) of [0, 4)
    x = ([0.0, 1.0, 2.0], [-50.0, -70.0, -50.0], -60.0, 4.0)
    y = ([0.0, 1.5, 3.0], [-50.0, -70.0, -50.0], -60.0, 4.0)
    assert multi_ue.any_ue_outage({"x": x, "y": y}) == 0.5
    assert multi_ue.any_ue_outage({"x": x}) == 0.25
    # y on its path over [1, 3) only, below over [1.5, 3): some UE below over [1, 3) of [0, 4)
    y_short = ([1.0, 1.5], [-50.0, -70.0], -60.0, 3.0)
    assert multi_ue.any_ue_outage({"x": x, "y": y_short}) == 0.5
    # a UE that arrived early is no longer in outage: x below from 2 on, its path ends at 2.5 of 4
    x_early = ([0.0, 2.0], [-50.0, -70.0], -60.0, 2.5)
    y_ok = ([0.0], [-50.0], -60.0, 4.0)
    assert multi_ue.any_ue_outage({"x": x_early, "y": y_ok}) == 0.125
    assert multi_ue.any_ue_outage({}) is None


def test_across_ues_weakest_fairness_and_share():
    entries = {"p": {"outage": 0.1, "median_dbm": -50.0}, "q": {"outage": 0.3, "median_dbm": -60.0}}
    a = multi_ue.across_ues(entries, share=0.05)
    assert (a["ue_count"], a["weakest_ue_outage"], a["weakest_ue"], a["switching_share"]) == (2, 0.3, "q", 0.05)
    assert a["jain_fairness"] == round(multi_ue.jain_index([1e-5, 1e-6]), 6)


# --- the run's summary --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    out = {}
    for sharing in ("joint", "time_shared"):
        for speed in (0.3, 1.0):
            d = tmp_path_factory.mktemp(f"{sharing}-{speed}")
            out[sharing, speed] = (d, run_multi_simulation(_cfg(sharing, speed), d, algorithms=["algorithm1"]))
    return out


@pytest.mark.parametrize("sharing", ["joint", "time_shared"])
@pytest.mark.parametrize("speed", [0.3, 1.0])
def test_no_ue_outage_below_its_oracle_in_either_mode_at_every_speed(runs, sharing, speed):
    exp = runs[sharing, speed][1]["ues"]["algorithms"]["algorithm1"]["-50"]
    per, across, bounds = exp["per_ue"], exp["across"], exp["bounds"]
    assert any(e["oracle"]["outage"] > 0.01 for e in per.values())  # the threshold makes the bound bite
    for e in per.values():
        assert e["outage"] >= e["oracle"]["outage"]
        assert e["median_dbm"] <= e["oracle"]["median_dbm"] and e["p10_dbm"] <= e["oracle"]["p10_dbm"]
    assert across["weakest_ue_outage"] >= bounds["oracle"]["weakest_ue_outage"]
    assert across["any_ue_outage"] >= bounds["bound"]["any_ue_outage"]
    # joint has the search beside it, labelled as one; time_shared's bound is each UE's own optimum
    assert ("search" in bounds) == (sharing == "joint")
    if sharing == "joint":
        found = bounds["search"]
        assert "not an optimum" in found["label"] and set(found["per_ue"]) == set(PATHS)
        assert found["any_ue_outage"] >= bounds["bound"]["any_ue_outage"] - 0.02  # a coarser grid


def test_the_summary_is_the_records_functions_on_the_timeline(runs):
    d, summary = runs["time_shared", 0.3]
    with open(d / "timeline.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["strategy"] == "algorithm1"]
    exp = summary["ues"]["algorithms"]["algorithm1"]["-50"]
    for ue, e in exp["per_ue"].items():
        mine = [r for r in rows if r["ue_id"] == ue]
        t = np.array([float(r["t_s"]) for r in mine])
        p = np.array([float(r["power_dbm"]) for r in mine])
        end = Trajectory.along(PATHS[ue], 0.3).duration_s
        again = multi_ue.ue_entry(p, -50.0, t_s=t, trials=np.array([r["phase"] == "trial" for r in mine]), end_s=end)
        assert again == {k: v for k, v in e.items() if k not in ("speed_m_s", "adaptations", "oracle")}
        assert e["weighting"] == "time"
    counters = exp["across"]["sharing"]
    assert counters["switches"] > 0
    assert exp["across"]["switching_share"] == round(counters["switching_s"] / (counters["slots"] * 0.1), 6)
    assert {k: exp["across"][k] for k in ("weakest_ue_outage", "jain_fairness")} == {
        k: v for k, v in multi_ue.across_ues(exp["per_ue"]).items() if k in ("weakest_ue_outage", "jain_fairness")}
    assert runs["joint", 0.3][1]["ues"]["algorithms"]["algorithm1"]["-50"]["across"]["switching_share"] == 0.0


def test_the_console_shows_the_records_table_and_the_bounds(runs):
    text = format_ues(runs["joint", 0.3][1])
    assert "weakest UE's outage" in text and "Jain's fairness of the median powers" in text
    assert text.count("\na ") + text.count("\nb ") + text.count("\nc ") == 3
    assert "bounds: oracles" in text and "joint search (a search, not an optimum" in text


# --- experiment.ues_counts and experiment.sharing_modes -------------------------------------------


def test_a_sweep_runs_the_first_n_ues_under_each_sharing_each_in_its_own_directory(tmp_path):
    import json

    from ris_testbed.simulate_multi import format_sweep, sweep_points

    doc = copy.deepcopy(BASE)
    doc["experiment"].update(ues_counts=[1, 2], sharing_modes=["joint", "time_shared"])
    doc["ues"] = [{"id": k, "points_m": p} for k, p in PATHS.items()]
    cfg = validate_config(doc)
    assert sweep_points(cfg) == [(1, "joint"), (1, "time_shared"), (2, "joint"), (2, "time_shared")]
    summary = run_multi_simulation(cfg, tmp_path, algorithms=["algorithm1"])
    points = summary["ues_sweep"]["points"]
    assert [(p["ue_count"], p["sharing"], p["ids"]) for p in points] == [
        (1, "joint", ["a"]), (1, "time_shared", ["a"]), (2, "joint", ["a", "b"]), (2, "time_shared", ["a", "b"])]
    for p in points:
        one = json.loads((tmp_path / p["dir"] / "summary.json").read_text())
        assert one["ues"]["sharing"] == p["sharing"] and one["ues"]["ids"] == p["ids"]
        assert p["algorithms"]["algorithm1"]["-50"]["across"] == {
            k: v for k, v in one["ues"]["algorithms"]["algorithm1"]["-50"]["across"].items() if k != "sharing"}
    # one UE: both modes are the one UE's loop, the same outage
    first = [p["algorithms"]["algorithm1"]["-50"]["across"]["weakest_ue_outage"] for p in points[:2]]
    assert first[0] == first[1]
    text = format_sweep(summary)
    assert len([line for line in text.splitlines() if "algorithm1" in line]) == 4
    # without the keys: one point, every UE, controller.sharing, one run directory
    assert sweep_points(validate_config({**copy.deepcopy(BASE), "ues": doc["ues"]})) == [(3, "joint")]


@pytest.mark.parametrize("experiment, ues, words", [
    ({"ues_counts": [4]}, 3, "experiment.ues_counts: 4 UEs, but ues: lists 3"),
    ({"ues_counts": [0]}, 3, "experiment.ues_counts"),
    ({"sharing_modes": ["round_robin"]}, 3, "experiment.sharing_modes"),
    ({"ues_counts": [1]}, 0, "needs a ues: list"),
])
def test_bad_sweep_keys_are_one_line(experiment, ues, words):
    from ris_core.errors import ConfigError

    doc = copy.deepcopy(BASE)
    doc["experiment"].update(experiment)
    if ues:
        doc["ues"] = [{"id": k, "points_m": p} for k, p in list(PATHS.items())[:ues]]
    with pytest.raises(ConfigError) as err:
        validate_config(doc)
    assert words in str(err.value) and "\n" not in str(err.value)


# --- the README's table (the Bar's fourth line) --------------------------------------------------


def test_the_readme_tables_come_from_the_committed_rows_and_no_row_beats_its_bound():
    from pathlib import Path

    from ris_testbed.multi_ue_sweep import THRESHOLDS_DBM, read_rows, table

    root = Path(__file__).resolve().parents[1]
    rows = read_rows(root / "docs" / "data" / "multi_ue_sweep_rows.csv")
    assert rows, "the sweep's rows are committed with the README table"
    # the grid the README names: N = 1, 2, 4, 8, both modes, seeds 1-4, both thresholds
    assert {(int(r["ue_count"]), r["sharing"], int(r["seed"]), float(r["threshold_dbm"])) for r in rows} == {
        (n, m, s, t) for n in (1, 2, 4, 8) for m in ("joint", "time_shared") for s in (1, 2, 3, 4)
        for t in THRESHOLDS_DBM}
    for r in rows:
        if r["kind"] == "ue":
            assert float(r["outage"]) >= float(r["oracle_outage"]), r
        else:
            assert float(r["weakest_ue_outage"]) >= float(r["oracle_weakest_ue_outage"]), r
            assert float(r["any_ue_outage"]) >= float(r["bound_any_ue_outage"]), r
            assert (r["search_weakest_ue_outage"] != "") == (r["sharing"] == "joint"), r
    readme = (root / "README.md").read_text()
    for thr in THRESHOLDS_DBM:
        assert table(rows, thr) in readme


# --- campaigns: the UE count and the sharing mode as grid keys ------------------------------------


def test_a_campaign_grids_the_ue_count_and_the_sharing_mode(tmp_path):
    from ris_core.errors import ConfigError
    from ris_testbed.campaign.aggregate import statistics
    from ris_testbed.campaign.grid import expand
    from ris_testbed.campaign.point import grid_cell, point_table, run_point

    base = copy.deepcopy(BASE)
    base["ues"] = [{"id": k, "points_m": p} for k, p in PATHS.items()]
    base = validate_config(base)
    grid = {"experiment.ues_counts": [[1], [2]], "controller.sharing": ["joint", "time_shared"]}
    points = expand(base, grid, "grid.yaml")
    assert [(p.values["experiment.ues_counts"], p.values["controller.sharing"]) for p in points] == [
        ([1], "joint"), ([1], "time_shared"), ([2], "joint"), ([2], "time_shared")]
    rows = []
    for p in points:
        summary = run_point(copy.deepcopy(p.cfg))
        table = point_table(p.hash, p.values, summary, p.cfg).to_pylist()
        exp = summary["ues"]["algorithms"]["algorithm1"]["-50"]
        across = [r for r in table if r["kind"] == "ues"]
        assert len(across) == 1 and across[0]["weakest_ue_outage"] == exp["across"]["weakest_ue_outage"]
        assert across[0]["oracle_weakest_ue_outage"] == exp["bounds"]["oracle"]["weakest_ue_outage"]
        assert (across[0]["search_weakest_ue_outage"] is None) == (p.values["controller.sharing"] == "time_shared")
        ues = {r["strategy"]: r for r in table if r["kind"] == "ue"}
        assert set(ues) == {f"{n}@{u}" for u in summary["ues"]["ids"] for n in ("algorithm1", "oracle")}
        for u in summary["ues"]["ids"]:
            assert ues[f"algorithm1@{u}"]["outage"] == exp["per_ue"][u]["outage"]
            assert ues[f"algorithm1@{u}"]["outage"] >= ues[f"oracle@{u}"]["outage"]
        rows += [{**r, **{k: grid_cell(v) for k, v in p.values.items()}} for r in table]
    stats = statistics(rows, list(grid), None)
    weakest = [s for s in stats if s["metric"] == "weakest_ue_outage"]
    assert len(weakest) == 4 and all(s["n"] == 1 for s in weakest)
    # a point that would itself sweep: one line
    with pytest.raises(ConfigError) as err:
        expand(base, {"experiment.ues_counts": [[1, 2]]}, "grid.yaml")
    assert "a campaign point runs one N and one sharing" in str(err.value) and "\n" not in str(err.value)
