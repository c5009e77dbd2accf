"""The fake lab: the real drivers drive the fake board and table, and the fake meter reports the
power that the (injected or real) signal model gives for that pattern at that position."""

from __future__ import annotations

import numpy as np
import pytest

from ris_core.drivers import create_driver
from ris_core.drivers.bitmap import build_bit_map
from ris_core.drivers.openris import openris_bit_map
from ris_core.model.layout import hexagonal_layout
from ris_testbed.fakes import FakeLab

SRC = "lab-test.yaml"
FAST = {"timeout_s": 0.5, "reconnect_delay_s": 0.01}


def toy_power(position_m: np.ndarray, states: np.ndarray) -> float:
    """A made-up but element-sensitive model: each element has its own weight."""
    weights = np.linspace(0.1, 1.0, len(states))
    return float(-90.0 + weights @ states + 100.0 * position_m[0] - 50.0 * position_m[1])


def build(lab: FakeLab, base: dict, layout) -> dict:
    cfg = lab.drivers_config(base)
    for spec in cfg.values():
        spec.update(FAST)
    cfg["positioner"]["poll_interval_s"] = 0.01
    ctx = {"layout": layout}
    return {kind: create_driver(kind, spec, source=SRC, context=ctx) for kind, spec in cfg.items()}


async def close_all(ds):
    for d in ds.values():
        await d.close()


@pytest.mark.parametrize("ris", ["opensourceris", "openris"])
async def test_closed_loop_with_an_injected_model(ris):
    layout = hexagonal_layout()
    grid = {"rows": 16, "cols": 16}
    cells = 256
    # the lab decodes the board as the driver encodes it (OpenRIS: the authors' orientation)
    bit_map = (openris_bit_map(grid, board_cells=cells, layout=layout) if ris == "openris"
               else build_bit_map(grid, board_cells=cells, layout=layout))
    lab = FakeLab(power_fn=toy_power, bit_map=bit_map,
                  ris=ris, origin_m=(0.34, 0.0, 0.0), state_values=[0, 3] if ris == "openris" else None)
    base = {"ris": {"type": ris, "bit_map": grid} | ({"state_codes": [0, 3]} if ris == "openris" else {}),
            "positioner": {"type": "grbl", "origin_m": [0.34, 0.0, 0.0]}}
    async with lab:
        ds = build(lab, base, layout)
        try:
            rng = np.random.default_rng(7)
            for target in [(0.36, 0.05, 0.0), (0.50, 0.20, 0.0)]:
                states = rng.integers(0, 2, 127)
                await ds["ris"].apply(states.tolist())
                await ds["positioner"].move_to(target)
                readings = await ds["power_sensor"].read_dbm(2)
                want = toy_power(np.array(target), states)
                assert readings == pytest.approx([want, want], abs=1e-5)
                # the lab decoded the board back to exactly the states the driver was given
                assert lab.element_states().tolist() == states.tolist()
            assert lab.readings == 4
        finally:
            await close_all(ds)


async def test_power_depends_on_the_pattern_and_the_position():
    layout = hexagonal_layout(rings=2)  # 19 elements
    lab = FakeLab(power_fn=toy_power, bit_map=build_bit_map("identity", board_cells=256, layout=layout))
    async with lab:
        ds = build(lab, {}, layout)
        try:
            await ds["ris"].apply([0] * 19)
            await ds["positioner"].move_to((0.0, 0.0, 0.0))
            off = (await ds["power_sensor"].read_dbm(1))[0]
            await ds["ris"].apply([0] * 18 + [1])  # the heaviest element on: +1.0 dB in the toy model
            on = (await ds["power_sensor"].read_dbm(1))[0]
            await ds["positioner"].move_to((0.01, 0.0, 0.0))  # +1 dB per cm in x
            moved = (await ds["power_sensor"].read_dbm(1))[0]
        finally:
            await close_all(ds)
    assert off == pytest.approx(-90.0, abs=1e-6)
    assert on - off == pytest.approx(1.0, abs=1e-6)
    assert moved - on == pytest.approx(1.0, abs=1e-6)


