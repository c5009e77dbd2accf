"""The feedback algorithms beyond Algorithm 1 (codebook, random_max, adaptive_partition), no sockets."""

import copy
import csv
import itertools
import json

import numpy as np
import pytest

from channel_emulator.core import EmulatorCore
from channel_emulator.sounder import EmulatedSounder
from ris_controller import core as ctl
from ris_controller.algorithms import AlgorithmContext, available_algorithms, create_algorithm
from ris_controller.algorithms import adaptive_partition as ap
from ris_controller.algorithms import codebook as cb
from ris_controller.core import build_controller
from ris_core.config import DEFAULTS, load_config, validate_config
from ris_core.errors import ConfigError
from ris_core.model.optimum import optimum_states
from ris_core.model.scan import scan_positions
from ris_core.model.signal_model import SignalModel, layout_from_config, lin_to_db
from ris_testbed.simulate import algorithms_of, run_closed_loop, run_simulation
from ue_agent import core as ue

import shared_runs

ALGORITHMS = ["algorithm1", "codebook", "random_max", "adaptive_partition"]
IMPAIRED = {"amplitude_std_db": 1.0, "phase_std_deg": 30.0, "failed_elements": 0.05, "seed": 0}


@pytest.fixture(autouse=True)
def _cache_in_tmp(tmp_path_factory, monkeypatch):
    # never write codebooks to the user's home from the test suite
    monkeypatch.setenv("RIS_TESTBED_CACHE", str(tmp_path_factory.getbasetemp() / "codebook-cache"))


class NoiseFreeSounder:
    """Readings equal to the model power: every bit is right."""

    def __init__(self, noise_mw):
        self.noise_mw = noise_mw

    def readings_dbm(self, signal_mw, position_index, measurement_index, n):
        return np.full(n, 10 * np.log10(signal_mw + self.noise_mw))


def small_cfg(layout="hexagonal-127", impairments=None, controller=None):
    """A 3 x 4 scan at 15 cm and a 2 deg codebook: a few seconds at most per closed loop."""
    cfg = copy.deepcopy(DEFAULTS)
    cfg["scan"].update(points=[3, 4], step_m=0.15)
    cfg["scenario"]["ris"]["layout"] = layout
    cfg["controller"]["codebook"]["angle_step_deg"] = 2.0
    if impairments:
        cfg["scenario"]["impairments"].update(impairments)
    for key, value in (controller or {}).items():
        if isinstance(value, dict):
            cfg["controller"][key].update(value)
        else:
            cfg["controller"][key] = value
    return validate_config(cfg)


def run(cfg, threshold, algorithm, sounder=None):
    layout = layout_from_config(cfg)
    model = SignalModel.from_config(cfg, layout=layout)
    positions = scan_positions(cfg)
    v = model.element_phasors(positions)
    controller = build_controller(cfg, layout, algorithm=algorithm)
    ue_core = ue.UeCore(positions, threshold, cfg["scan"]["repeats"])
    trials, records = [], []
    sounder = sounder or NoiseFreeSounder(model.noise_mw)
    run_closed_loop(controller, ue_core, EmulatorCore(model, sounder), v, on_trial=trials.append, on_position=records.append)
    return trials, records, controller, model, v


def optimum_dbm(model, v):
    _, h = optimum_states(v, model.state_coefficients())
    return lin_to_db(model.signal_mw_from_h(h) + model.noise_mw)


# --- registry and the experiment list ----------------------------------------------------------------


def test_registry_and_all_expansion():
    assert set(ALGORITHMS) <= set(available_algorithms())
    cfg = load_config(None)
    assert cfg["experiment"]["algorithms"] == ["all"]
    assert algorithms_of(cfg) == available_algorithms()
    cfg["experiment"]["algorithms"] = ["codebook", "all", "codebook"]
    names = algorithms_of(cfg)
    assert names[0] == "codebook" and len(names) == len(set(names)) == len(available_algorithms())
    cfg["experiment"]["algorithms"] = ["codebok"]
    with pytest.raises(ConfigError, match="experiment.algorithms: unknown algorithm 'codebok'"):
        algorithms_of(cfg)


