"""Several UEs, one RIS: the per-UE optima, the joint bound and the joint search (ris_core/model/multi_ue.py).

The search is checked against what it promises (never above the bound nor above the brute-force
joint optimum, never below its own starts, a true local optimum when it stops) and against the
cases where the answer is known exactly (one UE; UEs at one spot)."""

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ris_core.config import DEFAULTS
from ris_core.model import multi_ue as mu
from ris_core.model.optimum import optimum_states
from ris_core.model.signal_model import SignalModel

FAST = settings(max_examples=40, deadline=None)
P_BS_MW, P_N_MW = 10.0, 1e-9
TOL_DB = 1e-9


def draw(seed, u, n, m, k):
    """Random phasors (U, N, M) and a random alphabet per element (M, K), state 0 sometimes 'off'."""
    rng = np.random.default_rng(seed)
    v = 1e-3 * (rng.normal(size=(u, n, m)) + 1j * rng.normal(size=(u, n, m)))
    g = rng.uniform(0.2, 1.3, size=(m, k)) * np.exp(1j * rng.uniform(-np.pi, np.pi, size=(m, k)))
    if seed % 3 == 0:
        g[:, 0] = 0.0
    return v, g


def power(v, g, states):
    return mu.joint_power_dbm(v, g, states, bs_power_mw=P_BS_MW, noise_mw=P_N_MW)


def search(v, g, **kw):
    return mu.joint_search_dbm(v, g, bs_power_mw=P_BS_MW, noise_mw=P_N_MW, **kw)


def optimum_dbm(v, g):
    return mu.per_ue_optimum_dbm(v, g, bs_power_mw=P_BS_MW, noise_mw=P_N_MW)


def brute_max_min(v, g, thresholds=None):
    """The exact joint optimum of the weakest margin, by enumerating all K^M configurations."""
    u, n, m = v.shape
    t = np.zeros(u) if thresholds is None else np.asarray(thresholds)
    configs = np.array(list(itertools.product(range(g.shape[1]), repeat=m)))
    gs = g[np.arange(m), configs]  # (C, M)
    h = np.einsum("cm,unm->unc", gs, v)
    p = mu.power_dbm_from_h(h, P_BS_MW, P_N_MW) - t[:, None, None]
    return p.min(axis=0).max(axis=1)  # (N,)


shapes = st.tuples(st.integers(0, 10**6), st.integers(1, 4), st.integers(1, 4), st.integers(1, 7), st.integers(2, 3))


@FAST
@given(shapes, st.booleans())
def test_search_never_beats_the_bound_nor_the_brute_force_joint_optimum(shape, with_thresholds):
    seed, u, n, m, k = shape
    v, g = draw(seed, u, n, m, k)
    thr = np.random.default_rng(seed + 1).uniform(-70, -50, u) if with_thresholds else None
    res = search(v, g, thresholds_dbm=thr, restarts=2, seed=seed)
    opt = optimum_dbm(v, g)
    bound = mu.joint_bound_dbm(opt) if thr is None else mu.joint_margin_bound_db(opt, thr)
    exact = brute_max_min(v, g, thr)
    assert np.all(res.weakest_margin_db <= exact + TOL_DB)
    assert np.all(exact <= bound + TOL_DB)
    # what it reports is what its configuration gives
    np.testing.assert_allclose(res.power_dbm, power(v, g, res.states), rtol=0, atol=1e-9)
    assert np.array_equal(res.weakest_dbm, res.power_dbm.min(axis=0))


@FAST
@given(st.integers(0, 10**6), st.integers(1, 5), st.integers(1, 40), st.integers(2, 4))
def test_the_bound_holds_for_any_configuration(seed, u, m, k):
    """The one-line proof, checked: min_u P_u(c) <= min_u P_u* for random configurations c."""
    v, g = draw(seed, u, 3, m, k)
    bound = mu.joint_bound_dbm(optimum_dbm(v, g))
    rng = np.random.default_rng(seed)
    for _ in range(20):
        c = rng.integers(0, k, size=(3, m))
        assert np.all(power(v, g, c).min(axis=0) <= bound + TOL_DB)