async def test_readings_on_the_move_lie_between_the_positions_reported_around_them():
    # the table follows a 40 mm row at 50 mm/s; the meter reads the model at wherever the table is,
    # so each reading lies between the powers at the positions reported just before and after it
    layout = hexagonal_layout(rings=1)
    lab = FakeLab(power_fn=toy_power, bit_map=build_bit_map("identity", board_cells=256, layout=layout),
                  table_options={"accel_mm_s2": 500.0, "max_rate_mm_min": 6000.0})
    async with lab:
        ds = build(lab, {}, layout)
        try:
            await ds["ris"].apply([0] * 7)
            await ds["positioner"].start_path([(0.0, 0.0, 0.0), (0.04, 0.0, 0.0)], 0.05)
            rows = []
            while not ds["positioner"].path_done():
                (x0, _, _), t0 = await ds["positioner"].position_now()
                reading = (await ds["power_sensor"].read_dbm(1))[0]
                (x1, _, _), t1 = await ds["positioner"].position_now()
                rows.append((x0, reading, x1, t0, t1))
        finally:
            await close_all(ds)
    assert len(rows) >= 5
    moving = [r for r in rows if r[2] > r[0]]
    assert len(moving) >= 3  # it measured while the table moved
    for x0, reading, x1, t0, t1 in rows:
        assert t1 > t0
        lo, hi = toy_power(np.array([x0, 0, 0]), np.zeros(7)), toy_power(np.array([x1, 0, 0]), np.zeros(7))
        assert lo - 1e-3 <= reading <= hi + 1e-3  # +1 dB per cm; 3-decimal mm reports


async def test_lab_from_config_uses_the_signal_model():
    config = pytest.importorskip("ris_core.config")
    signal_model = pytest.importorskip("ris_core.model.signal_model")
    cfg = config.load_config(None)
    cfg["drivers"]["ris"] = {"type": "opensourceris", "port": "unused", "bit_map": {"rows": 16, "cols": 16}}
    cfg["drivers"]["positioner"] = {"type": "grbl", "port": "unused", "origin_m": [0.34, 0.0, 0.0]}
    lab = FakeLab.from_config(cfg)
    model = signal_model.SignalModel.from_config(cfg)
    layout = model.layout
    async with lab:
        ds = build(lab, cfg["drivers"], layout)
        try:
            states = np.random.default_rng(1).integers(0, 2, layout.num_elements)
            await ds["ris"].apply(states.tolist())
            target = (0.54, 0.3, 0.0)
            await ds["positioner"].move_to(target)
            got = (await ds["power_sensor"].read_dbm(1))[0]
        finally:
            await close_all(ds)
    want = float(model.power_dbm(np.array([target]), states[None, :])[0, 0])
    assert got == pytest.approx(want, abs=1e-5)
    assert lab.bit_map.description.startswith("16x16")  # the config's bit_map reached the lab


async def test_noise_is_added_per_reading():
    layout = hexagonal_layout(rings=1)
    lab = FakeLab(power_fn=lambda p, s: -70.0, noise_db=1.0, seed=5,
                  bit_map=build_bit_map("identity", board_cells=256, layout=layout))
    async with lab:
        values = np.array([lab.power_dbm() for _ in range(400)])
    assert abs(values.mean() + 70.0) < 0.2
    assert 0.85 < values.std() < 1.15


async def test_drivers_config_points_at_the_fakes_and_keeps_same_type_keys():
    layout = hexagonal_layout(rings=1)
    lab = FakeLab(power_fn=toy_power, bit_map=build_bit_map("identity", board_cells=256, layout=layout),
                  origin_m=(0.1, 0.2, 0.3))
    base = {"ris": {"type": "opensourceris", "port": "/dev/ttyUSB0", "verify": True},
            "power_sensor": {"type": "emulator"},
            "positioner": {"type": "grbl", "port": "/dev/ttyACM0", "feed_mm_min": 3000}}
    async with lab:
        cfg = lab.drivers_config(base)
        assert cfg["ris"] == {"type": "opensourceris", "port": lab.ris.path, "verify": True}
        assert cfg["power_sensor"] == {"type": "scpi", "host": "127.0.0.1", "port": lab.meter.port}
        assert cfg["positioner"] == {"type": "grbl", "port": lab.table.path, "feed_mm_min": 3000,
                                     "origin_m": [0.1, 0.2, 0.3], "boot_s": 0.0}
        assert base["ris"]["port"] == "/dev/ttyUSB0"  # the caller's mapping is untouched
        assert [line.split(":")[0] for line in lab.describe()] == ["opensourceris", "grbl", "scpi"]


def test_lab_needs_a_fixed_size_map():
    with pytest.raises(ValueError, match="fixed size"):
        FakeLab(power_fn=toy_power, bit_map=build_bit_map("identity", board_cells=256))
    with pytest.raises(ValueError, match="opensourceris or openris"):
        FakeLab(power_fn=toy_power, ris="other",
                bit_map=build_bit_map("identity", board_cells=256, layout=hexagonal_layout(rings=1)))