# --- behaviour every algorithm must have ---------------------------------------------------------------


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_budget_is_respected(algorithm):
    cfg = small_cfg(controller={"max_trials": 7})
    trials, records, controller, _, _ = run(cfg, -30.0, algorithm)  # every position triggers
    per_pos = {}
    for t in trials:
        per_pos[t.position_index] = per_pos.get(t.position_index, 0) + 1
    assert len(per_pos) == len(records)
    assert all(r.trials == per_pos[r.position_index] == 7 for r in records)
    assert controller.counters.trials == 7 * len(records)


@pytest.mark.parametrize("states", [2, 4])
@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_noise_free_worse_candidate_never_replaces_the_champion(algorithm, states):
    cfg = small_cfg(controller={"max_trials": 40}, impairments=IMPAIRED)
    if states == 4:  # a 2-bit board: its optimum is higher, so is the threshold that triggers
        cfg["scenario"]["ris"]["alphabet"] = FOUR_PHASES
        cfg = validate_config(cfg)
    trials, records, _, _, _ = run(cfg, -45.0 if states == 2 else -40.0, algorithm)
    assert trials, "the threshold must trigger adaptations"
    by_pos = {}
    for t in trials:
        by_pos.setdefault(t.position_index, []).append(t)
    for pos, ts in by_pos.items():
        champion = ts[0].reference_dbm  # noise-free: the trigger reading is the model power
        for t in ts:
            assert t.worse == (t.truth_dbm < champion)
            if t.kept:
                assert t.truth_dbm >= champion
                champion = t.truth_dbm
        final = next(r for r in records if r.position_index == pos)
        assert final.truth_dbm == pytest.approx(champion)  # the RIS ends on the champion


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_deterministic_for_a_seed(algorithm):
    cfg = small_cfg(controller={"max_trials": 20})
    noise = EmulatedSounder(1e-9, 16, 2)
    a, ra, _, _, _ = run(cfg, -50.0, algorithm, noise)
    b, rb, _, _, _ = run(cfg, -50.0, algorithm, EmulatedSounder(1e-9, 16, 2))
    assert a == b and ra == rb
    if algorithm in ("random_max", "adaptive_partition"):  # the seed drives their candidates
        c, _, _, _, _ = run(small_cfg(controller={"max_trials": 20, "seed": 9}), -50.0, algorithm, noise)
        assert [t.truth_dbm for t in c] != [t.truth_dbm for t in a]


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_state_survives_a_restart_as_json(algorithm):
    cfg = small_cfg(controller={"max_trials": 15})
    _, _, controller, _, _ = run(cfg, -45.0, algorithm)
    snap = json.loads(json.dumps(controller.snapshot()))
    fresh = build_controller(cfg, layout_from_config(cfg), algorithm=algorithm)
    fresh.restore(snap)
    assert fresh.algorithm.state() == controller.algorithm.state()
    assert np.array_equal(fresh.kept, controller.kept)


# --- random_max ---------------------------------------------------------------------------------------


def test_random_max_proposes_fresh_random_configurations_not_flips():
    cfg = small_cfg()
    layout = layout_from_config(cfg)
    alg = create_algorithm("random_max", AlgorithmContext(layout, 2, np.random.default_rng(3), cfg), cfg["controller"])
    kept = np.zeros(layout.num_elements, dtype=np.uint8)
    alg.begin(kept)
    props = np.array([alg.propose(kept, i + 1)[0] for i in range(400)])
    # independent of the kept configuration, each element on about half the time
    assert len({p.tobytes() for p in props}) == 400
    assert np.all(np.abs(props.mean(axis=0) - 0.5) < 0.15)
    assert alg.propose(kept, 7)[1] == "R7"


# --- adaptive_partition --------------------------------------------------------------------------------


