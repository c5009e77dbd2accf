"""Several UEs in the live view (issue #30): one WatchState fed the batches of two ue-agent processes
(instances 0 and 1 of `ues:`, each with its own boot), as the monitor hands them over. Each UE is
kept apart: its position, power trace, state and counters are its own and only go up."""

from ris_core.net.telemetry import TelemetryBatcher, validate_batch
from ris_testbed.watch.state import WatchState

HASH = "c3" * 32


class MovingUe:
    """One UE's ue-agent on a continuous scan: samples along its path, trials when it adapts."""

    def __init__(self, instance: int, ue_id: str, boot: int, y_m: float) -> None:
        self.instance, self.ue_id, self.boot, self.y_m = instance, ue_id, boot, y_m
        self.batcher = TelemetryBatcher("ue_agent")
        self.t_s = 0.0
        self.bits = [0, 0]
        self.adaptations = 0
        self.step = "moving"
        self.x_m = 0.0

    def samples(self, n: int, power_dbm: float) -> None:
        for _ in range(n):
            self.t_s += 0.1
            self.x_m += 0.01
            self.batcher.add(["sample", int(self.t_s * 10), self.t_s, self.x_m, self.y_m, "hold", 0, power_dbm, None])

    def adapt(self, bits: list[int], power_dbm: float) -> None:
        self.adaptations += 1
        self.step = "trial"
        for n, worse in enumerate(bits, 1):
            self.bits[worse] += 1
            self.batcher.add(["trial", 0, n, f"G1_{n}", worse, power_dbm - worse, power_dbm, self.t_s])

    def state(self) -> dict:
        return {"scan_mode": "continuous", "step": self.step, "position_index": int(self.t_s * 10),
                "positions_total": 100, "scan_time_s": self.t_s, "path_duration_s": 10.0, "ue_x_m": self.x_m,
                "ue_y_m": self.y_m, "trials": sum(self.bits), "kept_flips": self.bits[0], "reverted": self.bits[1],
                "adaptations": self.adaptations, "run_hash": HASH, "out_dir": f"runs/{self.ue_id}",
                "algorithm": "algorithm1", "ue_id": self.ue_id}

    def send(self, st: WatchState, now: float, *, boot: int | None = None) -> list[bool]:
        return [st.apply(msg.json, now, sender="ue_agent", boot=self.boot if boot is None else boot,
                         instance=self.instance) for msg in self.batcher.flush(now, self.state())]


def _state() -> WatchState:
    return WatchState(16, 100, threshold_dbm=-70.0, scan_mode="continuous", path_duration_s=10.0)


def _ue(snap: dict, instance: int) -> dict:
    (entry,) = [u for u in snap["ues"] if u["instance"] == instance]
    return entry


def test_the_ue_id_passes_the_telemetry_schema():
    batch = {"v": 1, "source": "ue_agent", "seq": 1, "t": 2.0, "t_prev": 1.0, "events": [],
             "state": {"step": "moving", "ue_id": "ue-b"}}
    assert validate_batch(batch)["state"]["ue_id"] == "ue-b"


def test_one_ue_without_ues_has_one_entry_as_the_run_shows_it():
    st = _state()
    ue = MovingUe(0, "x", boot=5, y_m=0.0)
    ue.samples(3, -65.0)
    ue.adapt([0, 1], -64.0)
    assert ue.send(st, 1.0) == [True]
    snap = st.snapshot(1.0)
    (only,) = snap["ues"]
    assert only["instance"] == 0 and only["trials"] == snap["trials"] == 2
    assert (only["kept_flips"], only["reverted"]) == (snap["kept_flips"], snap["reverted"]) == (1, 1)
    assert only["ue_x_m"] == snap["ue_x_m"] and only["state"] == "adapting"
    assert not any(e[1] == "ue" for e in snap["events"])  # one UE's trace is the run's events, as before


