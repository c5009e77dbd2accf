"""Several mobile UEs on one RIS (issue 30), in memory on the in-process net's virtual clock:
one UE in a `ues:` list writes today's rows, two identical UEs under joint sharing behave as one,
time-shared UEs adapt only in their slots and pay the switching, and no UE ever gets more than
its own exact optimum."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from channel_emulator.core import EmulatorTimings
from ris_controller.sharing import joint_bit
from ris_core.config import validate_config
from ris_core.errors import ConfigError
from ris_core.model.optimum import optimum_states
from ris_core.model.signal_model import SignalModel, layout_from_config, lin_to_db
from ris_core.net.protocol import Feedback
from ris_testbed.simulate_mobile import _MobileRun, mobile_scan
from ris_testbed.simulate_multi import multi_scan, ue_specs

# a small scan area (a 5 x 4 serpentine, 2 cm steps) at 0.3 m/s: under a second of scan time
BASE = {
    "scan": {"mode": "continuous", "hold_period_s": 0.01, "points": [5, 4], "speed_m_s": 0.3},
    "experiment": {"thresholds_dbm": [-60.0], "algorithms": ["algorithm1"]},
    "controller": {"max_trials": 20},
    "network": {"require_auth": False},
}
CROSS_A = [[0.34, 0.0, 0.0], [0.92, 0.9, 0.0]]
CROSS_B = [[0.92, 0.0, 0.0], [0.34, 0.9, 0.0]]


def _cfg(ues=None, **controller) -> dict:
    doc = copy.deepcopy(BASE)
    doc["controller"].update(controller)
    if ues is not None:
        doc["ues"] = ues
    return validate_config(doc)


def _setup(cfg):
    layout = layout_from_config(cfg)
    return layout, SignalModel.from_config(cfg, layout=layout), EmulatorTimings.from_config(cfg)


def _run(cfg, alg="algorithm1", thr=-60.0):
    layout, model, timings = _setup(cfg)
    text, per, counters = multi_scan(cfg, model, layout, ue_specs(cfg), alg, thr, timings)
    return text, per, counters, model


def _rows(text: str) -> list[list[str]]:
    return [line.split(",") for line in text.splitlines()]


def test_one_ue_in_a_list_writes_the_single_ue_rows():
    single = _cfg()
    layout, model, timings = _setup(single)
    from channel_emulator.sounder import EmulatedSounder

    sounder = EmulatedSounder(model.noise_mw, single["sounder"]["samples"], single["sounder"]["seed"], cache_blocks=64)
    expected, _ = mobile_scan(_MobileRun(single, layout, model, sounder, timings), "algorithm1", -60.0, 0.3)
    text, per, _, _ = _run(_cfg([{"id": "only"}]))
    rows = _rows(text)
    assert {r[-1] for r in rows} == {"only"}
    assert [",".join(r[:-1]) for r in rows] == expected.splitlines()
    assert "trial" in {r[7] for r in rows}  # the loop adapted: the comparison covers trials too


def test_joint_two_identical_ues_behave_like_one():
    one, _, _, _ = _run(_cfg([{"id": "a", "points_m": CROSS_A}]))
    two, per, counters, _ = _run(_cfg([{"id": "a", "points_m": CROSS_A},
                                       {"id": "b", "points_m": CROSS_A, "sounder_seed": 2}]))
    rows = _rows(two)
    a = [",".join(r[:-1]) for r in rows if r[-1] == "a"]
    b = [",".join(r[:-1]) for r in rows if r[-1] == "b"]
    assert a == [",".join(r[:-1]) for r in _rows(one)]
    assert b == a  # the same place, the same noise: the same bits, the same configurations
    assert counters["joint_adaptations"] == int(np.sum((per[0]["phase"] == "trial") & (per[0]["trial"] == 1)))
    assert counters["joint_adaptations"] >= 1


@pytest.mark.parametrize("rule", ["no_ue_worse", "majority", "weakest_ue"])
def test_joint_trials_collect_every_ues_bit(rule):
    _, per, counters, _ = _run(_cfg([{"id": "a", "points_m": CROSS_A}, {"id": "b", "points_m": CROSS_B}],
                                    joint_rule=rule))
    assert counters["joint_adaptations"] >= 1
    for i in (0, 1):  # every UE measured every trial of every joint adaptation
        trials = per[i]["trial"][per[i]["phase"] == "trial"]
        assert int(np.sum(trials == 1)) == counters["joint_adaptations"] or (
            # a UE's scan may end while the others still adapt: it leaves, and misses the rest
            counters["left"] > 0)
    t0 = per[0]["t_s"][per[0]["phase"] == "trial"]
    t1 = per[1]["t_s"][per[1]["phase"] == "trial"]
    n = min(len(t0), len(t1))
    assert n > 0 and np.allclose(t0[:n], t1[:n])  # one configuration: both measure each candidate together


def test_joint_rules_fold_the_bits():
    def fb(worse, above):
        return Feedback(1, 1, worse, above)

    bits = {0: fb(False, True), 1: fb(True, True), 2: fb(False, False)}
    assert joint_bit("no_ue_worse", bits) == (True, False)
    assert joint_bit("majority", bits) == (False, False)  # two of three not worse
    assert joint_bit("majority", {0: fb(False, True), 1: fb(True, True)})[0] is True  # a tie is no majority
    assert joint_bit("weakest_ue", bits)[0] is False  # UE 2 is the one below its threshold
    assert joint_bit("weakest_ue", {1: fb(True, True), 0: fb(False, True)})[0] is True  # none below: the first
    with pytest.raises(ValueError):
        joint_bit("loudest", bits)


@pytest.mark.parametrize("sharing", ["joint", "time_shared"])
def test_no_ue_gets_more_than_its_own_optimum(sharing):
    cfg = _cfg([{"id": "a", "points_m": CROSS_A}, {"id": "b", "points_m": CROSS_B}], sharing=sharing)
    text, _, _, model = _run(cfg)
    rows = _rows(text)
    pos = np.array([[float(r[1]), float(r[2]), float(r[3])] for r in rows])
    power = np.array([float(r[9]) for r in rows])
    _, h_opt = optimum_states(model.element_phasors(pos), model.state_coefficients())
    best = lin_to_db(model.signal_mw_from_h(h_opt) + model.noise_mw)
    assert len(rows) > 50
    assert np.all(power <= best + 1e-9)


@pytest.mark.parametrize("ues, words", [
    ([{"id": "a"}, {"id": "a"}], "ues[1].id"),
    ([{"id": f"u{i}"} for i in range(9)], "at most 8"),
])
def test_bad_ue_lists_are_one_line(ues, words):
    with pytest.raises(ConfigError) as err:
        _cfg(ues)
    assert words in str(err.value) and "\n" not in str(err.value)


def test_unknown_rule_is_one_line():
    with pytest.raises(ConfigError) as err:
        _cfg([{"id": "a"}], joint_rule="loudest")
    assert "controller.joint_rule" in str(err.value)


def test_config_check_exits_2_with_one_line(tmp_path, capsys):
    from daemon_harness import run_main
    from ris_testbed.cli import main as cli_main

    f = tmp_path / "c.yaml"
    f.write_text("scan: {mode: continuous}\nnetwork: {require_auth: false}\nues: [{id: a}, {id: a}]\n")
    run = run_main(cli_main, ["config", "--check", str(f)], capsys)
    assert run.returncode == 2 and len(run.stderr.strip().splitlines()) == 1 and "Traceback" not in run.stderr


def test_without_ues_the_config_is_todays():
    from ris_core.config import DEFAULTS

    cfg = _cfg()
    assert "ues" not in cfg and "sharing" not in cfg["controller"] and "ues" not in DEFAULTS
    assert "sharing" not in DEFAULTS["controller"]


def test_time_shared_ues_adapt_only_in_their_slots_and_pay_the_switching():
    slot_s = 0.08
    cfg = _cfg([{"id": "a", "points_m": CROSS_A}, {"id": "b", "points_m": CROSS_B}],
               sharing="time_shared", slot_s=slot_s)
    text, per, counters, _ = _run(cfg)
    origin, order = counters["origin_s"], [0, 1]

    def owner(t: float) -> int:
        return order[int((t - origin) // slot_s) % len(order)]

    # every Trigger and Feedback was served in its UE's own slot, and both UEs were served
    assert {i for i, _ in counters["served"]} == {0, 1}
    assert all(owner(t) == i for i, t in counters["served"])
    assert counters["deferred"] > 0  # some came outside their slot and waited for it
    # every measurement of a UE (hold, trial, after an adaptation) started inside its own slot:
    # a UE's scan time 0 is its first measurement, in its first window
    for i in order:
        first_s = origin + i * slot_s + 2 * (0.00625 + 0.001)  # its first window: after the lab timings' guard
        started = first_s + per[i]["t_s"]
        assert all(owner(x + 1e-9) == i for x in started.tolist())
        assert np.sum(per[i]["phase"] == "trial") > 0
    # a switch at (almost) every slot boundary, each charged the board's switching time
    assert counters["switches"] >= counters["slots"] - 2
    assert counters["switching_s"] >= counters["switches"] * 0.00625 - 1e-9
    assert counters["slots_of"]["0"] - counters["slots_of"]["1"] in (0, 1)
    # the controller's status counts every UE's trials (each UE's core), not the core in force
    assert counters["trials"] == sum(int(np.sum(per[i]["phase"] == "trial")) for i in order)


def test_one_time_shared_ue_is_one_ue():
    joint, _, _, _ = _run(_cfg([{"id": "a", "points_m": CROSS_A}]))
    shared, _, counters, _ = _run(_cfg([{"id": "a", "points_m": CROSS_A}], sharing="time_shared"))
    assert shared == joint and counters["switches"] == 0 and counters["deferred"] == 0


def test_a_run_is_deterministic():
    cfg = _cfg([{"id": "a", "points_m": CROSS_A}, {"id": "b", "points_m": CROSS_B}, {"id": "c", "offset_m": [0.1, 0.2, 0]}])
    assert _run(cfg)[0] == _run(cfg)[0]


def test_deploy_multi_ue_runs_with_simulate(tmp_path):
    import csv
    import json
    from pathlib import Path

    from ris_core.config import load_config
    from ris_testbed.simulate import run_simulation

    cfg = load_config(Path(__file__).resolve().parents[1] / "deploy" / "multi-ue.yaml")
    assert len(cfg["ues"]) == 3 and {u["speed_m_s"] for u in cfg["ues"]} == {0.3}
    run_simulation(cfg, tmp_path, plots=False)
    with open(tmp_path / "timeline.csv") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0])[-1] == "ue_id" and {r["ue_id"] for r in rows} == {"agv1", "agv2", "hand"}
    summary = json.loads((tmp_path / "summary.json").read_text())
    per_ue = summary["ues"]["algorithms"]["algorithm1"]["-60"]["per_ue"]
    assert set(per_ue) == {"agv1", "agv2", "hand"}
    for e in per_ue.values():  # no UE does better than its own oracle
        assert e["outage"] >= e["oracle"]["outage"] and e["median_dbm"] <= e["oracle"]["median_dbm"]


def test_ue_addresses_default_after_the_agents_and_must_differ():
    from ris_core.config import ue_addresses

    cfg = _cfg([{"id": "a"}, {"id": "b"}, {"id": "c", "port": 47900}])
    assert ue_addresses(cfg) == [("127.0.0.1", 47812), ("127.0.0.1", 47821), ("127.0.0.1", 47900)]
    with pytest.raises(ConfigError, match="share the address"):
        _cfg([{"id": "a"}, {"id": "b", "port": 47812}])
    with pytest.raises(ConfigError, match="share the address 127.0.0.1:47811"):  # the controller's
        _cfg([{"id": "a", "port": 47811}])


def test_joint_any_ue_below_its_threshold_starts_an_adaptation_and_every_ue_takes_part():
    # UE a is never below its threshold, UE b always: b asks, a is invited and answers every trial
    cfg = _cfg([{"id": "a", "points_m": CROSS_A, "threshold_dbm": -200.0},
                {"id": "b", "points_m": CROSS_A, "threshold_dbm": -20.0}])
    _, per, counters, _ = _run(cfg)
    trials_a = per[0]["t_s"][per[0]["phase"] == "trial"]
    trials_b = per[1]["t_s"][per[1]["phase"] == "trial"]
    assert counters["invitations"] >= 1 and counters["joint_adaptations"] >= 1
    assert len(trials_a) == len(trials_b) > 0 and np.array_equal(trials_a, trials_b)
