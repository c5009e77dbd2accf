"""The optimised exact optimum against independent references (beyond tests/test_optimum.py)."""

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ris_core.model import optimum
from ris_core.model.optimum import optimum_states

ALPHABETS = [
    [1.0, -1.0],
    [1.25, 0.0],
    [0.9 * np.exp(0.4j), 0.35 * np.exp(2.5j)],
    [1j, 1.0],
]


def brute_force(v, g):
    m = len(v)
    s = np.array(list(itertools.product([0, 1], repeat=m)))
    return np.abs((g[np.arange(m), s] * v).sum(axis=1)).max()


def half_plane_reference(v, g):
    """O(M^2): the best half-plane set, tried at every breakpoint angle +- a small step.

    Independent of the sweep: no sorting, no running sums, no complement trick.
    """
    w = v * (g[:, 1] - g[:, 0])
    c = v @ g[:, 0]
    alpha = np.angle(w)
    thetas = np.concatenate([alpha + np.pi / 2, alpha - np.pi / 2])
    thetas = np.concatenate([thetas - 1e-7, thetas + 1e-7, [0.0]])
    member = (w[None, :] * np.exp(-1j * thetas)[:, None]).real > 0
    return np.abs(c + (member * w[None, :]).sum(axis=1)).max()


def phasor_sets(draw, m):
    kind = draw(st.sampled_from(["gauss", "axis", "ties", "zeros", "grid8"]))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    if kind == "gauss":
        return rng.normal(size=m) + 1j * rng.normal(size=m)
    if kind == "axis":  # breakpoints exactly on the key's wrap point and the axes
        return np.exp(1j * np.pi / 2 * rng.integers(0, 4, m)) * rng.integers(1, 3, m)
    if kind == "ties":  # coinciding and opposite phasors
        return np.exp(1j * rng.choice([0.3, 0.3 + 1e-12, 0.3 + np.pi], m))
    if kind == "zeros":
        v = rng.normal(size=m) + 1j * rng.normal(size=m)
        v[rng.random(m) < 0.4] = 0
        return v
    return np.exp(2j * np.pi * rng.integers(0, 8, m) / 8)


@st.composite
def small_cases(draw):
    m = draw(st.integers(1, 11))
    v = phasor_sets(draw, m)
    g = np.tile(np.asarray(draw(st.sampled_from(ALPHABETS)), dtype=complex), (m, 1))
    if m > 2 and draw(st.booleans()):
        g[1] = g[1, :1]  # a failed element: both states reflect the same
    return v, g


@settings(max_examples=150, deadline=None)
@given(small_cases())
def test_equals_brute_force(case):
    v, g = case
    best = brute_force(v, g)
    # optimum_states takes the general sweep for so few phasors: the half-plane sweep is checked too
    for fn in (optimum_states, optimum._optimum_two_state):
        states, h = fn(np.atleast_2d(v), g)
        assert abs(abs(h[0]) - best) <= 1e-10 * max(best, 1e-300) + 1e-15
        m = len(v)
        assert np.isclose(np.sum(v * g[np.arange(m), states[0]]), h[0])
        assert states.dtype == np.uint8 and set(np.unique(states)) <= {0, 1}


@settings(max_examples=30, deadline=None)
@given(st.integers(20, 200), st.integers(0, 2**32 - 1), st.sampled_from(range(len(ALPHABETS))))
def test_large_m_equals_half_plane_reference(m, seed, alphabet):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=m) + 1j * rng.normal(size=m)
    g = np.tile(np.asarray(ALPHABETS[alphabet], dtype=complex), (m, 1)) * np.exp(1j * rng.normal(0, 0.3, m))[:, None]
    ref = half_plane_reference(v, g)
    for fn in (optimum_states, optimum._optimum_two_state):
        _, h = fn(np.atleast_2d(v), g)
        # never worse than the reference; not better either (the reference finds the optimum too)
        assert abs(h[0]) >= ref * (1 - 1e-12)
        assert abs(h[0]) <= ref * (1 + 1e-9)


def test_blocks_equal_row_by_row():
    # more positions than one block holds: the blocked call equals the per-position calls
    rng = np.random.default_rng(3)
    m = 127
    n = 3 * (optimum._BLOCK_ELEMENTS // m) + 7
    v = rng.normal(size=(n, m)) + 1j * rng.normal(size=(n, m))
    g = np.tile([1.25 + 0j, 0.0], (m, 1))
    states, h = optimum_states(v, g)
    assert states.shape == (n, m) and h.shape == (n,)
    for i in (0, 1, n // 2, n - 1):
        s_i, h_i = optimum_states(v[i], g)
        assert np.array_equal(s_i[0], states[i])
        assert h_i[0] == pytest.approx(h[i], rel=1e-13)


def test_bench_times_the_k_state_optimum_with_its_targets():
    from ris_testbed.bench import bench_optimum

    o = bench_optimum((127,), 1, 1, num_states=4, multi_state_sizes=(1024,))
    assert [e["m"] for e in o["single"]] == [127] and o["scan"]["positions"] == 1380  # the keys as before
    ms = o["multi_state"]
    assert ms["num_states"] == 4 and [e["m"] for e in ms["single"]] == [1024]
    assert ms["single"][0]["time_ms"] > 0 and ms["scan"]["time_ms"] > 0
    assert ms["scan"]["positions"] == 1380 and ms["scan"]["m"] == 127
    assert ms["targets"] == {"16384_ms_max": 40.0, "scan_ms_max": 200.0}