def test_two_ues_are_kept_apart_and_the_second_is_not_stale():
    st = _state()
    a = MovingUe(0, "ue-a", boot=900, y_m=0.0)
    b = MovingUe(1, "ue-b", boot=100, y_m=2.0)  # an older boot than the first UE's: another process, not stale
    a.samples(4, -60.0)
    b.samples(7, -80.0)
    b.adapt([1, 1, 0], -79.0)
    assert a.send(st, 1.0) == [True]
    assert b.send(st, 1.0) == [True]
    snap = st.snapshot(1.0)
    assert snap["counters"]["telemetry_stale"] == 0
    first, second = _ue(snap, 0), _ue(snap, 1)
    assert (first["id"], second["id"]) == ("ue-a", "ue-b")
    # the run's numbers are the first UE's only; the second UE's are its own
    assert snap["trials"] == first["trials"] == 0 and snap["adaptations"] == 0
    assert (second["trials"], second["kept_flips"], second["reverted"], second["adaptations"]) == (3, 1, 2, 1)
    assert snap["ue_y_m"] == first["ue_y_m"] == 0.0 and second["ue_y_m"] == 2.0
    assert first["last_power_dbm"] == -60.0 and second["last_power_dbm"] == -79.0
    assert (first["state"], second["state"]) == ("holding", "adapting")
    # the second UE's power trace: its own events, tagged with its instance, its powers only
    trace = [e for e in snap["events"] if e[1] == "ue"]
    assert len(trace) == 10 and {e[4] for e in trace} == {1}
    assert sorted(e[3] for e in trace) == [-80.0] * 9 + [-79.0]  # 7 samples, then trials -80, -80, -79
    assert all(e[3] == -60.0 for e in snap["events"] if e[1] == "sample")  # the first UE's samples are its own
    assert snap["run"]["out_dir"] == "runs/ue-a"  # the run's identity stays the first UE's


def test_counters_are_per_ue_and_only_go_up():
    st = _state()
    a = MovingUe(0, "ue-a", boot=1, y_m=0.0)
    b = MovingUe(1, "ue-b", boot=2, y_m=2.0)
    seen = {0: [], 1: []}
    for k in range(6):
        a.samples(2, -60.0)
        if k % 2:
            a.adapt([0], -59.0)
        b.adapt([1, 0], -70.0)
        a.send(st, float(k))
        b.send(st, float(k))
        snap = st.snapshot(float(k))
        for i in (0, 1):
            u = _ue(snap, i)
            seen[i].append((u["trials"], u["kept_flips"], u["reverted"], u["adaptations"], u["batches"]))
    for i in (0, 1):
        for before, after in zip(seen[i], seen[i][1:]):
            assert all(x <= y for x, y in zip(before, after)), (i, before, after)
    assert seen[0][-1][:4] == (3, 3, 0, 3) and seen[1][-1][:4] == (12, 6, 6, 6)
    assert seen[0][-1][4] == seen[1][-1][4] == 6


def test_a_late_batch_of_a_ues_earlier_process_is_stale_for_that_ue_only():
    st = _state()
    a = MovingUe(0, "ue-a", boot=50, y_m=0.0)
    b = MovingUe(1, "ue-b", boot=10, y_m=2.0)
    b.adapt([0, 0], -70.0)
    assert b.send(st, 1.0) == [True]
    b.boot = 20  # the second UE's ue-agent restarted: its new process starts it afresh
    b.bits, b.adaptations = [0, 0], 0
    b.adapt([1], -71.0)
    assert b.send(st, 2.0) == [True]
    assert _ue(st.snapshot(2.0), 1)["trials"] == 1
    b.adapt([0], -72.0)
    assert b.send(st, 2.5, boot=10) == [False]  # late, of its earlier process
    a.samples(1, -60.0)
    assert a.send(st, 3.0) == [True]  # the first UE's batches, whatever its boot against the second's
    snap = st.snapshot(3.0)
    assert snap["counters"]["telemetry_stale"] == 1
    assert _ue(snap, 1)["stale"] == 1 and _ue(snap, 0)["stale"] == 0
    assert _ue(snap, 1)["trials"] == 1 and snap["trials"] == 0


