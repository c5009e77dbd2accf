"""The live view knows its run: one WatchState fed the batches of runs in a row, as the ue-agent,
the controller and /metrics would see them (in process); one process test of two runs in a row."""

import json
import re
from pathlib import Path

from prometheus_client import generate_latest
from prometheus_client.parser import text_string_to_metric_families

from ris_core.net.telemetry import ENDPOINT_COUNTERS, TelemetryBatcher
from ris_core.shell.telemetry_link import recorded_positions
from ris_testbed.watch.server import metrics_registry
from ris_testbed.watch.state import WatchState

REPO = Path(__file__).resolve().parents[1]
HASH1, HASH2 = "a1" * 32, "b2" * 32


class Ue:
    """A ue-agent process as its telemetry shows it: its batcher, its counts, its run identity."""

    def __init__(self, run_hash: str, out: str, boot: int) -> None:
        self.batcher = TelemetryBatcher("ue_agent")
        self.boot = boot
        self.identity = {"run_hash": run_hash, "out_dir": out, "algorithm": "algorithm1"}
        self.bits = [0, 0]
        self.adaptations = 0
        self.retransmissions = 0
        self.step = "moving"

    def trials(self, pos: int, bits: list[int]) -> None:
        self.adaptations += 1
        for n, worse in enumerate(bits, 1):
            self.bits[worse] += 1
            self.batcher.add(["trial", pos, n, f"G1_{n}", worse, -60.0 - worse, -61.0])

    def state(self, pos: int) -> dict:
        return {"step": self.step, "position_index": pos, "positions_total": 6, "trials": sum(self.bits),
                "kept_flips": self.bits[0], "reverted": self.bits[1], "adaptations": self.adaptations,
                "counters": {"retransmissions": self.retransmissions}} | self.identity

    def send(self, st: WatchState, now: float, pos: int, *, lose: bool = False) -> None:
        for msg in self.batcher.flush(now, self.state(pos)):
            if not lose:
                assert st.apply(msg.json, now, sender="ue_agent", boot=self.boot)


def _metrics(st: WatchState, now: float) -> dict[tuple[str, str], float]:
    text = generate_latest(metrics_registry(lambda: st, lambda: now)).decode()
    return {(s.name, s.labels.get("run", "")): s.value for f in text_string_to_metric_families(text)
            for s in f.samples}


def _totals_go_up(before: dict, after: dict) -> None:
    """Every ``_total`` series seen in both scrapes is at least what it was."""
    for key, value in after.items():
        if key[0].endswith("_total") and key in before:
            assert value >= before[key], f"{key} went down from {before[key]} to {value}"