def test_partition_subset_size_follows_the_one_fifth_rule():
    cfg = small_cfg(controller={"partition": {"initial_fraction": 0.25}})
    layout = layout_from_config(cfg)
    alg = create_algorithm("adaptive_partition", AlgorithmContext(layout, 2, np.random.default_rng(0), cfg), cfg["controller"])
    kept = np.zeros(layout.num_elements, dtype=np.uint8)
    alg.begin(kept)
    assert round(alg.k) == round(0.25 * layout.num_elements)
    states, label = alg.propose(kept, 1)
    assert int(np.sum(states != kept)) == round(alg.k) and label == f"P{round(alg.k)}"
    k0 = alg.k
    alg.observe(True)
    assert alg.k == pytest.approx(k0 * ap.GROW**-0.25)
    alg.observe(False)
    assert alg.k == pytest.approx(k0 * ap.GROW**0.75)
    alg.begin(kept)
    for worse in (True, True, True, True, False):  # one success in five: stationary
        alg.observe(worse)
    assert alg.k == pytest.approx(k0)
    for _ in range(200):
        alg.observe(True)
    assert alg.k == 1.0 and int(np.sum(alg.propose(kept, 2)[0] != kept)) == 1
    for _ in range(50):
        alg.observe(False)
    assert alg.k == layout.num_elements // 2
    alg.begin(kept)  # a new adaptation starts coarse again
    assert alg.k == pytest.approx(k0)


# --- codebook: construction and cache -------------------------------------------------------------------


def test_codewords_are_the_brute_force_optimum_of_their_candidate():
    cfg = small_cfg(layout="hexagonal-7")
    layout = layout_from_config(cfg)
    book = cb.load_codebook(cfg, layout, disk=False)
    model = cb.belief_model(cfg, layout)
    g = model.state_coefficients()
    every = np.array(list(itertools.product(range(2), repeat=7)))
    flat = book.states.reshape(-1, 7)
    pick = np.random.default_rng(1).choice(len(flat), 25, replace=False)
    v = model.element_phasors(book.grid.positions_m()[pick])
    brute = np.abs(v @ g[np.arange(7)[None], every].T).max(axis=1)
    got = np.abs(np.sum(v * g[np.arange(7)[None], flat[pick]], axis=1))
    assert got == pytest.approx(brute, rel=1e-9)


def test_grid_spans_the_scan_area_with_the_configured_steps():
    cfg = small_cfg()
    grid = cb.codebook_grid(cfg)
    pos = scan_positions(cfg)
    az = np.degrees(np.arctan2(pos[:, 1], pos[:, 0]))
    r = np.linalg.norm(pos, axis=1)
    assert grid.azimuths_deg.min() <= az.min() and grid.azimuths_deg.max() >= az.max()
    assert grid.ranges_m.min() <= r.min() and grid.ranges_m.max() >= r.max()
    assert np.allclose(np.diff(grid.azimuths_deg), 2.0) and np.allclose(np.diff(grid.elevations_deg), 2.0)
    assert len(grid.ranges_m) == cfg["controller"]["codebook"]["range_points"]
    assert grid.positions_m().shape == (grid.size, 3)


@pytest.mark.parametrize("region", [[[0.3, 0.9], [0.0, 0.9]], [[-0.1, 0.9], [0.0, 0.9], [0.0, 0.0]], [[0.9, 0.3], [0, 1], [0, 0]]])
def test_bad_region_is_a_config_error(region):
    cfg = small_cfg(controller={"codebook": {"region_m": region}})
    with pytest.raises(ConfigError, match="controller.codebook"):
        cb.codebook_grid(cfg)


def test_codebook_cache_miss_disk_hit_memory_hit(tmp_path):
    cfg = small_cfg(layout="hexagonal-37")
    layout = layout_from_config(cfg)
    cb.clear_memo()
    first = cb.load_codebook(cfg, layout, cache_dir=tmp_path)
    assert first.source == "built"
    files = list(tmp_path.glob("codebook-*.npz"))
    assert len(files) == 1 and first.key[:24] in files[0].name
    assert cb.load_codebook(cfg, layout, cache_dir=tmp_path).source == "memory"
    cb.clear_memo()
    again = cb.load_codebook(cfg, layout, cache_dir=tmp_path)
    assert again.source == "disk" and np.array_equal(again.states, first.states)
    # a damaged file is rebuilt, not trusted
    cb.clear_memo()
    files[0].write_bytes(b"not a zip")
    assert cb.load_codebook(cfg, layout, cache_dir=tmp_path).source == "built"
    cb.clear_memo()
    assert cb.load_codebook(cfg, layout, cache_dir=tmp_path).source == "disk"


