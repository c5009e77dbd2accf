"""Positions in blocks (ScanPhasors): the same values bit for bit as the whole matrix at once."""

import numpy as np
import pytest

from ris_core.model import signal_model
from ris_core.config import load_config
from ris_core.model.optimum import block_rows
from ris_core.model.scan import scan_positions
from ris_core.model.signal_model import ScanPhasors, SignalModel
from ris_testbed.simulate import baseline_powers, run_simulation


def _cfg(layout: str, points, alphabet=None) -> dict:
    cfg = load_config(None)
    cfg["scenario"]["ris"]["layout"] = layout
    cfg["scan"]["points"] = list(points)
    cfg["experiment"]["mc_iterations"] = 7
    if alphabet is not None:
        cfg["scenario"]["ris"]["alphabet"] = alphabet
    return cfg


FOUR_PHASE = [{"amplitude": 1.0, "phase_deg": 90.0 * i} for i in range(4)]


@pytest.mark.parametrize("layout, points, alphabet", [
    ("hexagonal-127", (23, 30), None),  # 690 positions: the two-state sweep's blocks of 258 rows
    ("rectangular-32x32", (8, 9), None),  # 72 positions, blocks of 32 rows
    ("rectangular-32x32", (8, 9), FOUR_PHASE),  # the general sweep (K = 4)
])
def test_blocked_baselines_equal_whole(layout, points, alphabet):
    cfg = _cfg(layout, points, alphabet)
    model = SignalModel.from_config(cfg)
    positions = scan_positions(cfg)
    whole = model.element_phasors(positions)
    align = block_rows(len(positions), model.state_coefficients())
    blocked = ScanPhasors(model, positions, align=align, whole_max_bytes=0, block_bytes=1)
    assert blocked.whole is None and blocked.block_rows < len(positions)  # really in blocks
    bounds = [(lo, hi) for lo, hi, _ in blocked.blocks()]
    assert bounds[0][0] == 0 and bounds[-1][1] == len(positions) and len(bounds) >= 2
    assert all(lo % align == 0 and hi - lo >= blocked.block_rows for lo, hi in bounds)
    for i in (0, 1, len(positions) // 2, len(positions) - 1):
        assert np.array_equal(blocked[i], whole[i])
    assert np.array_equal(blocked.rows(3, len(positions) - 2), whole[3:-2])
    expected = baseline_powers(model, whole, cfg)
    got = baseline_powers(model, blocked, cfg)
    assert list(got) == list(expected) == ["off", "all_on", "mc", "optimum"]
    for name in expected:
        assert np.array_equal(got[name], expected[name]), name


def test_whole_is_filled_in_blocks_with_the_same_values():
    cfg = _cfg("rectangular-32x32", (4, 7))
    model = SignalModel.from_config(cfg)
    positions = scan_positions(cfg)
    p = ScanPhasors(model, positions, block_bytes=1)  # whole (small), computed 2 rows at a time
    assert p.whole is not None and p.block_rows == 2
    assert np.array_equal(p.whole, model.element_phasors(positions))


def test_simulate_in_blocks_writes_the_same_files(tmp_path, monkeypatch):
    cfg = _cfg("rectangular-32x32", (8, 9))
    cfg["experiment"]["algorithms"] = ["algorithm1"]
    cfg["experiment"]["thresholds_dbm"] = [-55.0]
    whole = run_simulation(cfg, tmp_path / "whole", plots=False, workers=1)
    monkeypatch.setattr(signal_model, "WHOLE_MAX_BYTES", 0)
    monkeypatch.setattr(signal_model, "BLOCK_BYTES", 1)
    made = []
    init = ScanPhasors.__init__
    monkeypatch.setattr(ScanPhasors, "__init__", lambda self, *a, **k: (init(self, *a, **k), made.append(self))[0])
    blocked = run_simulation(cfg, tmp_path / "blocked", plots=False, workers=1)
    assert made and all(p.whole is None and p.block_rows < len(p) for p in made)  # really in blocks
    for s in (whole, blocked):
        s.pop("wall_time_s")
    assert blocked == whole
    assert whole["algorithms"]["algorithm1"]["-55"]["trials_per_position"] > 0  # the loop adapted
    for name in ("results.csv", "trace.csv"):
        assert (tmp_path / "blocked" / name).read_bytes() == (tmp_path / "whole" / name).read_bytes()


@pytest.mark.parametrize("alphabet", [None, FOUR_PHASE])
def test_codebook_in_smaller_batches_for_a_large_ris_has_the_same_codewords(monkeypatch, alphabet):
    from ris_controller.algorithms import codebook

    cfg = _cfg("rectangular-64x64", (4, 4), alphabet)
    cfg["controller"]["codebook"].update(angle_step_deg=6.0, range_points=2)
    model = codebook.belief_model(cfg, signal_model.layout_from_config(cfg))
    grid = codebook.codebook_grid(cfg)
    assert grid.size > 64  # more candidates than one batch of 4,096 elements holds at 1 MB
    monkeypatch.setattr(codebook, "_CHUNK_BYTES", 2**20)  # 16 candidates per batch
    small = codebook.build_states(model, grid)
    monkeypatch.setattr(codebook, "_CHUNK_BYTES", 2**40)  # 1024 per batch, as before
    assert np.array_equal(small, codebook.build_states(model, grid))