@FAST
@given(st.integers(0, 10**6), st.integers(1, 6), st.integers(1, 60), st.integers(2, 4))
def test_one_ue_the_bound_and_the_search_are_the_exact_optimum(seed, n, m, k):
    v, g = draw(seed, 1, n, m, k)
    states, h = optimum_states(v[0], g)
    exact = mu.power_dbm_from_h(h, P_BS_MW, P_N_MW)
    opt = optimum_dbm(v, g)
    np.testing.assert_allclose(opt[0], exact, rtol=0, atol=TOL_DB)
    np.testing.assert_array_equal(mu.joint_bound_dbm(opt), opt[0])
    res = search(v, g, restarts=3, seed=seed)
    np.testing.assert_allclose(res.weakest_dbm, exact, rtol=0, atol=TOL_DB)


@FAST
@given(st.integers(0, 10**6), st.integers(2, 4), st.integers(1, 50), st.integers(2, 3))
def test_ues_at_one_spot_share_the_single_optimum(seed, u, m, k):
    v1, g = draw(seed, 1, 4, m, k)
    v = np.repeat(v1, u, axis=0)  # every UE at the same positions
    single = optimum_dbm(v1, g)[0]
    np.testing.assert_allclose(mu.joint_bound_dbm(optimum_dbm(v, g)), single, rtol=0, atol=TOL_DB)
    np.testing.assert_allclose(search(v, g, restarts=1).weakest_dbm, single, rtol=0, atol=TOL_DB)


@FAST
@given(st.integers(0, 10**6), st.integers(1, 50), st.integers(2, 3), st.floats(0.05, 0.9), st.floats(-3.0, 3.0))
def test_a_weaker_copy_of_a_ue_makes_the_bound_exact(seed, m, k, scale, turn):
    """UE 1 sees UE 0's channel scaled by a < 1 and turned: one configuration is best for both, so
    the best joint configuration gives the weaker UE its own optimum and the bound is reached."""
    v0, g = draw(seed, 1, 3, m, k)
    v = np.concatenate([v0, scale * np.exp(1j * turn) * v0])
    opt = optimum_dbm(v, g)
    bound = mu.joint_bound_dbm(opt)
    np.testing.assert_allclose(bound, opt[1], atol=TOL_DB)
    np.testing.assert_allclose(search(v, g, restarts=0).weakest_dbm, bound, atol=TOL_DB)


@FAST
@given(shapes.filter(lambda s: s[3] >= 2), st.booleans())
def test_the_search_stops_at_a_local_optimum_no_worse_than_its_starts(shape, with_thresholds):
    seed, u, n, m, k = shape
    v, g = draw(seed, u, n, m, k)
    thr = np.random.default_rng(seed + 2).uniform(-70, -50, u) if with_thresholds else np.zeros(u)
    res = search(v, g, thresholds_dbm=thr if with_thresholds else None, restarts=1, seed=seed)
    # no single element's state change raises the weakest margin (beyond rounding)
    for e in range(m):
        for s in range(k):
            c = res.states.copy()
            c[:, e] = s
            margin = (power(v, g, c) - thr[:, None]).min(axis=0)
            assert np.all(margin <= res.weakest_margin_db + 1e-9)
    # every UE's optimum was a start: the search ends at least as high as the best of them
    ue_states, _ = mu.per_ue_optimum(v, g)
    from_starts = np.max([(power(v, g, ue_states[i]) - thr[:, None]).min(axis=0) for i in range(u)], axis=0)
    assert np.all(res.weakest_margin_db >= from_starts - TOL_DB)


def test_the_search_is_seeded_and_reports_its_work():
    v, g = draw(5, 3, 6, 20, 2)
    a = search(v, g, restarts=4, seed=11)
    b = search(v, g, restarts=4, seed=11)
    np.testing.assert_array_equal(a.states, b.states)
    assert a.sweeps >= 1 and a.evaluations >= (3 + 4) * 6 * 20 * (2 - 1)  # every start sweeps all elements once
    assert set(np.unique(a.start)) <= set(range(3 + 4))
    # the given per-UE optima are used as they are
    ue_states, _ = mu.per_ue_optimum(v, g)
    c = search(v, g, restarts=4, seed=11, optimum_states_per_ue=ue_states)
    np.testing.assert_array_equal(a.states, c.states)


@pytest.mark.parametrize("k", [2, 3])
def test_chunks_of_the_batch_do_not_change_the_result(monkeypatch, k):
    v, g = draw(12, 3, 9, 10, k)
    whole = search(v, g, restarts=2, seed=3)
    monkeypatch.setattr(mu, "_CHUNK_PHASORS", 3 * 10 * 4)  # 4 batches per chunk, a remainder of 3
    parts = search(v, g, restarts=2, seed=3)
    np.testing.assert_array_equal(whole.states, parts.states)
    np.testing.assert_array_equal(whole.power_dbm, parts.power_dbm)