def test_cache_key_follows_what_the_codewords_depend_on(tmp_path):
    base = small_cfg(layout="hexagonal-37")
    layout = layout_from_config(base)

    def key(cfg):
        return cb.codebook_key(cb.belief_model(cfg, layout), cb.codebook_grid(cfg))

    k0 = key(base)
    # parameters that only scale h leave the optimum, and the key, unchanged
    for section, change in (("scenario", {"noise_dbm": -80.0}), ("bs", {"power_dbm": 20.0}), ("impairments", IMPAIRED)):
        cfg = copy.deepcopy(base)
        (cfg["scenario"] if section == "scenario" else cfg["scenario"][section]).update(change)
        assert key(cfg) == k0, change
    cfg = copy.deepcopy(base)
    cfg["scenario"]["bs"]["position_m"] = [1.5, -1.0, 0.0]
    moved = copy.deepcopy(base)
    moved["controller"]["bs_offset_m"] = [0.0, 0.09, 0.0]
    assert key(cfg) != k0 and key(moved) == key(cfg)  # the believed BS position is what counts
    for change in ({"scenario": {"frequency_hz": 24.0e9}}, {"angle_step_deg": 1.0}):
        c = copy.deepcopy(base)
        if "scenario" in change:
            c["scenario"].update(change["scenario"])
        else:
            c["controller"]["codebook"].update(change)
        assert key(c) != k0
    cb.clear_memo()
    cb.load_codebook(base, layout, cache_dir=tmp_path)
    cb.clear_memo()
    assert cb.load_codebook(moved, layout, cache_dir=tmp_path).source == "built"  # a miss
    assert len(list(tmp_path.glob("codebook-*.npz"))) == 2


def test_disk_cache_can_be_switched_off(tmp_path):
    cfg = small_cfg(layout="hexagonal-19", controller={"codebook": {"disk_cache": False, "cache_dir": str(tmp_path)}})
    cb.clear_memo()
    assert cb.load_codebook(cfg, layout_from_config(cfg)).source == "built"
    assert not list(tmp_path.iterdir())


FOUR_PHASES = [{"amplitude": 1.0, "phase_deg": p} for p in (0.0, 90.0, 180.0, 270.0)]


def four_phase(cfg):
    cfg["scenario"]["ris"]["alphabet"] = FOUR_PHASES
    return validate_config(cfg)