def test_two_runs_under_one_watch_each_count_alone_and_every_total_only_goes_up():
    st = WatchState(4, 6, threshold_dbm=-60.0)
    ctl = TelemetryBatcher("controller")
    ctl_retrans = 0
    scrapes = []

    def controller(now):
        nonlocal ctl_retrans
        ctl_retrans += 3  # the controller lives across runs: its endpoint counters never restart
        # its own kept/reverted are since it started (across runs): not the run's
        (msg,) = ctl.flush(now, {"phase": "idle", "kept_flips": 999, "reverted": 999,
                                 "counters": {"retransmissions": ctl_retrans}})
        assert st.apply(msg.json, now, sender="controller", boot=7)

    run1 = Ue(HASH1, "/data/run1", boot=1000)
    for pos in range(6):
        run1.trials(pos, [0, 1, 1])
        run1.retransmissions += 1
        run1.batcher.add(["position", pos, -58.0, None, 3])
        run1.send(st, 1.0 + pos, pos + 1, lose=pos == 2)  # one batch lost on the way
        controller(1.0 + pos)
        scrapes.append(_metrics(st, 1.0 + pos))
        snap = st.snapshot(1.0 + pos)
        assert snap["trials"] == snap["kept_flips"] + snap["reverted"]
        assert snap["trials"] == sum(run1.bits) - (3 if pos == 2 else 0)  # the next batch's state catches up
    run1.step = "done"
    run1.send(st, 8.0, 6)
    snap = st.snapshot(30.0)  # long after: the ue-agent has exited
    assert snap["run"]["status"] == "finished" and snap["peers"]["ue_agent"]["state"] == "finished"
    assert snap["trials_per_s"] == 0 and snap["eta_s"] == 0
    assert snap["run"]["run_hash"] == HASH1 and snap["run"]["out_dir"] == "/data/run1" and snap["run"]["number"] == 1
    assert (snap["kept_flips"], snap["reverted"], snap["trials"]) == (6, 12, 18)
    assert snap["counters"]["retransmissions"] == 6 + 18  # the UE's 6, the controller's 18 (all in this run)
    first_id = snap["run"]["id"]

    run2 = Ue(HASH2, "/data/run2", boot=2000)
    run2.trials(0, [1, 0])
    run2.retransmissions = 1
    run2.send(st, 40.0, 0)
    controller(40.0)
    snap = st.snapshot(40.5)
    assert snap["run"]["number"] == 2 and snap["run"]["run_hash"] == HASH2 and snap["run"]["status"] == "running"
    assert (snap["trials"], snap["kept_flips"], snap["reverted"], snap["adaptations"]) == (2, 1, 1, 1)
    assert snap["positions_recorded"] == 0 and snap["position_index"] == 0
    assert [e[1] for e in snap["events"]] == ["trial", "trial"]  # the first run's are gone
    assert snap["counters"]["retransmissions"] == 1 + 3  # from the second run's start
    assert snap["peers"]["ue_agent"]["state"] == "moving"
    # a late batch of the first ue-agent process is not the second run's
    run1.batcher.add(["trial", 5, 9, "G1_9", 0, -50.0, -61.0])
    (late,) = run1.batcher.flush(41.0, run1.state(6))
    assert not st.apply(late.json, 41.0, sender="ue_agent", boot=run1.boot)
    assert st.snapshot(41.0)["trials"] == 2 and st.counters()["telemetry_stale"] == 1
    scrapes.append(_metrics(st, 41.0))
    ids = {k[1] for s in scrapes for k in s if k[0] == "ris_watch_trials_total"}
    assert ids == {first_id, snap["run"]["id"]} and first_id != snap["run"]["id"]
    for before, after in zip(scrapes, scrapes[1:]):
        _totals_go_up(before, after)
    info = [k for k in scrapes[-1] if k[0] == "ris_watch_run_info"]
    assert info == [("ris_watch_run_info", snap["run"]["id"])]
    assert scrapes[-1][("ris_watch_trials_total", snap["run"]["id"])] == 2


def test_a_resumed_run_is_a_new_run_that_shows_the_positions_recorded_before(tmp_path):
    st = WatchState(4, 6, threshold_dbm=-60.0)
    first = Ue(HASH1, "/data/run", boot=1000)
    first.trials(0, [0, 0, 1])
    first.batcher.add(["position", 0, -57.0, None, 3])
    first.send(st, 1.0, 1)
    before = _metrics(st, 1.0)
    # the same run resumed by a new ue-agent process: its counts start again, its map does not
    csv = tmp_path / "results.csv"
    csv.write_text("strategy,threshold_dbm,x_m,y_m,z_m,power_dbm,measured_dbm,trials\n"
                   "algorithm1,-60.0,0.5,0.1,0.0,-56.0,-57.0,3\nalgorithm1,-60.0,0.5,0.15,0.0,-55.0,-55.5,0\n"
                   "algorithm2,-60.0,0.5,0.15,0.0,-50.0,-50.0,0\n")
    positions = [[0.5, 0.1, 0.0], [0.5, 0.15, 0.0], [0.5, 0.2, 0.0]]
    events = recorded_positions(csv, positions, "algorithm1", -60.0, 2)
    assert events == [["position", 0, -57.0, -56.0], ["position", 1, -55.5, -55.0]]
    assert recorded_positions(tmp_path / "gone.csv", positions, "algorithm1", -60.0, 2) == []
    resumed = Ue(HASH1, "/data/run", boot=5000)
    for ev in events:
        resumed.batcher.add(ev)
    resumed.trials(2, [1])
    resumed.send(st, 50.0, 2)
    snap = st.snapshot(50.0)
    assert snap["run"]["number"] == 2 and snap["run"]["run_hash"] == HASH1
    assert snap["positions_recorded"] == 2 and sorted(snap["recorded"]) == [[0, -57.0], [1, -55.5]]
    assert snap["trials"] == snap["kept_flips"] + snap["reverted"] == 1
    after = _metrics(st, 50.0)
    _totals_go_up(before, after)  # the resumed run is another series: the first one's does not go down
    assert after[("ris_watch_trials_total", snap["run"]["id"])] == 1


