import math

import numpy as np
import pytest

from ris_core.config import DEFAULTS, validate_config
from ris_core.model.layout import Layout
from ris_core.model.signal_model import SignalModel


def single_element_model(alphabet=(1.25, 0.0), q_el=1.0, q_ue=0.0, gain_bs_db=19.0, aim=(0.0, 0.0, 0.0)):
    layout = Layout("one", [1], np.zeros((1, 3)), [[[1]]])
    return SignalModel(
        layout, frequency_hz=23.8e9, bs_position_m=(1.5, -1.09, 0.0), bs_aim_m=aim, bs_power_dbm=10.0,
        bs_gain_db=gain_bs_db, ue_gain_db=3.2, ue_pattern_q=q_ue, element_size_m=(6.6e-3, 6.6e-3),
        element_pattern_q=q_el, alphabet=np.array(alphabet, dtype=complex), off_state=0, noise_dbm=-90.0,
    )


def test_single_element_free_space_by_hand():
    """Eq. (2)-(3) for one element at the origin, every factor derived by hand."""
    model = single_element_model()
    b = np.array([0.6, 0.4, 0.3])
    a = np.array([1.5, -1.09, 0.0])
    da, db = np.linalg.norm(a), np.linalg.norm(b)
    lam = 299_792_458.0 / 23.8e9
    g_bs, g_ue = 10 ** 1.9, 10 ** 0.32
    # BS aims at the element itself: theta_BS = 0, F_BS = 1. Element pattern cos(theta) on both
    # sides: cos theta_a = a_x/|a|, cos theta_b = b_x/|b|. UE omni: F_UE = 1.
    f = (a[0] / da) * (b[0] / db)
    h = math.sqrt(g_bs * g_ue) * 6.6e-3 ** 2 / (4 * math.pi) * 1.25 * math.sqrt(f) * np.exp(
        -2j * math.pi * (da + db) / lam) / (da * db)
    p_mw = 10.0 * abs(h) ** 2 + 1e-9
    got = model.power_mw(b, np.array([[0]]))
    assert got.shape == (1, 1)
    assert got[0, 0] == pytest.approx(p_mw, rel=1e-12)
    assert model.channel(b, np.array([[0]]))[0, 0] == pytest.approx(h, rel=1e-12)
    # the second (off) state leaves only the noise
    assert model.power_mw(b, np.array([[1]]))[0, 0] == pytest.approx(1e-9)


def test_patterns_bs_and_ue_elevation():
    # BS aimed away by 20 degrees in the horizontal plane: F_BS = cos(20 deg)^q, q = G/2 - 1
    a = np.array([1.5, -1.09, 0.0])
    rot = np.radians(20.0)
    to_ris = -a / np.linalg.norm(a)
    aim_dir = np.array([to_ris[0] * math.cos(rot) - to_ris[1] * math.sin(rot),
                        to_ris[0] * math.sin(rot) + to_ris[1] * math.cos(rot), 0.0])
    model = single_element_model(aim=tuple(a + aim_dir), q_ue=2.0)
    ref = single_element_model(q_ue=2.0)
    b = np.array([0.5, 0.2, 0.4])
    q_bs = 10 ** 1.9 / 2 - 1
    ratio = model.power_mw(b, [[0]])[0, 0] - 1e-9
    ratio /= ref.power_mw(b, [[0]])[0, 0] - 1e-9
    assert ratio == pytest.approx(math.cos(rot) ** q_bs, rel=1e-9)
    # UE elevation: the element sits 0.4 m below a UE at height 0.4: sin(eps) = -0.4/|b|
    flat = single_element_model(q_ue=0.0)
    eps = math.asin(0.4 / np.linalg.norm(b))
    r2 = (ref.power_mw(b, [[0]])[0, 0] - 1e-9) / (flat.power_mw(b, [[0]])[0, 0] - 1e-9)
    assert r2 == pytest.approx(math.cos(eps) ** 2, rel=1e-9)


def test_element_behind_the_ris_gets_nothing():
    model = single_element_model()
    assert model.power_mw(np.array([-0.5, 0.3, 0.0]), [[0]])[0, 0] == pytest.approx(1e-9)


def test_vectorised_over_positions_and_configurations():
    model = SignalModel.from_config(DEFAULTS)
    rng = np.random.default_rng(3)
    pos = np.column_stack([rng.uniform(0.3, 1, 7), rng.uniform(0, 1, 7), np.zeros(7)])
    states = rng.integers(0, 2, (5, 127))
    p = model.power_dbm(pos, states)
    assert p.shape == (7, 5)
    for n in range(7):
        for k in range(5):
            # term by term, as written in eq. (2)
            v = model.element_phasors(pos[n])[0]
            h = np.sum(v * model.alphabet[states[k]])
            assert p[n, k] == pytest.approx(10 * np.log10(model.bs_power_mw * abs(h) ** 2 + model.noise_mw))


def test_reflective_alphabet_and_impairments():
    cfg = validate_config({"scenario": {
        "ris": {"alphabet": [{"amplitude": 1, "phase_deg": 0}, {"amplitude": 1, "phase_deg": 180}]},
        "impairments": {"amplitude_std_db": 1.0, "phase_std_deg": 30.0, "failed_elements": 0.05, "seed": 4},
    }})
    model = SignalModel.from_config(cfg)
    assert np.allclose(model.alphabet, [1, -1])
    stuck = model.impairments.stuck
    assert np.sum(stuck >= 0) == round(0.05 * 127)
    # a failed element shows its stuck state whatever it is told
    k = int(np.flatnonzero(stuck >= 0)[0])
    s0 = np.zeros((1, 127), int)
    s1 = s0.copy()
    s1[0, k] = 1
    assert np.array_equal(model.coefficients(s0), model.coefficients(s1))
    # same seed, same impairments; zero spreads turn them off
    again = SignalModel.from_config(cfg)
    assert np.array_equal(again.impairments.gain, model.impairments.gain)
    clean = SignalModel.from_config(DEFAULTS)
    assert not clean.impairments.any
