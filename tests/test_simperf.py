"""The simulator's fast paths compute what the direct forms compute, bit for bit.

Each reference below is the plain numpy form of the model (as the code was written before it was
made fast); the fast code must give the same floats, not merely close ones, because the daemons
and ``simulate`` must agree row for row and the same seeds must give the same files.
"""

import copy
import csv
import io
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from channel_emulator.channel import EmulatedChannel
from channel_emulator.core import EmulatorCore
from channel_emulator.sounder import EmulatedSounder
from ris_controller.algorithms.base import Algorithm, switch, switch_vector, switch_with
from ris_core.config import DEFAULTS, validate_config
from ris_core.records.results import CsvAppender, csv_cell, fmt, fmt_float
from ris_core.model.signal_model import SignalModel, layout_from_config
from ris_testbed.simulate import baseline_powers, run_simulation
from ue_agent.core import mean_dbm

FAST = settings(max_examples=60, deadline=None)


def config(**sections):
    cfg = copy.deepcopy(DEFAULTS)
    for path, value in sections.items():
        *heads, last = path.split("__")
        node = cfg
        for h in heads:
            node = node[h]
        node[last] = value
    return validate_config(cfg)


# --- sounder ------------------------------------------------------------------------------------------


def reference_readings_dbm(noise_mw, samples, seed, position, measurement, n, signal_mw):
    """The sounder of the module docstring, written out with a fresh generator per block."""
    block, row = divmod(measurement, 32)
    rng = np.random.Generator(np.random.Philox(key=[seed, (position << 32) | (block << 12) | n]))
    size = (32, n)
    z = (rng.standard_normal(size) + 1j * rng.standard_normal(size)) * np.sqrt(noise_mw / 2.0)
    q = rng.gamma(samples - 1, noise_mw, size) if samples > 1 else np.zeros(size)
    a = np.sqrt(samples * max(signal_mw, 0.0))
    return 10.0 * np.log10((np.abs(a + z[row]) ** 2 + q[row]) / samples)


@FAST
@given(
    seed=st.integers(0, 2**40),
    position=st.one_of(st.integers(0, 2000), st.integers(2**31 - 2, 2**32 - 1)),
    measurement=st.integers(0, 300),
    n=st.sampled_from([1, 5, 7, 8, 33]),
    samples=st.sampled_from([1, 2, 16]),
    signal_dbm=st.one_of(st.just(None), st.floats(-130.0, -20.0)),
)
def test_readings_are_the_reference_readings_bit_for_bit(seed, position, measurement, n, samples, signal_dbm):
    noise_mw = 1e-12
    signal_mw = 0.0 if signal_dbm is None else 10.0 ** (signal_dbm / 10.0)
    ref = reference_readings_dbm(noise_mw, samples, seed, position, measurement, n, signal_mw)
    s = EmulatedSounder(noise_mw, samples, seed, cache_blocks=2)
    fast = s.readings_dbm_tuple(signal_mw, position, measurement, n)
    assert type(fast) is tuple and all(type(v) is float for v in fast)
    assert list(fast) == ref.tolist()
    assert s.readings_dbm(signal_mw, position, measurement, n).tolist() == ref.tolist()
    assert (10.0 * np.log10(s.readings_mw(signal_mw, position, measurement, n))).tolist() == ref.tolist()


def test_a_small_cache_evicts_and_redraws_the_same_noise():
    s = EmulatedSounder(1e-12, 16, 7, cache_blocks=3)
    wanted = [(p, m) for p in range(6) for m in (0, 40, 70)]  # 18 blocks through a cache of 3
    first = [s.readings_dbm_tuple(1e-9, p, m, 5) for p, m in wanted]
    assert len(s._cache) == 3
    again = [s.readings_dbm_tuple(1e-9, p, m, 5) for p, m in reversed(wanted)][::-1]
    assert first == again
    assert first[0] == tuple(reference_readings_dbm(1e-12, 16, 7, 0, 0, 5, 1e-9).tolist())


# --- the UE's average -----------------------------------------------------------------------------------


def reference_mean_dbm(readings):
    r = np.asarray(readings, dtype=float)
    return float(10.0 * np.log10(np.mean(10.0 ** (r / 10.0))))