def test_a_ue_unheard_is_silent_and_a_done_one_finished():
    st = _state()
    a = MovingUe(0, "ue-a", boot=1, y_m=0.0)
    b = MovingUe(1, "ue-b", boot=2, y_m=2.0)
    a.samples(1, -60.0)
    b.samples(1, -70.0)
    a.send(st, 0.0)
    b.send(st, 0.0)
    b.step = "done"
    b.samples(1, -70.0)
    b.send(st, 1.0)
    a.samples(1, -60.0)
    a.send(st, 10.0)
    snap = st.snapshot(10.0)
    assert _ue(snap, 0)["state"] == "holding" and _ue(snap, 1)["state"] == "finished"
    assert _ue(st.snapshot(13.0), 0)["state"] == "silent"


def test_three_ue_agents_over_udp_each_shown_with_its_own_counts(tmp_path):
    """The real daemons (deploy/multi-ue.yaml's three UEs, cut short) and a watch: every UE's
    ue-agent is greeted and shown by its id, none is stale, and each UE's counts are those of its
    own run directory (its timeline rows and trials), never another's."""
    import csv

    from ris_core.config import load_config
    from ris_testbed import procs
    from ris_testbed.procs import DaemonSet, free_udp_ports, run_config
    from test_multi_ue_daemons import multi_config
    from watch_harness import Watch, wait_for

    path, _ = multi_config(tmp_path)
    doc = {k: v for k, v in load_config(str(path)).items() if not k.startswith("_")}
    doc["network"]["monitor"] = {"host": "127.0.0.1", "port": free_udp_ports(1)[0]}
    path = run_config(doc, tmp_path / "watched.yaml")
    names = {u["id"]: f"ue_{u['id']}" for u in doc["ues"]}
    for name in names.values():
        procs.DAEMONS.setdefault(name, "ue_agent.daemon")
    with Watch("--config", str(path), log=tmp_path / "watch.log") as watch:
        with DaemonSet(path, tmp_path / "logs") as d:
            d.start("emulator")
            d.start("controller")
            for ue, name in names.items():
                d.start(name, "--ue", ue, "--out", str(tmp_path / ue))
            assert {ue: d.wait(name, 180) for ue, name in names.items()} == {ue: 0 for ue in names}
        own = {}
        for ue in names:
            with open(tmp_path / ue / "timeline.csv", newline="") as f:
                rows = list(csv.DictReader(f))
            own[ue] = (len(rows), sum(r["phase"] == "trial" for r in rows), "finished")
        assert all(n > 0 and trials > 0 for n, trials, _ in own.values())

        def shown():
            st = watch.state()
            return {u["id"]: (u["samples"], u["trials"], u["state"]) for u in st["ues"]} == own and st

        st = wait_for(shown, "every UE shown with its own run's counts")
    assert [u["instance"] for u in st["ues"]] == [0, 1, 2]
    assert st["counters"]["telemetry_stale"] == 0 and all(u["stale"] == 0 for u in st["ues"])
    assert st["run"]["out_dir"] == str(tmp_path / doc["ues"][0]["id"])  # the run shown is the first UE's
    # the replay of the three ue-agents' run directories shows every UE as the live view ended
    from ris_testbed.watch.replay import load_runs

    replayed = load_runs([tmp_path / ue for ue in names])[0].snapshot(0.0)
    assert {u["id"]: (u["samples"], u["trials"], u["state"]) for u in replayed["ues"]} == own
    live = {u["id"]: u for u in st["ues"]}
    for u in replayed["ues"]:
        same = ("instance", "samples", "trials", "adaptations", "ue_x_m", "ue_y_m", "positions_total", "path_duration_s")
        assert {k: u[k] for k in same} == {k: live[u["id"]][k] for k in same}, u["id"]
    assert replayed["run"]["out_dir"] == st["run"]["out_dir"] and replayed["run"]["run_hash"] == st["run"]["run_hash"]