def test_thresholds_change_which_ue_the_search_protects():
    """A UE with a high threshold pulls the configuration its way: its margin, not its power, counts."""
    v, g = draw(8, 2, 30, 16, 2)
    equal = search(v, g, restarts=2)
    tilted = search(v, g, thresholds_dbm=[-40.0, -80.0], restarts=2)
    # UE 0 must clear a threshold 40 dB higher: it gets at least as much as with equal thresholds, mostly more
    assert np.median(tilted.power_dbm[0] - equal.power_dbm[0]) > 0
    np.testing.assert_allclose(tilted.weakest_margin_db,
                               (tilted.power_dbm - np.array([[-40.0], [-80.0]])).min(axis=0), atol=1e-12)


def test_time_shared_is_each_ues_optimum_in_its_own_slots():
    v, g = draw(3, 3, 5, 12, 2)
    ragged = [v[0, :2], v[1, :5], v[2, :1]]  # the UEs had 2, 5 and 1 slots
    got = mu.time_shared_optimum_dbm(ragged, g, bs_power_mw=P_BS_MW, noise_mw=P_N_MW)
    assert [len(x) for x in got] == [2, 5, 1]
    for vu, p in zip(ragged, got):
        _, h = optimum_states(vu, g)
        np.testing.assert_allclose(p, mu.power_dbm_from_h(h, P_BS_MW, P_N_MW), atol=TOL_DB)
    stacked = mu.time_shared_optimum_dbm(v, g, bs_power_mw=P_BS_MW, noise_mw=P_N_MW)
    assert stacked.shape == (3, 5)


def test_the_default_layout_three_ues():
    model = SignalModel.from_config(DEFAULTS)
    g = model.state_coefficients()
    t = np.linspace(0.0, 1.0, 12)[:, None]
    starts = np.array([[0.34, 0.0, 0.0], [0.92, 0.0, 0.0], [0.34, 0.45, 0.0]])
    ends = np.array([[0.92, 0.9, 0.0], [0.34, 0.9, 0.0], [0.92, 0.45, 0.0]])
    pos = np.stack([a + t * (b - a) for a, b in zip(starts, ends)])  # (3, 12, 3): crossing paths
    v = mu.ue_phasors(model, pos)
    np.testing.assert_array_equal(v[1], model.element_phasors(pos[1]))
    opt = mu.per_ue_optimum_dbm(v, g, bs_power_mw=model.bs_power_mw, noise_mw=model.noise_mw)
    ue_states, _ = mu.per_ue_optimum(v, g)
    # the power of eq. (3) as the model computes it, at each UE's own optimum
    for u, i in [(0, 0), (1, 5), (2, 11)]:
        assert opt[u, i] == pytest.approx(model.power_dbm(phasors=v[u, i][None], states=ue_states[u, i])[0, 0],
                                          abs=1e-9)
    res = mu.joint_search_dbm(v, g, bs_power_mw=model.bs_power_mw, noise_mw=model.noise_mw)
    bound = mu.joint_bound_dbm(opt)
    assert np.all(res.weakest_dbm <= bound + TOL_DB)
    # crossing paths want different beams: the bound is not reached everywhere, and the ascent
    # improves on the best UE's own optimum somewhere
    assert np.any(res.weakest_dbm < bound - 0.1)
    p_starts = [mu.joint_power_dbm(v, g, ue_states[u], bs_power_mw=model.bs_power_mw,
                                   noise_mw=model.noise_mw).min(axis=0) for u in range(3)]
    assert np.any(res.weakest_dbm > np.max(p_starts, axis=0) + 0.1)


def test_bad_shapes_are_one_clear_error():
    v, g = draw(1, 2, 3, 5, 2)
    with pytest.raises(ValueError, match="one threshold per UE"):
        search(v, g, thresholds_dbm=[-60.0])
    with pytest.raises(ValueError, match="state_coefficients"):
        search(v, g[:4])
    with pytest.raises(ValueError, match="positions_m"):
        mu.ue_phasors(SignalModel.from_config(DEFAULTS), np.zeros((2, 3, 2)))