@FAST
@given(st.lists(st.floats(-160.0, 60.0), min_size=1, max_size=12))
def test_mean_dbm_is_the_numpy_mean_bit_for_bit(readings):
    assert mean_dbm(tuple(readings)) == reference_mean_dbm(readings)
    assert mean_dbm(np.array(readings)) == reference_mean_dbm(readings)


def test_mean_dbm_edge_values_follow_numpy():
    with np.errstate(divide="ignore", over="ignore"):
        assert mean_dbm([-math.inf] * 5) == -math.inf  # math.log10(0) would raise
        assert mean_dbm([5000.0, -60.0]) == math.inf  # 10 ** 500 overflows a float
        assert math.isnan(mean_dbm([math.nan, -60.0]))
    assert mean_dbm([-60, -61, -59]) == reference_mean_dbm([-60, -61, -59])  # ints too


# --- the channel's incremental update --------------------------------------------------------------


class DirectChannel:
    """The update written directly: v[c] @ (Gamma[c, new] - Gamma[c, old]) over the changed c."""

    def __init__(self, model, states):
        self.model, self.gamma = model, model.state_coefficients()
        self.rows = np.arange(model.m)
        self.states = np.array(states, np.uint8)
        self.v, self.h = None, 0j

    def move(self, v):
        self.v = v
        self.h = complex(v @ self.gamma[self.rows, self.states])

    def apply(self, new):
        new = np.asarray(new, np.uint8)
        c = np.flatnonzero(new != self.states)
        if self.v is not None and c.size:
            self.h += complex(self.v[c] @ (self.gamma[c, new[c]] - self.gamma[c, self.states[c]]))
        self.states = new.copy()

    def power_dbm(self):
        return float(10.0 * np.log10(self.model.bs_power_mw * abs(self.h) ** 2 + self.model.noise_mw))


ALPHABET_4 = [{"amplitude": 1.0, "phase_deg": p} for p in (0.0, 90.0, 180.0, 270.0)]


@pytest.mark.parametrize("cfg", [
    config(),
    config(scenario__impairments={"amplitude_std_db": 1.0, "phase_std_deg": 20.0, "failed_elements": 0.2, "seed": 3}),
    config(scenario__ris__alphabet=ALPHABET_4),
], ids=["1-bit", "impaired", "4-state"])
def test_incremental_h_is_the_direct_update_bit_for_bit(cfg):
    layout = layout_from_config(cfg)
    model = SignalModel.from_config(cfg, layout=layout)
    k = len(model.alphabet)
    rng = np.random.default_rng(11)
    masks = [m for _, m in layout.subgroup_masks()]
    v_all = model.element_phasors(rng.uniform([0.3, -0.2, -0.1], [1.2, 0.9, 0.1], (6, 3)))
    start = rng.integers(0, k, model.m)
    fast, direct = EmulatedChannel(model, start), DirectChannel(model, start)
    states = start.astype(np.uint8)
    fast.apply(states ^ 1 if k == 2 else (states + 1) % k)  # before the first move: no h yet
    direct.apply(states ^ 1 if k == 2 else (states + 1) % k)
    for v in v_all:
        fast.move(None, v)
        direct.move(v)
        for t in range(60):
            kind = t % 3
            if kind == 0:  # a subgroup switched, as Algorithm 1 does
                new = switch(fast.states, masks[rng.integers(len(masks))], k)
            elif kind == 1:  # a random configuration, as random_max does
                new = rng.integers(0, k, model.m).astype(np.uint8)
            else:  # the same configuration again: nothing changes
                new = fast.states.copy()
            fast.apply(new)
            direct.apply(new)
            assert fast.h == direct.h
            assert fast.power_dbm == direct.power_dbm()
            assert np.array_equal(fast.states, direct.states)
        # and physically: the running sum stays the full sum
        assert np.isclose(fast.h, v @ model.state_coefficients()[np.arange(model.m), fast.states], rtol=1e-9, atol=0)