def _ue_metrics(st: WatchState, now: float) -> dict[tuple[str, str, str], float]:
    from prometheus_client import generate_latest
    from prometheus_client.parser import text_string_to_metric_families

    from ris_testbed.watch.server import metrics_registry

    text = generate_latest(metrics_registry(lambda: st, lambda: now)).decode()
    return {(s.name, s.labels["ue"], s.labels["run"]): s.value for f in text_string_to_metric_families(text)
            for s in f.samples if s.name.startswith("ris_watch_ue_")}


def test_metrics_has_each_ues_series_by_its_id_and_a_restarted_ue_is_a_new_series():
    st = _state()
    a = MovingUe(0, "ue-a", boot=1, y_m=0.0)
    b = MovingUe(1, "ue-b", boot=2, y_m=2.0)
    a.samples(2, -60.0)
    a.adapt([0], -59.0)
    b.adapt([1, 0, 1], -70.0)
    a.send(st, 1.0)
    b.send(st, 1.0)
    first = _ue_metrics(st, 1.5)
    run_a = st.snapshot(1.5)["run"]["id"]
    assert first[("ris_watch_ue_trials_total", "ue-a", run_a)] == 1
    assert first[("ris_watch_ue_trials_total", "ue-b", "1-" + HASH[:8])] == 3
    assert first[("ris_watch_ue_reverted_total", "ue-b", "1-" + HASH[:8])] == 2
    assert first[("ris_watch_ue_last_power_dbm", "ue-b", "1-" + HASH[:8])] == -71.0  # its last trial, worse
    assert first[("ris_watch_ue_up", "ue-a", run_a)] == first[("ris_watch_ue_up", "ue-b", "1-" + HASH[:8])] == 1
    # ue-b restarts (a larger boot): its counts start again, under a series of their own
    b2 = MovingUe(1, "ue-b", boot=3, y_m=2.0)
    b2.adapt([0], -65.0)
    b2.send(st, 2.0)
    after = _ue_metrics(st, 2.5)
    assert after[("ris_watch_ue_trials_total", "ue-b", "2-" + HASH[:8])] == 1
    assert ("ris_watch_ue_trials_total", "ue-b", "1-" + HASH[:8]) not in after
    for key, value in after.items():  # every series seen in both scrapes only went up
        if key[0].endswith("_total") and key in first:
            assert value >= first[key], key


def test_metrics_has_each_ues_rate_and_eta_as_its_row_says():
    st = _state()
    a = MovingUe(0, "ue-a", boot=1, y_m=0.0)
    b = MovingUe(1, "ue-b", boot=2, y_m=2.0)
    for k in range(3):
        a.samples(1, -60.0)
        b.samples(4, -70.0)
        b.adapt([0, 1, 1], -69.0)
        a.send(st, float(k))
        b.send(st, float(k))
    metrics, rows = _ue_metrics(st, 2.0), {u["id"]: u for u in st.ues(2.0)}
    run_b = "1-" + HASH[:8]
    assert rows["ue-b"]["trials_per_s"] > 0 and rows["ue-b"]["eta_s"] is not None
    assert metrics[("ris_watch_ue_trials_per_second", "ue-b", run_b)] == rows["ue-b"]["trials_per_s"]
    assert metrics[("ris_watch_ue_eta_seconds", "ue-b", run_b)] == rows["ue-b"]["eta_s"]
    assert metrics[("ris_watch_ue_trials_per_second", "ue-a", st.run_identity()["id"])] == 0.0


def test_one_ue_has_no_per_ue_series():
    st = _state()
    a = MovingUe(0, "ue-a", boot=1, y_m=0.0)
    a.adapt([0], -59.0)
    a.send(st, 1.0)
    assert _ue_metrics(st, 1.5) == {}


