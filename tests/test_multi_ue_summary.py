"""Results across several UEs (ris_core/records/multi_ue.py): per-UE outage, p10, recovery, lost
samples; Jain's fairness; the switching share; the console table."""

import csv
import io
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ris_core.records.multi_ue import (
    format_multi_ue, jain_index, summarise_multi_ue, switching_share, ue_columns, ue_entry,
)

FAST = settings(max_examples=80, deadline=None)


def rows(ue, powers, thr, t0=0.0, dt=0.1, **extra):
    return [{"ue_id": ue, "t_s": t0 + i * dt, "power_dbm": p, "threshold_dbm": thr, **extra}
            for i, p in enumerate(powers)]


# --- per UE, against hand-computed cases ---------------------------------------------------------


def test_outage_median_p10_and_recovery_by_hand():
    # threshold -60: below at t = 0.1, 0.2 (a drop recovered at 0.3) and at 0.5 (recovered at 0.6)
    p = [-50.0, -61.0, -62.0, -55.0, -58.0, -70.0, -40.0, -59.0, -52.0, -57.0]
    s = summarise_multi_ue(rows("7", p, -60.0))
    e = s["ues"]["7"]
    assert e["outage"] == pytest.approx(3 / 10)
    assert e["median_dbm"] == pytest.approx(-57.5)  # sorted: ..., -58, -57, ...: mean of the 5th and 6th
    # p10 of 10 samples, linear interpolation: -70 + 0.9 * (-62 + 70)
    assert e["p10_dbm"] == pytest.approx(-62.8)
    assert e["drops"] == 2 and e["unrecovered_drops"] == 0
    assert e["mean_recover_s"] == pytest.approx(((0.3 - 0.1) + (0.6 - 0.5)) / 2)
    assert e["samples"] == e["recorded"] == 10 and e["lost"] == 0
    assert e["duration_s"] == pytest.approx(0.9)


def test_a_drop_at_the_start_and_one_never_recovered():
    e = ue_entry([-65.0, -50.0, -50.0, -66.0, -67.0], -60.0, t_s=[0, 1, 2, 3, 4])
    assert e["drops"] == 2 and e["unrecovered_drops"] == 1
    assert e["mean_recover_s"] == pytest.approx(1.0)  # only the first drop recovered, after 1 s
    assert e["outage"] == pytest.approx(3 / 5)
    # exactly at the threshold is not an outage
    assert ue_entry([-60.0, -60.0], -60.0)["outage"] == 0.0


def test_lost_samples_are_dropped_and_counted_never_recorded():
    # csv cells: an empty cell is a lost sample; NaN too
    p = ["-50", "", "-70", "nan", "-50", "-65"]
    e = summarise_multi_ue(rows("a", p, "-60"))["ues"]["a"]
    assert e["samples"] == 6 and e["lost"] == 2 and e["recorded"] == 4
    assert e["outage"] == pytest.approx(2 / 4)  # a lost sample is neither below nor above
    assert e["median_dbm"] == pytest.approx(-57.5)  # of -70, -65, -50, -50
    # a loss inside a drop does not end it: below at t = 0.2, lost at 0.3, back at 0.4
    assert e["drops"] == 2 and e["unrecovered_drops"] == 1
    assert e["mean_recover_s"] == pytest.approx(0.2)
    # a UE that recorded nothing has no statistics, and does not count as the weakest
    s = summarise_multi_ue(rows("a", [-50.0, -70.0], -60.0) + rows("b", [math.nan, math.nan], -60.0))
    assert s["ues"]["b"]["outage"] is None and s["ues"]["b"]["lost"] == 2 and s["ues"]["b"]["recorded"] == 0
    assert s["weakest_ue"] == "a" and s["weakest_ue_outage"] == pytest.approx(0.5)
    assert s["jain_fairness"] == 1.0  # only one UE with a median


