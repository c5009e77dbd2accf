import itertools

import numpy as np
import pytest

from ris_core.config import DEFAULTS
from ris_core.model.optimum import optimum_states
from ris_core.model.scan import scan_positions
from ris_core.model.signal_model import SignalModel
from ris_testbed.simulate import baseline_powers

ALPHABETS = {
    "on_off": [1.25, 0.0],
    "plus_minus": [1.0, -1.0],
    "offset": [0.9 * np.exp(0.4j), 0.35 * np.exp(2.5j)],
}


def every_configuration(m, k=2):
    """All K^M configurations, one a row, in itertools.product's order (np.indices builds them in
    C: a list of 65536 tuples cost most of an M = 16 test)."""
    return np.indices((k,) * m, dtype=np.intp).reshape(m, -1).T


def brute_force(v, g):
    m = len(v)
    s = every_configuration(m)
    h = (g[np.arange(m), s] * v).sum(axis=1)
    return np.abs(h).max()


@pytest.mark.parametrize("sweep", ["optimum_states", "_optimum_two_state"])
@pytest.mark.parametrize("alphabet", list(ALPHABETS))
@pytest.mark.parametrize("m", [1, 2, 3, 7, 12, 16])
def test_exact_optimum_equals_brute_force(alphabet, m, sweep):
    from ris_core.model import optimum

    rng = np.random.default_rng(m * 31 + len(alphabet))
    for _ in range(3 if m == 16 else 10):
        v = rng.normal(size=m) + 1j * rng.normal(size=m)
        g = np.tile(np.asarray(ALPHABETS[alphabet], dtype=complex), (m, 1))
        states, h = getattr(optimum, sweep)(np.atleast_2d(v), g)
        best = brute_force(v, g)
        assert abs(h[0]) == pytest.approx(best, rel=1e-10)
        # the returned configuration really produces that channel
        assert np.sum(v * g[np.arange(m), states[0]]) == pytest.approx(h[0])


def test_exact_optimum_with_impairments_and_failed_elements():
    rng = np.random.default_rng(7)
    m = 12
    v = rng.normal(size=m) + 1j * rng.normal(size=m)
    g = np.tile([1.0 + 0j, -1.0], (m, 1)) * np.exp(1j * rng.normal(0, 0.5, m))[:, None]
    g[[2, 5]] = g[[2, 5], :1]  # stuck: both states reflect the same
    _, h = optimum_states(v, g)
    assert abs(h[0]) == pytest.approx(brute_force(v, g), rel=1e-10)


def test_every_configuration_is_itertools_product():
    for m, k in ((1, 2), (3, 2), (4, 3), (2, 4)):
        assert np.array_equal(every_configuration(m, k), np.array(list(itertools.product(range(k), repeat=m))))


def test_degenerate_phasors_and_batches():
    # equal phasors (all breakpoints coincide) and a batch of positions at once
    v = np.ones((3, 8), dtype=complex) * np.array([[1], [1j], [-1]])
    g = np.tile([1.0 + 0j, -1.0], (8, 1))
    _, h = optimum_states(v, g)
    assert np.allclose(np.abs(h), 8.0)


def test_baselines_on_the_default_scan():
    cfg = DEFAULTS | {"scan": DEFAULTS["scan"] | {"points": [6, 8], "step_m": 0.1}}
    model = SignalModel.from_config(cfg)
    v = model.element_phasors(scan_positions(cfg))
    b = baseline_powers(model, v, cfg)
    assert set(b) == {"off", "all_on", "mc", "optimum"}
    assert np.all(b["mc"] <= b["optimum"] + 1e-9)
    assert np.all(b["all_on"] <= b["optimum"] + 1e-9)
    assert np.allclose(b["off"], cfg["scenario"]["noise_dbm"])  # off reflects nothing by default
    # mc is seeded
    again = baseline_powers(model, v, cfg)
    assert np.array_equal(again["mc"], b["mc"])


# --- any finite alphabet (K states) -----------------------------------------------------------------------

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from ris_core.model import optimum  # noqa: E402
from ris_core.model.signal_model import Impairments  # noqa: E402


def brute_force_k(v, g):
    """Best |h| over all K^M configurations (M <= 8, K <= 4: at most 65536)."""
    m, k = g.shape
    s = every_configuration(m, k)
    return np.abs((g[np.arange(m), s] * v).sum(axis=1)).max()


def phase_alphabet(k, offset_rad=0.0, amplitude=1.0):
    return amplitude * np.exp(1j * (offset_rad + 2 * np.pi * np.arange(k) / k))