def test_run_identity_is_checked_as_text_and_hex_never_taken_as_is():
    from ris_core.net.telemetry import TelemetryError, validate_batch

    good = Ue(HASH1, "/data/run", boot=1)
    (msg,) = good.batcher.flush(1.0, good.state(0))
    assert validate_batch(msg.json)["state"]["run_hash"] == HASH1
    for key, bad in (("run_hash", "<script>"), ("run_hash", "A1"), ("run_hash", ""), ("out_dir", "a\nb"),
                     ("out_dir", "x" * 513), ("algorithm", 3)):
        batch = msg.json | {"state": good.state(0) | {key: bad}}
        try:
            validate_batch(batch)
            raise AssertionError(f"{key}={bad!r:.20} was taken")
        except TelemetryError as exc:
            assert key in str(exc)


def test_a_replay_stops_at_its_totals():
    st = WatchState(4, 10, mode="replay", scan_mode="continuous", path_duration_s=91.9)
    st.event(["sample", 9301, 93.0, 0.5, 0.1, "trial", 1, -60.0, -59.0], 93.0)
    st.position_index = 9301
    st.finish()
    snap = st.snapshot(0.0)
    assert snap["scan_time_s"] == 91.9 and snap["position_index"] == 10 and snap["run"]["status"] == "finished"


def _served_names(st: WatchState) -> set[str]:
    return {name for name, _ in _metrics(st, 5.0)}


_PROMQL_WORDS = {"by", "without", "on", "ignoring", "group_left", "group_right", "offset", "bool", "and", "or",
                 "unless", "inf", "nan"}


def test_every_grafana_query_names_a_series_metrics_serves():
    """deploy/grafana's dashboard: each query's metric names are among what /metrics of a view
    that has seen one run serves (a renamed series would leave a panel empty, silently)."""
    st = WatchState(4, 6, threshold_dbm=-60.0, scan_mode="stop_and_go")
    ue = Ue(HASH1, "/data/run1", boot=1)
    ue.trials(0, [0, 1])
    ue.batcher.add(["position", 0, -58.0, None, 2])
    ue.send(st, 1.0, 1)
    ue.trials(1, [0])
    ue.send(st, 2.0, 2)  # progress: an ETA
    served = _served_names(st)
    doc = json.loads((REPO / "deploy" / "grafana" / "ris-testbed-watch.json").read_text())
    exprs = [t["expr"] for p in doc["panels"] for t in p.get("targets", [])]
    assert len(exprs) >= 6
    labels = {name: set(s.labels) for f in text_string_to_metric_families(
        generate_latest(metrics_registry(lambda: st, lambda: 5.0)).decode()) for s in f.samples for name in [s.name]}
    for v in doc["templating"]["list"]:
        if v["type"] == "query":  # label_values(series, label): the run picker
            series, label = re.fullmatch(r"label_values\((\w+),\s*(\w+)\)", v["query"]["query"]).groups()
            assert series in served and label in labels[series], v["query"]["query"]
    for expr in exprs:
        bare = re.sub(r'"(?:[^"\\]|\\.)*"', "", expr)  # label values
        bare = re.sub(r"\{[^}]*\}|\[[^\]]*\]", " ", bare)  # label matchers, ranges
        bare = re.sub(r"\b(by|without|on|ignoring|group_left|group_right)\s*\([^)]*\)", " ", bare)  # label lists
        names = [m.group(1) for m in re.finditer(r"\b([a-zA-Z_:][a-zA-Z0-9_:]*)\b(?!\s*\()", bare)
                 if m.group(1) not in _PROMQL_WORDS and not re.fullmatch(r"\d+[smhd]?", m.group(1))]
        assert names, f"{expr!r} names no series"
        for name in names:
            assert name in served, f"{expr!r}: {name} is not served by /metrics"