@FAST
@given(st.lists(st.one_of(st.floats(-90, -30), st.just(math.nan)), min_size=1, max_size=40), st.floats(-80, -40))
def test_outage_is_the_share_of_recorded_samples_below(powers, thr):
    e = ue_entry(powers, thr, t_s=np.arange(len(powers), dtype=float))
    rec = [p for p in powers if not math.isnan(p)]
    assert e["lost"] == len(powers) - len(rec) and e["recorded"] == len(rec)
    if not rec:
        assert e["outage"] is None and e["median_dbm"] is None and e["drops"] == 0
        return
    assert e["outage"] == pytest.approx(sum(p < thr for p in rec) / len(rec), abs=1e-6)
    assert e["p10_dbm"] <= e["median_dbm"] + 1e-9
    assert 0 <= e["unrecovered_drops"] <= 1 <= e["drops"] + (e["outage"] == 0)
    if e["mean_recover_s"] is not None:
        assert e["mean_recover_s"] >= 1.0  # samples are 1 s apart


def test_rows_in_any_order_and_any_shape_give_one_summary():
    a = rows(1, [-50.0, -70.0, -55.0], -60.0) + rows(2, [-45.0, -44.0, -80.0], -65.0, t0=0.05)
    shuffled = [a[i] for i in (4, 0, 5, 2, 1, 3)]  # interleaved: put back in time order per UE
    ref = summarise_multi_ue(a)
    assert summarise_multi_ue(shuffled) == ref
    # the same rows as read back from a csv file (strings), as a structured array, as columns
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(a[0]))
    w.writeheader()
    w.writerows(a)
    assert summarise_multi_ue(list(csv.DictReader(io.StringIO(buf.getvalue())))) == ref
    arr = np.array([(r["ue_id"], r["t_s"], r["power_dbm"], r["threshold_dbm"]) for r in a],
                   dtype=[("ue_id", int), ("t_s", float), ("power_dbm", float), ("threshold_dbm", float)])
    assert summarise_multi_ue(arr) == ref
    assert summarise_multi_ue({n: arr[n] for n in arr.dtype.names}) == ref
    assert list(ref["ues"]) == ["1", "2"] and ref["ues"]["2"]["threshold_dbm"] == -65.0
    json.dumps(ref)  # the summary is JSON as it is


def test_ue_order_is_numeric_and_thresholds_may_be_given_apart():
    a = rows("10", [-50.0], None) + rows("2", [-70.0], None) + rows("x", [-40.0], None)
    s = summarise_multi_ue(a, thresholds_dbm={10: -55.0, "2": -60.0, "x": -30.0})
    assert list(s["ues"]) == ["2", "10", "x"]
    assert s["weakest_ue_outage"] == 1.0 and s["weakest_ue"] == "2"  # the first of the tied UEs
    with pytest.raises(ValueError, match="UE 2 has no threshold"):
        summarise_multi_ue(a)
    with pytest.raises(ValueError, match="UE 1 has thresholds -65, -60"):
        summarise_multi_ue(rows(1, [-50.0], -60.0) + rows(1, [-50.0], -65.0, t0=1.0))
    with pytest.raises(ValueError, match="column power_dbm: 'loud' is not a number"):
        summarise_multi_ue(rows(1, ["loud"], -60.0))
    with pytest.raises(ValueError, match="no ue_id column"):
        summarise_multi_ue([{"power_dbm": -50.0, "threshold_dbm": -60.0}])


def test_trials_from_a_trials_column_or_from_trial_rows():
    s = summarise_multi_ue(rows(0, [-50.0, -70.0, -50.0], -60.0, trials=2))
    assert s["ues"]["0"]["trials"] == 6
    timeline = [dict(r, phase=ph) for r, ph in zip(rows(0, [-50.0, -70.0, -65.0, -50.0], -60.0),
                                                   ["hold", "trial", "trial", "hold"])]
    assert summarise_multi_ue(timeline)["ues"]["0"]["trials"] == 2
    assert summarise_multi_ue(rows(0, [-50.0], -60.0))["ues"]["0"]["trials"] is None


# --- across UEs ------------------------------------------------------------------------------------


def test_jain_by_hand():
    assert jain_index([3.0, 3.0, 3.0]) == 1.0
    assert jain_index([5.0, 0.0, 0.0, 0.0]) == pytest.approx(1 / 4)
    assert jain_index([1.0, 3.0]) == pytest.approx(16 / 20)
    assert jain_index([]) is None and jain_index([0.0, 0.0]) is None
    with pytest.raises(ValueError, match="non-negative"):
        jain_index([-50.0, -60.0])  # dBm handed over by mistake