def test_every_ue_has_its_own_progress_rate_and_eta():
    """Issue 30: each UE's row has its own progress (scan time of its path), trials/s and ETA, by
    the first UE's rules; the first's are the run's (the top-level keys), never another's."""
    import pytest

    st = _state()
    a = MovingUe(0, "ue-a", boot=1, y_m=0.0)
    b = MovingUe(1, "ue-b", boot=2, y_m=2.0)
    a_first = b_first = None
    for k in range(6):  # a batch a second: a moves 0.2 s of its path per second, b 0.5 s and adapts
        a.samples(2, -60.0)
        b.samples(5, -70.0)
        b.adapt([0, 1], -69.0)
        a.send(st, float(k))
        b.send(st, float(k))
        a_first = a.t_s if a_first is None else a_first
        b_first = b.t_s if b_first is None else b_first
    snap = st.snapshot(5.0)
    first, second = _ue(snap, 0), _ue(snap, 1)
    for key in ("positions_total", "path_duration_s", "trials_per_s", "eta_s"):
        assert first[key] == snap[key], key  # the first UE's progress is the run's
    assert first["scan_time_s"] == snap["scan_time_s"] == round(a.t_s, 4)
    assert second["scan_time_s"] == round(b.t_s, 4) and second["path_duration_s"] == 10.0
    assert second["positions_total"] == 100 and second["position_index"] == int(b.t_s * 10)
    # trials/s over the last 3 s: its 2 a second; none for the first UE, which never adapted
    assert second["trials_per_s"] == pytest.approx(2.0) and first["trials_per_s"] == 0.0
    # ETA: what is left of its own path at the rate its own scan time advanced
    assert second["eta_s"] == pytest.approx((10.0 - b.t_s) / ((b.t_s - b_first) / 5.0), abs=0.05)
    assert first["eta_s"] == pytest.approx((10.0 - a.t_s) / ((a.t_s - a_first) / 5.0), abs=0.05)
    assert second["eta_s"] < first["eta_s"]
    # b's run ends short of its path: no rate, no ETA; a's goes on
    b.step = "done"
    b.send(st, 6.0)
    second = _ue(st.snapshot(6.0), 1)
    assert (second["state"], second["trials_per_s"], second["eta_s"]) == ("finished", 0.0, None)


def test_a_ue_beyond_the_first_without_a_path_has_its_eta_from_its_positions():
    """A UE whose state names no path (a stop-and-go ue-agent): its ETA is from its position rate."""
    import pytest

    st = WatchState(16, 40, threshold_dbm=-70.0)
    batcher = TelemetryBatcher("ue_agent")
    for k in range(4):  # 3 positions a second, of 40
        batch = batcher.flush(float(k), {"step": "measuring", "position_index": 3 * k, "positions_total": 40,
                                         "ue_id": "b", "trials": 0})
        assert [st.apply(m.json, float(k), sender="ue_agent", boot=1, instance=1) for m in batch] == [True]
    (second,) = [u for u in st.snapshot(3.0)["ues"] if u["instance"] == 1]
    assert (second["position_index"], second["positions_total"], second["scan_time_s"]) == (9, 40, None)
    assert second["eta_s"] == pytest.approx((40 - 9) / 3.0, abs=0.05)


# --- the replay of a multi-UE run (issue 30): simulate's one directory, the daemons' one per UE ------

def _simulated(tmp_path, share: float = 0.1):
    """deploy/multi-ue.yaml's three crossing UEs, each path cut to its first ``share``, simulated in
    process into one run directory (every UE's rows, a ue_id column)."""
    from ris_core.config import load_config, validate_config
    from ris_testbed.simulate_multi import run_multi_simulation

    cfg = {k: v for k, v in load_config("deploy/multi-ue.yaml").items() if not k.startswith("_")}
    cfg["network"].update(key_file=None)
    for ue in cfg["ues"]:
        (x0, y0, z0), (x1, y1, z1) = ue["points_m"]
        ue["points_m"] = [[x0, y0, z0], [x0 + (x1 - x0) * share, y0 + (y1 - y0) * share, z0]]
    cfg = validate_config(cfg, "<test>")
    out = tmp_path / "sim"
    run_multi_simulation(cfg, out, algorithms=["algorithm1"])
    return out, cfg