@st.composite
def k_state_cases(draw):
    """Random alphabets (uniform phases with an offset, arbitrary points, collinear or coinciding
    states, a zero state), per-element impairments and stuck elements, random or degenerate phasors."""
    m = draw(st.integers(1, 8))
    k = draw(st.integers(2, 4))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    kind = draw(st.sampled_from(["phases", "random", "collinear", "coinciding", "with_zero"]))
    if kind == "phases":
        alphabet = phase_alphabet(k, rng.uniform(0, 2 * np.pi), rng.uniform(0.3, 1.5))
    elif kind == "random":
        alphabet = rng.normal(size=k) + 1j * rng.normal(size=k)
    elif kind == "collinear":  # a middle state is never best, nor are the points on a line
        alphabet = (1 + 0.5j) * np.linspace(-1.0, 1.0, k) + 0.2
    elif kind == "coinciding":
        alphabet = rng.normal(size=k) + 1j * rng.normal(size=k)
        alphabet[-1] = alphabet[0]
    else:
        alphabet = np.concatenate([[0.0], phase_alphabet(k - 1, rng.uniform(0, 2 * np.pi))])
    if draw(st.booleans()):
        imp = Impairments.draw(m, k, rng.uniform(0, 2), rng.uniform(0, 60), rng.uniform(0, 0.5),
                               int(rng.integers(1 << 30)))
    else:
        imp = Impairments.none(m)
    g = np.broadcast_to(alphabet, (m, k)).copy()
    stuck = imp.stuck >= 0
    g[stuck] = alphabet[imp.stuck[stuck]][:, None]
    g *= imp.gain[:, None]
    vkind = draw(st.sampled_from(["gauss", "grid8", "zeros"]))
    if vkind == "grid8":  # breakpoints coinciding across elements
        v = np.exp(2j * np.pi * rng.integers(0, 8, m) / 8) * rng.integers(1, 3, m)
    else:
        v = rng.normal(size=m) + 1j * rng.normal(size=m)
        if vkind == "zeros":
            v[rng.random(m) < 0.4] = 0
    return v, g


def check_against_brute_force(fn, v, g):
    states, h = fn(np.atleast_2d(v), g)
    best = brute_force_k(v, g)
    assert abs(abs(h[0]) - best) <= 1e-10 * max(best, 1e-300) + 1e-15
    m, k = g.shape
    assert states.dtype == np.uint8 and states.shape == (1, m) and states.max() < k
    assert np.isclose(np.sum(v * g[np.arange(m), states[0]]), h[0])  # the states produce that h


@settings(max_examples=200, deadline=None)
@given(k_state_cases())
def test_k_state_optimum_equals_brute_force(case):
    check_against_brute_force(optimum_states, *case)


@settings(max_examples=60, deadline=None)
@given(k_state_cases().filter(lambda c: c[1].shape[1] == 2))
def test_general_sweep_is_exact_for_two_states_too(case):
    # optimum_states takes the half-plane sweep for K = 2; the general one must agree
    check_against_brute_force(optimum._optimum_general, *case)


@pytest.mark.parametrize("k", [2, 3, 4, 8])
def test_general_sweep_equals_the_two_state_sweep_or_beats_a_phase_grid(k):
    rng = np.random.default_rng(k)
    m, n = 300, 40
    v = rng.normal(size=(n, m)) + 1j * rng.normal(size=(n, m))
    g = np.tile(phase_alphabet(k, 0.3), (m, 1)) * np.exp(1j * rng.normal(0, 0.5, m))[:, None]
    g[::17] = g[::17, :1]  # failed elements
    states, h = optimum._optimum_general(v, g)
    assert np.allclose(np.sum(v * g[np.arange(m), states], axis=1), h)
    if k == 2:
        _, h2 = optimum._optimum_two_state(v, g)
        assert np.allclose(np.abs(h), np.abs(h2), rtol=1e-12)
    # never below the best of 720 target phases, each element on its best-aligned state
    theta = np.exp(-1j * np.linspace(0, 2 * np.pi, 720, endpoint=False))
    w = v[:, :, None] * g[None]  # (n, M, K)
    grid = np.array([np.abs(np.take_along_axis(w, np.argmax((w * t).real, axis=2)[..., None], 2).sum(axis=(1, 2)))
                     for t in theta]).max(axis=0)
    assert np.all(np.abs(h) >= grid * (1 - 1e-12))


def test_k_state_blocks_equal_row_by_row():
    rng = np.random.default_rng(5)
    m, k = 61, 4
    rows = optimum._BLOCK_BREAKPOINTS // (m * k)
    n = 2 * rows + 3
    v = rng.normal(size=(n, m)) + 1j * rng.normal(size=(n, m))
    g = np.tile(phase_alphabet(k), (m, 1))
    states, h = optimum_states(v, g)
    assert states.shape == (n, m) and h.shape == (n,)
    for i in (0, rows - 1, rows, n - 1):
        s_i, h_i = optimum_states(v[i], g)
        assert np.array_equal(s_i[0], states[i])
        assert h_i[0] == pytest.approx(h[i], rel=1e-13)


def test_a_wrong_shape_is_one_clear_error():
    with pytest.raises(ValueError, match=r"state_coefficients must have shape \(M, K\) = \(3, K\)"):
        optimum_states(np.ones(3), np.ones((4, 2)))