def test_assigned_states_keep_the_update_right_and_bad_states_raise():
    cfg = config()
    layout = layout_from_config(cfg)
    model = SignalModel.from_config(cfg, layout=layout)
    v = model.element_phasors([0.6, 0.3, 0.0])[0]
    ch = EmulatedChannel(model)
    ch.states = np.ones(model.m, np.uint8)  # replaces the configuration outright
    direct = DirectChannel(model, np.ones(model.m))
    ch.move(None, v)
    direct.move(v)
    new = np.zeros(model.m, np.uint8)
    new[::3] = 1
    ch.apply(new)
    direct.apply(new)
    assert ch.h == direct.h
    bad = new.copy()
    bad[5] = 2  # a 1-bit RIS has states 0 and 1
    with pytest.raises(IndexError):
        ch.apply(bad)
    with pytest.raises(ValueError):
        ch.apply(new[:-1])
    assert ch.h == direct.h and np.array_equal(ch.states, new)  # a refused configuration changes nothing


@FAST
@given(k=st.sampled_from([2, 3, 4]), seed=st.integers(0, 1000))
def test_switch_with_a_vector_is_switch_with_the_mask(k, seed):
    rng = np.random.default_rng(seed)
    states = rng.integers(0, k, 50).astype(np.uint8)
    mask = rng.random(50) < 0.3
    out = switch_with(states, switch_vector(mask), k)
    assert out.dtype == np.uint8 and np.array_equal(out, switch(states, mask, k))
    assert np.array_equal(switch(states, np.flatnonzero(mask), k), switch(states, mask, k))
    if mask.any():
        assert not np.array_equal(out, states)


# --- CSV cells ----------------------------------------------------------------------------------------


@FAST
@given(st.one_of(
    st.text(alphabet=st.sampled_from(list('ab ,"\r\n;:\'_')), max_size=8),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-10**6, 10**6), st.booleans(), st.none(),
))
def test_csv_cell_is_what_csv_writer_writes(value):
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow(["x", fmt(value), "y"])
    assert buf.getvalue() == f"x,{csv_cell(value)},y\n"
    if isinstance(value, float):
        assert fmt_float(value) == fmt(value) == fmt(np.float64(value))


class CommaLabels(Algorithm):
    """Labels that need quoting in a CSV cell; otherwise Algorithm 1 on two fixed subgroups."""

    name = "comma_labels"

    def propose(self, kept, trial):
        mask = np.zeros(self.context.layout.num_elements, dtype=bool)
        mask[trial % 7 :: 9] = True
        label = ['plain', 'a,b', 'say "hi"', 'line\nbreak'][trial % 4]
        return switch(kept, mask, self.context.num_states), label


def small_run_config(algorithms):
    cfg = config(scan__points=[4, 5], scan__step_m=0.1)
    cfg["experiment"].update(thresholds_dbm=[-70.0, -45.0], mc_iterations=20, algorithms=algorithms)
    cfg["controller"]["max_trials"] = 12
    return cfg


def test_bulk_rows_are_the_rows_csv_appender_writes(tmp_path):
    """simulate formats rows with f-strings; the ue-agent writes them through CsvAppender.append."""
    from ris_testbed import simulate as sim

    cfg = small_run_config(["test_simperf:CommaLabels", "algorithm1"])
    run_simulation(cfg, tmp_path / "fast", plots=False, workers=1)
    # the same scans, each row through CsvAppender.append(trace_row / result_row)
    layout = layout_from_config(cfg)
    model = SignalModel.from_config(cfg, layout=layout)
    positions = sim.scan_positions(cfg)
    phasors = model.element_phasors(positions)
    with CsvAppender(tmp_path / "trace.csv", sim.TRACE_COLUMNS) as trace, \
            CsvAppender(tmp_path / "results.csv", sim.RESULT_COLUMNS) as results:
        results.append([[*positions[i], name, None, float(p[i]), None, None]
                        for name, p in baseline_powers(model, phasors, cfg).items() for i in range(len(positions))])
        for alg in sim.algorithms_of(cfg):
            for thr in cfg["experiment"]["thresholds_dbm"]:
                t_rows, r_rows = [], []
                sim.run_closed_loop(
                    sim.build_controller(cfg, layout, algorithm=alg),
                    sim.ue.UeCore(positions, thr, cfg["scan"]["repeats"]),
                    EmulatorCore(model, sim.make_sounder(cfg, model)), phasors,
                    on_trial=lambda rec: t_rows.append(sim.trace_row(alg, thr, positions[rec.position_index], rec)),
                    on_position=lambda rec: r_rows.append(sim.result_row(alg, thr, rec)),
                )
                results.append(r_rows)
                trace.append(t_rows)
    fast_trace = (tmp_path / "fast" / "trace.csv").read_text()
    assert '"a,b"' in fast_trace and '"say ""hi"""' in fast_trace  # the quoting was exercised
    assert fast_trace == (tmp_path / "trace.csv").read_text()
    assert (tmp_path / "fast" / "results.csv").read_text() == (tmp_path / "results.csv").read_text()