def _own_rows(path, ue_id: str) -> list[dict]:
    import csv

    with open(path, newline="") as f:
        return [r for r in csv.DictReader(f) if r["strategy"] == "algorithm1" and r["ue_id"] == ue_id]


def _as_rows_say(rows: list[dict]) -> dict:
    """What a UE's row of the view must say after its run, from its own timeline rows."""
    last = rows[-1]
    return {"samples": len(rows), "trials": sum(r["phase"] == "trial" for r in rows),
            "adaptations": sum(r["phase"] == "trial" and r["trial"] == "1" for r in rows),
            "ue_x_m": float(last["x_m"]), "ue_y_m": float(last["y_m"]), "last_power_dbm": float(last["measured_dbm"]),
            "state": "finished", "trials_per_s": 0.0}


def _check_replay(st: WatchState, cfg: dict, rows_of) -> dict:
    from ris_core.model.ues import ue_specs

    snap = st.snapshot(0.0)
    ids = [u["id"] for u in cfg["ues"]]
    assert [(u["instance"], u["id"]) for u in snap["ues"]] == list(enumerate(ids))
    specs = ue_specs(cfg)
    for u in snap["ues"]:
        rows = rows_of(u["id"])
        want = _as_rows_say(rows)
        assert {k: u[k] for k in want} == want, u["id"]
        # its progress: the scan time of its last row on its own path, of that path's duration
        duration = specs[u["instance"]]["trajectory"].duration_s
        assert u["path_duration_s"] == duration
        end_s = max(float(r["t_s"]) for r in rows)
        assert u["scan_time_s"] == round(min(end_s, duration), 4)
        assert u["positions_total"] == int(duration / cfg["scan"]["hold_period_s"]) + 1
        assert u["eta_s"] == (0.0 if end_s >= duration else None)  # at its path's end: over
    # the run shown is the first UE's, as live: its samples are the run's events, every other UE's
    # its own power trace (each sample and trial at its scan time), none mixed with another's
    first = snap["ues"][0]
    assert snap["samples_recorded"] == first["samples"] and snap["trials"] == first["trials"]
    assert snap["ue_x_m"] == first["ue_x_m"] and snap["threshold_dbm"] == cfg["ues"][0]["threshold_dbm"]
    assert sum(e[1] == "sample" for e in st.events) == first["samples"]
    for u in snap["ues"][1:]:
        trace = [e for e in st.events if e[1] == "ue" and e[4] == u["instance"]]
        rows = rows_of(u["id"])
        assert len(trace) == u["samples"] + u["trials"]
        assert {e[2] for e in trace} == {round(float(r["t_s"]), 4) for r in rows}
        assert [e[3] for e in trace if e[3] is not None][-1] == u["last_power_dbm"]
    return snap


def test_a_simulated_multi_ue_run_replays_every_ue_as_its_rows_say(tmp_path):
    from ris_testbed.watch.replay import load_run, load_runs

    out, cfg = _simulated(tmp_path)
    st, _ = load_run(out)
    snap = _check_replay(st, cfg, lambda ue: _own_rows(out / "timeline.csv", ue))
    assert snap["mode"] == "replay" and snap["run"]["out_dir"] == str(out)
    assert len({u["id"] for u in snap["ues"]}) == 3
    assert load_runs([out])[0].snapshot(0.0)["ues"] == snap["ues"]  # `watch DIR` is load_runs of one
    # the configuration on the RIS: the shown UE's last kept one, from simulate's kept.csv (each
    # experiment's and UE's rows where it changed); none of another UE's
    import csv

    from ris_core.net.telemetry import decode_states
    from ris_testbed.simulate_multi import MULTI_KEPT_COLUMNS

    with open(out / "kept.csv", newline="") as f:
        kept = list(csv.DictReader(f))
    assert kept and tuple(kept[0]) == MULTI_KEPT_COLUMNS and {r["ue_id"] for r in kept} == {"agv1", "agv2", "hand"}
    last = [r["kept"] for r in kept if r["ue_id"] == "agv1"][-1]
    assert snap["element_states"] == snap["kept_states"] == decode_states(last).tolist()