def test_two_runs_in_a_row_under_one_watch_the_second_a_resume(tmp_path):
    """A ue-agent run stopped (SIGTERM) after a few positions, then resumed by a new ue-agent on the
    same --out (the same run_hash: only its boot tells the runs apart), the emulator and controller
    running throughout: the view of the second shows only its own counters, the positions the first
    recorded, its identity, and `finished` at its end."""
    import csv
    import signal

    from ris_testbed.procs import DaemonSet, run_config
    from watch_harness import Watch, monitored_config, wait_for

    # 2 ms a reading: the resumed run lasts seconds, not the 0.4 s it takes flat out, so it is
    # greeted (and shows) before it ends however the watch's greetings fall
    cfg = monitored_config(points=(4, 5), emulator={"measurement_time_s": 0.002})
    path = run_config(cfg, tmp_path / "run.yaml")
    out = tmp_path / "out"

    def recorded() -> int:
        return max(0, sum(1 for _ in open(out / "results.csv")) - 1) if (out / "results.csv").exists() else 0

    with Watch("--config", str(path), log=tmp_path / "watch.log") as watch:
        d = DaemonSet(path, tmp_path / "logs")
        with d:
            d.start("emulator")
            d.start("controller")
            d.start("ue_agent", "--threshold-dbm", "-60", "--out", str(out))
            wait_for(lambda: recorded() >= 3, "three positions recorded", 60)
            d.procs["ue_agent"].send_signal(signal.SIGTERM)
            assert d.wait("ue_agent", 60) == 0
            first = wait_for(lambda: (s := watch.state())["positions_recorded"] == recorded() and s,
                             "the first run's last batch")
            n = recorded()
            assert n < 20 and first["run"]["number"] == 1 and first["run"]["status"] == "running"
            d.start("ue_agent", "--threshold-dbm", "-60", "--out", str(out))
            # the resumed run's first batch: a new run, which shows what the first one recorded
            second = wait_for(lambda: (s := watch.state())["run"]["number"] == 2 and s, "the second run")
            assert second["positions_recorded"] >= n
            assert d.wait("ue_agent", 120) == 0
            st = wait_for(lambda: (s := watch.state())["run"]["status"] == "finished" and s, "the second run finished")
            metrics = {(s.name, s.labels.get("run")): s.value
                       for f in text_string_to_metric_families(watch.get("metrics").decode()) for s in f.samples}
    with open(out / "trace.csv", newline="") as f:
        resumed_trials = sum(1 for r in csv.DictReader(f) if int(r["position_index"]) >= n)
    assert st["run"]["number"] == 2 and st["positions_recorded"] == 20 and st["run"]["out_dir"] == str(out)
    assert st["trials"] == st["kept_flips"] + st["reverted"] == resumed_trials  # the second run's alone
    assert st["run"]["run_hash"] == first["run"]["run_hash"] == json.loads((out / "run.json").read_text())["run_hash"]
    assert st["run"]["threshold_dbm"] == -60.0 and st["run"]["algorithm"] == "algorithm1"
    assert st["peers"]["ue_agent"]["state"] == "finished" and st["trials_per_s"] == 0
    assert metrics[("ris_watch_trials_total", st["run"]["id"])] == resumed_trials
    assert metrics[("ris_watch_run_finished", st["run"]["id"])] == 1
    assert ("ris_watch_trials_total", first["run"]["id"]) not in metrics  # the first run's series has ended


def test_every_endpoint_counter_the_view_sums_is_a_metrics_series():
    """ENDPOINT_COUNTERS is the one list of the daemons' endpoint counters: each the view sums
    (all but silences and send_errors) is served as a ``_total`` series, so a counter added there
    (spurious_retransmissions, issue 31) cannot be missing from /metrics."""
    st = WatchState(4, 6, threshold_dbm=-60.0, scan_mode="stop_and_go")
    ue = Ue(HASH1, "/data/run1", boot=1)
    ue.trials(0, [0, 1])
    ue.send(st, 1.0, 1)
    served = _served_names(st)
    summed = [k for k in ENDPOINT_COUNTERS if k not in ("silences", "send_errors")]
    assert "spurious_retransmissions" in summed
    for key in summed:
        assert f"ris_watch_{key}_total" in served, key
