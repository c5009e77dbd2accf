import itertools

import numpy as np
import pytest

from ris_core.config import DEFAULTS
from ris_core.optimum import optimum_states
from ris_core.scan import scan_positions
from ris_core.signal_model import SignalModel
from ris_testbed.simulate import baseline_powers

ALPHABETS = {
    "on_off": [1.25, 0.0],
    "plus_minus": [1.0, -1.0],
    "offset": [0.9 * np.exp(0.4j), 0.35 * np.exp(2.5j)],
}


def brute_force(v, g):
    m = len(v)
    s = np.array(list(itertools.product([0, 1], repeat=m)))
    h = (g[np.arange(m), s] * v).sum(axis=1)
    return np.abs(h).max()


@pytest.mark.parametrize("alphabet", list(ALPHABETS))
@pytest.mark.parametrize("m", [1, 2, 3, 7, 12, 16])
def test_exact_optimum_equals_brute_force(alphabet, m):
    rng = np.random.default_rng(m * 31 + len(alphabet))
    for _ in range(3 if m == 16 else 10):
        v = rng.normal(size=m) + 1j * rng.normal(size=m)
        g = np.tile(np.asarray(ALPHABETS[alphabet], dtype=complex), (m, 1))
        states, h = optimum_states(v, g)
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
