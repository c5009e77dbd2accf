"""``kill -9`` of one daemon in the middle of a scan, then a restart: the scan goes on.

- controller: restores its kept configuration from ``controller.state_file`` and shows it;
- emulator: the controller sees the new boot id and pushes the configuration again, the UE moves
  to its position again; nothing of the lossless run changes;
- ue-agent: resumes after the last recorded position; results.csv and trace.csv are readable CSV
  ending at a complete position at the moment of the kill, and hold every position exactly once.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import time

import numpy as np

from ris_core.records.results import RESULT_COLUMNS, TRACE_COLUMNS
from ris_core.model.scan import scan_positions
from ris_core.records.groups import GROUP_MAX_POSITIONS
from ris_core.records.resume import prune_trace, recorded_positions

from test_reliability_support import (
    DaemonSet, fast_config, pause, reference_rows, rows, run_config, same_rows, start_three,
    status, wait_for, wait_positions,
)

THRESHOLD = -50.0


def _config(tmp_path, **kw):
    cfg = fast_config(points=(3, 3), max_trials=kw.pop("max_trials", 12), **kw)
    cfg["controller"]["state_file"] = str(tmp_path / "state" / "controller.json")
    (tmp_path / "state").mkdir()
    return cfg


@contextlib.contextmanager
def pause_mid_adaptation(d, path, timeout_s: float = 20.0):
    """SIGSTOP the ue-agent at a moment the controller is adapting (SIGCONT at the end).

    Past its first trial: the controller has had a Feedback, so whatever the UE sends it next in
    this adaptation is a Feedback (paused at trial 1, the UE may not have had the trigger's reply
    yet, and its retransmitted Trigger would rightly start a fresh adaptation)."""
    deadline = time.monotonic() + timeout_s
    while True:
        with pause(d, "ue_agent"):
            ctl = status(path, ("controller",))["controller"]
            if ctl["state"] == "adapting" and ctl["trial"] >= 2:
                yield
                return
        assert time.monotonic() < deadline, "the controller never seemed to adapt"
        time.sleep(0.005)


def _packed(states) -> str:
    return bytes(np.packbits(np.asarray(states, dtype=bool))).hex()


def _check_complete_scan(cfg, out, st) -> None:
    """Every position exactly once, in scan order; every position's trials in the trace once."""
    res = rows(out / "results.csv")
    want = scan_positions(cfg)
    assert len(res) == len(want)
    got = np.array([[float(r["x_m"]), float(r["y_m"]), float(r["z_m"])] for r in res])
    assert np.allclose(got, want)
    trace = rows(out / "trace.csv")
    per_position = [sum(1 for t in trace if int(t["position_index"]) == i) for i in range(len(want))]
    assert per_position == [int(r["trials"]) for r in res]
    assert [int(t["position_index"]) for t in trace] == sorted(int(t["position_index"]) for t in trace)
    for i in range(len(want)):
        assert [int(t["trial"]) for t in trace if int(t["position_index"]) == i] == list(
            range(1, per_position[i] + 1))
    # the RIS ends with what the controller kept
    assert st["controller"]["state"] == "idle"
    assert st["emulator"]["configuration"] == st["controller"]["kept"]


def test_controller_kill9_restores_the_kept_configuration_and_the_scan_goes_on(tmp_path):
    # readings that take 2 ms: an adaptation lasts long enough to be caught mid-way (without,
    # the whole scan can end within one group of records, before the second position is on disk)
    cfg = _config(tmp_path, emulator={"measurement_time_s": 0.002})
    path = run_config(cfg, tmp_path / "run.yaml")
    out = tmp_path / "out"
    state_file = tmp_path / "state" / "controller.json"
    with DaemonSet(path, tmp_path / "logs") as d:
        start_three(d, out, THRESHOLD)
        wait_positions(out, 2)
        wait_for(state_file.exists, 20, "the first state file (written when an adaptation ends)")
        with pause_mid_adaptation(d, path):  # freeze the scan so what the RIS shows can be checked
            d.kill("controller")
            saved = json.loads(state_file.read_text())  # written atomically: always whole JSON
            d.start("controller")
            wait_for(lambda: status(path, ("emulator",))["emulator"]["config_id"] > 0
                     and status(path, ("controller",))["controller"]["config_id"] == saved["config_id"] + 1,
                     20, "the restarted controller to show its configuration")
            st = status(path, ("emulator", "controller"))
            # the restored kept configuration is the saved one and it is what the RIS shows
            assert st["controller"]["kept"] == _packed(saved["kept"]) == st["emulator"]["configuration"]
            assert st["controller"]["state"] == "idle"
        assert d.wait("ue_agent", 60) == 0, d.tail("ue_agent")
        st = status(path, ("emulator", "controller"))
    assert '"event": "state_restored"' in (tmp_path / "logs" / "controller.log").read_text()
    # the UE's feedback for the trial running at the crash is refused as stale by the new process:
    # that adaptation ends there and the UE records what the RIS shows (the restored configuration)
    assert '"event": "controller_refused"' in (tmp_path / "logs" / "ue_agent.log").read_text()
    _check_complete_scan(cfg, out, st)
    # written again after the restart, still whole JSON, naming the configuration finally kept
    assert _packed(json.loads(state_file.read_text())["kept"]) == st["controller"]["kept"]