def test_multi_state_codewords_are_the_brute_force_optimum_of_their_candidate():
    cfg = four_phase(small_cfg(layout="hexagonal-7"))
    layout = layout_from_config(cfg)
    book = cb.load_codebook(cfg, layout, disk=False)
    model = cb.belief_model(cfg, layout)
    g = model.state_coefficients()
    every = np.array(list(itertools.product(range(4), repeat=7)))
    flat = book.states.reshape(-1, 7)
    assert flat.max() == 3  # the codewords use all four states
    pick = np.arange(0, len(flat), max(1, len(flat) // 20))
    v = model.element_phasors(book.grid.positions_m()[pick])
    brute = np.abs(v @ g[np.arange(7)[None], every].T).max(axis=1)
    got = np.abs(np.sum(v * g[np.arange(7)[None], flat[pick]], axis=1))
    assert got == pytest.approx(brute, rel=1e-9)


def test_four_state_marginal_refinement_moves_one_element_to_its_runner_up():
    cfg = four_phase(small_cfg(impairments=IMPAIRED))
    layout = layout_from_config(cfg)
    alg = create_algorithm("codebook", AlgorithmContext(layout, 4, np.random.default_rng(0), cfg), cfg["controller"])
    idx = (0, alg.shape[1] // 2, alg.shape[2] // 2)
    moves = alg._marginal_moves(idx)
    assert len(moves) == layout.num_elements  # no impairments in the belief: every element can move
    codeword = alg.codebook.states[idx]
    # a quarter turn of phase separates neighbouring states: the runner-up is one state away
    assert all(a != codeword[e] and (a - int(codeword[e])) % 4 in (1, 3) for _, e, a in moves)
    # the nearest to a breakpoint first: a phase error of that many radians makes the runner-up win
    v = alg.model.element_phasors(alg.grid.positions_m(idx))[0]
    g = alg.model.state_coefficients()
    h = np.sum(v * g[np.arange(len(v)), codeword])
    margin = [abs(np.angle((g[e, a] - g[e, codeword[e]]) * v[e] / h)) - np.pi / 2 for _, e, a in moves]
    assert np.all(np.diff(margin) >= -1e-12) and margin[0] >= -1e-12


def test_four_state_codebook_refinement_recovers_impairment_loss():
    gaps = {}
    for refine in ("marginal", "none"):
        cfg = four_phase(small_cfg(impairments=IMPAIRED, controller={"codebook": {"refine": refine}}))
        _, records, _, model, v = run(cfg, -30.0, "codebook")
        got = np.array([r.truth_dbm for r in sorted(records, key=lambda r: r.position_index)])
        gaps[refine] = optimum_dbm(model, v) - got
    assert np.all(gaps["marginal"] >= -1e-9) and np.all(gaps["none"] >= -1e-9)
    assert np.median(gaps["none"]) > 0.3
    assert np.median(gaps["marginal"]) <= 0.5 * np.median(gaps["none"])


# --- algorithm1 with more than two states -----------------------------------------------------------------


@pytest.mark.parametrize("k", [3, 4])
def test_algorithm1_k_state_switch_moves_the_subgroup_one_state_on(k):
    cfg = small_cfg(layout="rectangular-4x4")
    layout = layout_from_config(cfg)
    alg = create_algorithm("algorithm1", AlgorithmContext(layout, k, np.random.default_rng(0), cfg), cfg["controller"])
    subgroups = layout.subgroup_masks()
    kept = np.random.default_rng(k).integers(0, k, layout.num_elements).astype(np.uint8)
    alg.begin(kept)
    for t, (name, mask) in enumerate(subgroups + subgroups[:2], start=1):  # the order cycles
        cand, label = alg.propose(kept, t)
        assert label == name
        assert np.array_equal(cand[mask], (kept[mask] + 1) % k) and np.array_equal(cand[~mask], kept[~mask])
        kept = cand  # kept: the next visit moves the subgroup on again, through all K states
    assert alg.state() == {"cursor": 2}


def test_algorithm1_two_states_is_the_paper_toggle():
    cfg = small_cfg(layout="rectangular-4x4")
    layout = layout_from_config(cfg)
    alg = create_algorithm("algorithm1", AlgorithmContext(layout, 2, np.random.default_rng(0), cfg), cfg["controller"])
    kept = np.random.default_rng(1).integers(0, 2, layout.num_elements).astype(np.uint8)
    alg.begin(kept)
    for (name, mask), t in zip(layout.subgroup_masks(), range(1, 9)):
        cand, label = alg.propose(kept, t)
        assert label == name and np.array_equal(cand, np.where(mask, 1 - kept, kept))


# --- codebook: the tournament -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "over, bound_db",
    [
        ({}, 0.5),
        ({"impairments": IMPAIRED}, 1.0),
        ({"impairments": IMPAIRED, "controller": {"bs_offset_m": [0.0, 0.0, 0.05]}}, 1.0),
    ],
)
def test_codebook_lands_near_the_optimum_without_knowing_the_position(over, bound_db):
    cfg = small_cfg(**over)
    trials, records, _, model, v = run(cfg, -30.0, "codebook")  # every position adapts
    opt = optimum_dbm(model, v)
    gap = opt - np.array([r.truth_dbm for r in sorted(records, key=lambda r: r.position_index)])
    assert np.all(gap >= -1e-9)
    assert np.median(gap) <= bound_db and np.max(gap) <= 3 * bound_db


def test_codebook_tournament_finds_the_best_codeword():
    """Noise-free, no impairments, no refinement: the search (coarse pass, then pattern search)
    must end on the best codeword of the whole codebook, found here by brute force."""
    cfg = small_cfg(controller={"codebook": {"refine": "none"}})
    cfg["scan"].update(points=[6, 8], step_m=0.08)
    _, records, controller, model, v = run(cfg, -30.0, "codebook")
    flat = controller.algorithm.codebook.states.reshape(-1, model.m)
    g = model.state_coefficients()
    best = lin_to_db(model.signal_mw_from_h(np.abs(v @ g[np.arange(model.m)[None], flat].T).max(axis=1)) + model.noise_mw)
    got = np.array([r.truth_dbm for r in sorted(records, key=lambda r: r.position_index)])
    assert np.median(best - got) <= 0.01 and np.percentile(best - got, 90) <= 0.1
    assert all(r.trials < 100 for r in records)  # the search alone stops well inside the budget


def test_marginal_refinement_recovers_most_of_the_impairment_loss():
    gaps = {}
    for refine in ("marginal", "none"):
        cfg = small_cfg(impairments=IMPAIRED, controller={"codebook": {"refine": refine}})
        _, records, _, model, v = run(cfg, -30.0, "codebook")
        got = np.array([r.truth_dbm for r in sorted(records, key=lambda r: r.position_index)])
        gaps[refine] = float(np.median(optimum_dbm(model, v) - got))
    # the codewords are built without the impairments, so alone they stay a fraction of a dB off
    assert gaps["none"] > 0.3
    assert gaps["marginal"] <= 0.5 * gaps["none"]


def test_codebook_tries_the_remembered_direction_first():
    cfg = small_cfg(controller={"max_trials": 40})
    trials, _, controller, _, _ = run(cfg, -30.0, "codebook")
    alg = controller.algorithm
    grid = alg.grid
    coarse = cfg["controller"]["codebook"]["coarse_step_deg"]
    for pos in range(1, 4):
        prev_champion = None
        for t in (t for t in trials if t.position_index == pos - 1):
            if t.kept and t.label.startswith("cw"):
                prev_champion = t.label
        first = next(t for t in trials if t.position_index == pos)
        assert first.label.startswith("cw")
        if prev_champion is not None:  # the coarse pass starts at (or next to) the last champion
            az_prev = float(prev_champion.split("az")[1].split()[0])
            az_first = float(first.label.split("az")[1].split()[0])
            assert abs(az_first - az_prev) <= coarse + 1e-9
    assert alg.center is not None and all(0 <= i < n for i, n in zip(alg.center, grid.shape))
    # a memory from another codebook is ignored
    other = build_controller(cfg, layout_from_config(cfg), algorithm="codebook").algorithm
    other.restore({"center": list(alg.center), "key": "0" * 16})
    assert other.center is None


def test_codebook_refine_none_stops_early_with_exhausted():
    cfg = small_cfg(controller={"codebook": {"refine": "none"}})
    c = build_controller(cfg, layout_from_config(cfg), algorithm="codebook")
    tried = [c.start()[0].states]
    acts = c.handle(ctl.AdaptationRequested(1))
    n = 0
    while not isinstance(acts[-1], ctl.EndAdaptation):
        n += 1
        tried.append(acts[0].states)
        acts = c.handle(ctl.BitReceived(1, n, worse=True))  # nothing ever wins
    assert acts[-1].reason == ctl.FinishReason.EXHAUSTED and acts[-1].trials == n < 100
    # no configuration is tried twice (nor the kept one), and the RIS ends on the kept one
    assert len({t.tobytes() for t in tried}) == len(tried)
    assert np.array_equal(acts[0].states, tried[0])


# --- simulate: every algorithm, with impairments and a misplaced BS ---------------------------------------


def test_simulate_compares_every_algorithm_under_impairments_and_bs_error(tmp_path):
    cfg = small_cfg(impairments=IMPAIRED, controller={"bs_offset_m": [0.05, 0.0, 0.0], "max_trials": 30})
    cfg["experiment"]["thresholds_dbm"] = [-60.0, -45.0]
    summary = run_simulation(cfg, tmp_path, plots=False)
    with (tmp_path / "results.csv").open() as f:
        rows = list(csv.DictReader(f))
    opt = {(r["x_m"], r["y_m"]): float(r["power_dbm"]) for r in rows if r["strategy"] == "optimum"}
    seen = set()
    for r in rows:
        if r["threshold_dbm"]:
            seen.add((r["strategy"], float(r["threshold_dbm"])))
            assert float(r["power_dbm"]) <= opt[(r["x_m"], r["y_m"])] + 1e-6
            assert int(r["trials"]) <= 30
    assert seen == {(a, t) for a in available_algorithms() for t in (-60.0, -45.0)}
    assert set(summary["algorithms"]) == set(available_algorithms())
    e = summary["algorithms"]["codebook"]["-45"]
    assert e["median_gap_adapted_db"] is not None and e["max_excess_over_optimum_db"] <= 1e-6


# --- the targets on the full default scenario (one module-scoped run) -------------------------------------


@pytest.fixture(scope="module")
def default_runs(tmp_path_factory):
    out = {}
    for name, imp in (("clean", None), ("impaired", IMPAIRED)):
        cfg = load_config(None)
        cfg["experiment"]["thresholds_dbm"] = [-60.0]
        cfg["experiment"]["algorithms"] = ["codebook"]
        if imp:
            cfg["scenario"]["impairments"] = dict(imp)
        cfg["controller"]["codebook"]["cache_dir"] = str(tmp_path_factory.mktemp("cb"))
        out[name] = run_simulation(cfg, tmp_path_factory.mktemp(name), plots=False)
    # Algorithm 1 on the clean scenario is the paper's run, shared with tests/test_simulate.py: each
    # scan starts from its own seeded state, so its -60 dBm entry is the one a run of its own gives
    _, paper = shared_runs.paper_run(tmp_path_factory)
    assert paper["baselines"] == out["clean"]["baselines"]  # the same scenario, the same optimum
    out["clean"]["algorithms"]["algorithm1"] = {"-60": paper["algorithms"]["algorithm1"]["-60"]}
    return out


def test_default_scenario_codebook_targets(default_runs):
    clean = default_runs["clean"]["algorithms"]
    cbk, alg1 = clean["codebook"]["-60"], clean["algorithm1"]["-60"]
    assert cbk["median_gap_adapted_db"] <= 0.5
    assert default_runs["impaired"]["algorithms"]["codebook"]["-60"]["median_gap_adapted_db"] <= 1.0
    assert cbk["below_threshold_share"] < alg1["below_threshold_share"]
    assert cbk["median_gap_to_optimum_db"] < alg1["median_gap_to_optimum_db"]
    for run_ in default_runs.values():
        for per in run_["algorithms"].values():
            assert per["-60"]["max_excess_over_optimum_db"] <= 1e-6


def test_trigger_protocol_bounds_the_all_position_gap():
    """Why the all-position median gap cannot reach 0.5 dB at -60 dBm: even an oracle that sets the
    exact optimum at every trigger leaves the UE walking on that configuration until it drops below
    the threshold. (Independent of any algorithm: the model and the exact optimum only.)"""
    cfg = load_config(None)
    model = SignalModel.from_config(cfg)
    pos = scan_positions(cfg)
    v = model.element_phasors(pos)
    g = model.state_coefficients()
    best, h = optimum_states(v, g)
    opt = lin_to_db(model.signal_mw_from_h(h) + model.noise_mw)
    rows = np.arange(model.m)
    cur, got = None, np.empty(len(pos))
    for i in range(len(pos)):
        p = -np.inf if cur is None else float(lin_to_db(model.signal_mw_from_h(v[i] @ g[rows, cur]) + model.noise_mw))
        if p < -60.0:
            cur, p = best[i], opt[i]
        got[i] = p
    assert np.median(opt - got) > 2.0