@FAST
# values 0 or >= 1e-200 mW (-2000 dBm): a subnormal one times 1e-12 underflows to 0, which is a
# different input, not a scale of the same one
@given(st.lists(st.one_of(st.just(0.0), st.floats(1e-200, 1e3)), min_size=1, max_size=8), st.floats(1e-12, 1e9))
def test_jain_in_its_range_and_scale_invariant(x, scale):
    j = jain_index(x)
    if max(x) == 0:
        assert j is None
        return
    assert 1 / len(x) - 1e-12 <= j <= 1.0
    assert jain_index([scale * v for v in x]) == pytest.approx(j, rel=1e-9)


def test_jain_of_the_medians_is_computed_in_mw():
    # medians -50 and -60 dBm: 1e-5 and 1e-6 mW -> (1.1e-5)^2 / (2 * 1.01e-10) = 0.599...
    s = summarise_multi_ue(rows(0, [-50.0], -70.0) + rows(1, [-60.0], -70.0))
    assert s["jain_fairness"] == pytest.approx(1.21 / 2.02, abs=1e-6)
    # equal medians: 1, whatever the dB level
    s = summarise_multi_ue(rows(0, [-50.0, -40.0, -60.0], -70.0) + rows(1, [-50.0], -70.0))
    assert s["jain_fairness"] == 1.0
    # one UE with all the power (the others at a vanishing level): 1/N
    far = rows(0, [-40.0], -70.0) + [r for u in (1, 2, 3) for r in rows(u, [-250.0], -70.0)]
    assert summarise_multi_ue(far)["jain_fairness"] == pytest.approx(1 / 4, abs=1e-6)


@FAST
@given(st.lists(st.floats(-100, -20), min_size=1, max_size=8))
def test_jain_of_any_medians_lies_in_one_over_n_to_one(medians):
    s = summarise_multi_ue([r for u, m in enumerate(medians) for r in rows(u, [m], -60.0)])
    assert 1 / len(medians) - 1e-6 <= s["jain_fairness"] <= 1.0


def test_switching_share():
    # 10 switches of 2 ms, 10 slots of 18 ms: charged on top, 20 ms of 200 ms
    assert switching_share(10, 0.018, 0.002) == pytest.approx(0.1)
    assert switching_share(10, 0.020, 0.002, within_slots=True) == pytest.approx(0.1)
    assert switching_share(3, 0.02, 0.002, slots=12) == pytest.approx(0.006 / 0.246)
    assert switching_share(0, 0.02, 0.002, slots=50) == 0.0  # joint: never switches
    assert switching_share(4, 0.001, 0.002, within_slots=True) == 1.0
    assert switching_share(0, 0.02, 0.002) is None  # no slot, no time
    with pytest.raises(ValueError):
        switching_share(-1, 0.02, 0.002)
    s = summarise_multi_ue(rows(0, [-50.0], -60.0), switches=10, slot_s=0.018, switching_time_s=0.002)
    assert s["switching_share"] == pytest.approx(0.1)
    assert summarise_multi_ue(rows(0, [-50.0], -60.0))["switching_share"] is None


def test_format_multi_ue():
    a = rows(0, [-50.0, -70.0, -50.0], -60.0) + rows(1, [-45.0, math.nan], -65.0)
    s = summarise_multi_ue(a, switches=4, slot_s=0.018, switching_time_s=0.002)
    text = format_multi_ue(s)
    lines = text.splitlines()
    assert lines[0].split()[:5] == ["UE", "P_TS", "samples", "lost", "outage"]
    ue0 = lines[2].split()
    assert ue0[:5] == ["0", "-60", "3", "0", "33.3%"]
    ue1 = lines[3].split()
    assert ue1[:5] == ["1", "-65", "2", "1", "0.0%"]
    assert "weakest UE's outage 33.3 % (UE 0)" in text
    assert f"Jain's fairness of the median powers {s['jain_fairness']:.3f}" in text
    assert "switching 10.0 % of the time" in text
    assert len({len(line) for line in lines[:4]}) == 1  # the columns line up


def test_ue_columns_gives_time_ordered_arrays():
    a = rows("u", [-1.0, -2.0, -3.0], -60.0)
    cols = ue_columns(list(reversed(a)))
    np.testing.assert_array_equal(cols["u"]["power_dbm"], [-1.0, -2.0, -3.0])
    np.testing.assert_allclose(cols["u"]["t_s"], [0.0, 0.1, 0.2])