def _as_daemons_wrote(tmp_path, out, cfg) -> list:
    """simulate's rows split as the daemons write them: one run directory per UE (its config,
    its own run.json, a timeline of its rows with the ue_id column)."""
    import json

    dirs = []
    header, *lines = (out / "timeline.csv").read_text().splitlines(keepends=True)
    for ue in cfg["ues"]:
        d = tmp_path / "daemons" / ue["id"]
        d.mkdir(parents=True)
        (d / "config.yaml").write_bytes((out / "config.yaml").read_bytes())
        (d / "run.json").write_text(json.dumps({"run_hash": "ab" * 32, "status": "complete", "algorithm": "algorithm1",
                                                "threshold_dbm": ue["threshold_dbm"]}))
        (d / "timeline.csv").write_text(header + "".join(ln for ln in lines if ln.rstrip("\n").endswith("," + ue["id"])))
        dirs.append(d)
    return dirs


def test_the_daemons_run_directories_replay_together_given_one_by_one_or_by_their_parent(tmp_path):
    from ris_testbed.watch.replay import load_runs

    out, cfg = _simulated(tmp_path)
    dirs = _as_daemons_wrote(tmp_path, out, cfg)
    for given in (dirs, dirs[::-1], [tmp_path / "daemons"]):  # in any order: each UE by the id its rows carry
        st, _ = load_runs(given)
        snap = _check_replay(st, cfg, lambda ue: _own_rows(tmp_path / "daemons" / ue / "timeline.csv", ue))
        assert snap["run"]["out_dir"] == str(dirs[0])  # the run shown is the first UE's own directory
    # some of the UEs: the first of them is the run shown, with its own instance
    st, _ = load_runs(dirs[1:])
    assert [(u["instance"], u["id"]) for u in st.snapshot(0.0)["ues"]] == [(1, "agv2"), (2, "hand")]
    assert st.snapshot(0.0)["run"]["out_dir"] == str(dirs[1])


def test_run_directories_that_are_not_of_one_experiment_are_one_line(tmp_path, capsys):
    import json

    from daemon_harness import run_main
    from ris_testbed.cli import main as cli_main

    out, cfg = _simulated(tmp_path)
    dirs = _as_daemons_wrote(tmp_path, out, cfg)
    cases = []
    cases.append(([str(dirs[0]), str(out)], "UE agv1 is recorded in both"))  # simulate's dir has every UE
    other = tmp_path / "other"
    other.mkdir()
    (other / "config.yaml").write_text((out / "config.yaml").read_text().replace("slot_s: 0.1", "slot_s: 0.2"))
    (other / "timeline.csv").write_text((dirs[2] / "timeline.csv").read_text())
    cases.append(([str(dirs[0]), str(other)], "configurations differ in controller"))
    single = tmp_path / "single"
    single.mkdir()
    (single / "run.json").write_text(json.dumps({"config": {}}))
    cases.append(([str(dirs[0]), str(single)], "a run of one UE"))
    (dirs[1] / "run.json").write_text(json.dumps({"threshold_dbm": "<b>", "status": "complete"}))
    cases.append(([str(dirs[0]), str(dirs[1])], "threshold_dbm '<b>' is not a number"))
    sweep = tmp_path / "sweep"  # simulate's sweep of (N, sharing): a run directory per point, none of rows
    for name in ("", "n1-joint", "n3-joint"):
        (sweep / name).mkdir(parents=True, exist_ok=True)
        (sweep / name / "config.yaml").write_bytes((out / "config.yaml").read_bytes())
    cases.append(([str(sweep)], "a sweep of 2 experiments, each in its own run directory; replay one: n1-joint, n3-joint"))
    for args, says in cases:
        ran = run_main(cli_main, ["watch", *args, "--http", "127.0.0.1:0"], capsys)
        assert ran.returncode == 2 and ran.stderr.count("\n") == 1 and says in ran.stderr, ran.stderr
        assert "Traceback" not in ran.stderr