def test_emulator_kill9_is_detected_and_gets_the_configuration_again(tmp_path):
    cfg = _config(tmp_path)
    path = run_config(cfg, tmp_path / "run.yaml")
    out = tmp_path / "out"
    with DaemonSet(path, tmp_path / "logs") as d:
        start_three(d, out, THRESHOLD)
        wait_positions(out, 2)
        d.kill("emulator")
        d.start("emulator")
        assert d.wait("ue_agent", 60) == 0, d.tail("ue_agent")
        st = status(path, ("emulator", "controller"))
    ctl = st["controller"]
    assert ctl["counters"]["peer_restarts"] >= 1 and ctl["repushed"] >= 1
    assert '"event": "ris_restarted_repushed"' in (tmp_path / "logs" / "controller.log").read_text()
    _check_complete_scan(cfg, out, st)
    # The restarted emulator starts from nothing, but the configuration and the position are given
    # back before anything is measured, and the noise is keyed by (position, measurement): the
    # lossless run's rows, up to float rounding of a channel recomputed from scratch.
    want_results, want_trace = reference_rows(path, tmp_path / "sim")
    assert same_rows(rows(out / "results.csv"), want_results, tol=2e-6)
    assert same_rows(rows(out / "trace.csv"), want_trace, tol=2e-6)


def _assert_whole_csv(path, columns, *, allow_empty=False):
    data = path.read_bytes()
    assert data.endswith(b"\n")  # never a torn last line
    table = list(csv.reader(data.decode().splitlines()))
    assert tuple(table[0]) == columns
    for row in table[1:]:
        assert len(row) == len(columns)
    return [dict(zip(columns, r)) for r in table[1:]]


def test_ue_agent_kill9_leaves_whole_files_and_the_resumed_scan_records_each_position_once(tmp_path):
    cfg = _config(tmp_path)
    path = run_config(cfg, tmp_path / "run.yaml")
    out = tmp_path / "out"
    with DaemonSet(path, tmp_path / "logs") as d:
        start_three(d, out, THRESHOLD)
        for killed_after in (2, 5):  # two crashes at different points of the scan
            wait_positions(out, killed_after)
            d.kill("ue_agent")
            res = _assert_whole_csv(out / "results.csv", RESULT_COLUMNS)
            trace = _assert_whole_csv(out / "trace.csv", TRACE_COLUMNS)
            n = len(res)
            assert n >= killed_after
            # the trace ends at a complete position: everything before the last recorded position
            # is complete, and nothing lies beyond the group being recorded at the kill (positions
            # are written in groups: ris_core/records/groups.py)
            assert all(int(t["position_index"]) < n + GROUP_MAX_POSITIONS for t in trace)
            for i in range(n):
                assert sum(1 for t in trace if int(t["position_index"]) == i) == int(res[i]["trials"])
            d.start("ue_agent", "--threshold-dbm", str(THRESHOLD), "--out", str(out))
        assert d.wait("ue_agent", 60) == 0, d.tail("ue_agent")
        st = status(path, ("emulator", "controller"))
    log = (tmp_path / "logs" / "ue_agent.log").read_text()
    assert log.count('"event": "resuming"') == 2
    _check_complete_scan(cfg, out, st)


def test_resume_ignores_a_torn_row_and_drops_trials_of_an_unrecorded_position(tmp_path):
    """The crash window between writing a position's trials and its result row."""
    strategy, thr = "algorithm1", THRESHOLD
    res = tmp_path / "results.csv"
    trace = tmp_path / "trace.csv"
    res.write_text(",".join(RESULT_COLUMNS) + "\n"
                   + f"0.1,0.2,0.0,{strategy},{thr},-60.0,-60.1,1\n"
                   + f"0.1,0.3,0.0,{strategy},{thr},-6")  # torn: not a recorded position

    def trial(pos, k):
        return f"{strategy},{thr},{pos},0.1,0.2,0.0,{k},G1_{k},0,-61.0,-62.0,1,-61.0\n"

    other = f"random_max,{thr},5,0.1,0.2,0.0,1,x,0,-61.0,-62.0,1,-61.0\n"  # another run's row: kept
    trace.write_text(",".join(TRACE_COLUMNS) + "\n" + trial(0, 1) + other + trial(1, 1) + trial(1, 2)
                     + f"{strategy},{thr},1,0.1")  # position 1 is not in results.csv, plus a torn line
    start = recorded_positions(res, strategy, thr, [[0.1, 0.2, 0.0], [0.1, 0.3, 0.0]])
    assert start == 1
    assert prune_trace(trace, strategy, thr, start) == 2
    kept = _assert_whole_csv(trace, TRACE_COLUMNS)
    assert [(r["strategy"], r["position_index"]) for r in kept] == [(strategy, "0"), ("random_max", "5")]
    assert prune_trace(trace, strategy, thr, start) == 0  # idempotent
    assert not math.isnan(float(kept[0]["measured_dbm"]))