# --- workers -----------------------------------------------------------------------------------------


def test_worker_processes_write_the_same_files_as_one_process(tmp_path):
    cfg = small_run_config(["algorithm1", "random_max"])
    one = run_simulation(copy.deepcopy(cfg), tmp_path / "one", plots=False, workers=1)
    two = run_simulation(copy.deepcopy(cfg), tmp_path / "two", plots=False, workers=2)
    for name in ("results.csv", "trace.csv"):
        assert (tmp_path / "one" / name).read_bytes() == (tmp_path / "two" / name).read_bytes()
    assert (one.pop("workers"), two.pop("workers")) == (1, 2)
    one.pop("wall_time_s"), two.pop("wall_time_s")
    assert one == two
    assert json.loads((tmp_path / "two" / "summary.json").read_text())["algorithms"] == one["algorithms"]
    assert one["algorithms"]["algorithm1"]["-45"]["trials_per_position"] > 0  # the scans adapted


def test_workers_are_chosen_from_the_free_cpus(monkeypatch):
    from ris_testbed import simulate as sim

    monkeypatch.setattr(sim, "_usable_cpus", lambda: 4)
    # workers are forked, so a process with another thread runs in process; the suite's own
    # threads (its fork server's reader) are not the rule under test
    monkeypatch.setattr(sim.threading, "active_count", lambda: 2)
    assert sim._auto_workers(16, 1380, 0) == 1
    monkeypatch.setattr(sim.threading, "active_count", lambda: 1)
    assert sim._auto_workers(16, 1380, 0) == 4
    assert sim._auto_workers(3, 1380, 0) == 3  # no more workers than scans
    assert sim._auto_workers(16, 1380, 2) == 2  # two CPUs busy elsewhere
    assert sim._auto_workers(16, 1380, 7) == 1  # all busy: in process
    assert sim._auto_workers(16, 1380, None) == 4  # unknown load
    assert sim._auto_workers(4, 12, 0) == 1  # a small run is not worth the workers
    assert sim._auto_workers(1, 10**6, 0) == 1
    assert sim._running_elsewhere() is None or sim._running_elsewhere() >= 0


def test_a_failing_scan_in_a_worker_fails_the_run(tmp_path):
    cfg = small_run_config(["test_simperf:Exploding"])
    with pytest.raises(RuntimeError, match="boom"):
        run_simulation(cfg, tmp_path, plots=False, workers=2)


class Exploding(Algorithm):
    name = "exploding"

    def propose(self, kept, trial):
        raise RuntimeError("boom")


# --- the mc baseline ------------------------------------------------------------------------------------


def test_mc_baseline_does_not_depend_on_the_batch_size():
    cfg = config(scan__points=[5, 7], experiment__mc_iterations=40)
    model = SignalModel.from_config(cfg)
    from ris_core.model.scan import scan_positions

    v = model.element_phasors(scan_positions(cfg))
    gamma = model.state_coefficients()
    # one batch for the whole scan, the draws in one call
    rng = np.random.default_rng([cfg["experiment"]["seed"], 0x3C])
    s = rng.integers(0, 2, size=(len(v), 40, model.m))
    h = np.einsum("nm,nkm->nk", v, gamma[np.arange(model.m), s])
    ref = 10.0 * np.log10(model.bs_power_mw * np.max(np.abs(h), axis=1) ** 2 + model.noise_mw)
    assert baseline_powers(model, v, cfg)["mc"].tolist() == ref.tolist()
