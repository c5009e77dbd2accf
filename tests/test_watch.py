"""The live view without a browser: its state machine, /api/state and /metrics against the daemons,
the replay of a run directory, and its one-line errors."""

import csv
import json
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
from prometheus_client.parser import text_string_to_metric_families

from ris_core.net.telemetry import TelemetryBatcher, encode_states
from ris_testbed.watch.state import WatchState
from watch_harness import Watch, live_scan, monitored_config, moving_config, wait_for


def _batch(b, now, state):
    (msg,) = b.flush(now, state)
    return msg.json


def test_state_follows_batches_counts_gaps_and_refuses_bad_ones():
    st = WatchState(4, 6, threshold_dbm=-60.0)
    ue, ctl = TelemetryBatcher("ue_agent"), TelemetryBatcher("controller")
    ue.add(["trial", 2, 1, "G1_1", 0, -61.0, -63.0])
    ue.add(["trial", 2, 2, "G1_2", 1, -66.0, -61.0])
    ue.add(["kept", 2, encode_states([1, 0, 3, 2])])
    ue.add(["position", 2, -61.0, None, 2])
    assert st.apply(_batch(ue, 10.0, {"step": "moving", "position_index": 3, "positions_total": 6, "trials": 2,
                                      "counters": {"retransmissions": 4, "drops": 1}}), 1.0)
    assert st.apply(_batch(ctl, 10.0, {"phase": "adapting", "shown": encode_states([1, 1, 3, 0]),
                                       "kept": encode_states([1, 0, 3, 2]), "kept_flips": 1, "reverted": 1}), 1.0)
    snap = st.snapshot(1.5)
    assert snap["position_index"] == 3 and snap["positions_total"] == 6 and snap["positions_recorded"] == 1
    assert snap["element_states"] == [1, 1, 3, 0] and snap["kept_states"] == [1, 0, 3, 2]
    assert snap["subgroup"] == [1, 3] and snap["last_power_dbm"] == -61.0
    assert [e[1] for e in snap["events"]] == ["trial", "trial", "kept", "position"]
    assert [e[-1] for e in snap["events"][:2]] == [1, 0]  # kept, reverted
    assert snap["counters"]["retransmissions"] == 4 and snap["counters"]["drops"] == 1
    assert snap["peers"]["ue_agent"]["state"] == "moving" and snap["peers"]["emulator"]["state"] == "unknown"
    assert st.snapshot(1.5, since=snap["cursor"])["events"] == []
    ue.flush(10.05)  # lost on the way
    assert st.apply(_batch(ue, 10.1, None), 2.0)
    assert st.counters()["telemetry_lost"] == 1
    assert not st.apply({"source": "ue_agent", "seq": "x"}, 2.0)
    assert not st.apply(_batch(ue, 10.2, None) | {"events": [["kept", 0, "012"]]}, 2.0)  # 3 states, 4 elements
    assert st.counters()["telemetry_unreadable"] == 2
    assert st.snapshot(9.0)["peers"]["ue_agent"]["state"] == "silent"


def test_a_lost_batch_of_positions_still_counts_them_from_the_ue_s_state():
    """Telemetry is fire and forget: a batch lost on the way loses its position events (the map's
    cells stay empty) but not the count, which every later batch's state carries: a finished run
    shows every position it recorded (not 2 / 3)."""
    st = WatchState(4, 3, threshold_dbm=-60.0)
    ue = TelemetryBatcher("ue_agent")
    ue.add(["position", 0, -61.0, None])
    assert st.apply(_batch(ue, 10.0, {"step": "moving", "position_index": 1, "positions_recorded": 1}), 1.0)
    ue.add(["position", 1, -62.0, None])
    ue.flush(10.1, {"step": "moving", "position_index": 2, "positions_recorded": 2})  # lost on the way
    ue.add(["position", 2, -63.0, None])
    assert st.apply(_batch(ue, 10.2, {"step": "done", "position_index": 3, "positions_recorded": 3}), 2.0)
    snap = st.snapshot(2.0)
    assert snap["counters"]["telemetry_lost"] == 1 and snap["run"]["status"] == "finished"
    assert snap["positions_recorded"] == 3 == snap["positions_total"]
    assert sorted(i for i, _ in snap["recorded"]) == [0, 2]  # the lost one's power never reached the map
    # a count is never beyond the scan's; with none yet, none
    odd = WatchState(4, 3)
    assert odd.apply(_batch(TelemetryBatcher("ue_agent"), 1.0, {"step": "moving", "positions_recorded": 9}), 1.0)
    assert odd.snapshot(1.0)["positions_recorded"] == 3
    assert WatchState(4, 3).snapshot(1.0)["positions_recorded"] == 0


def test_watch_serves_a_running_scan_state_and_metrics_then_replays_it(tmp_path):
    # 30 positions paced by the emulated sounder (1 ms a reading, 5 a measurement: some 4 s of scan
    # on any machine) for the polls below to see it run, not 120 run flat out (4x the daemons' CPU)
    n = 30
    cfg = monitored_config(points=(5, 6), emulator={"measurement_time_s": 0.001})
    with live_scan(tmp_path, cfg) as (watch, daemons, out):
        layout = json.loads(watch.get("api/layout"))
        assert layout["shape"] == "hexagon" and len(layout["element_ids"]) == 127
        seen, subgroups = [], []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and daemons.procs["ue_agent"].poll() is None and seen[-1:] < [n // 2]:
            st = watch.state()
            seen.append(st["position_index"])
            subgroups.append(st["subgroup"])
            time.sleep(0.1)
        # the watch starved of CPU (stopped) for the rest of the scan: the batches (never resent)
        # wait in its socket, none is lost, and the view converges to the whole run once it runs again
        assert daemons.procs["ue_agent"].poll() is None, "the scan ended before the watch was stopped"
        watch.proc.send_signal(signal.SIGSTOP)
        try:
            assert daemons.wait("ue_agent", 120) == 0
        finally:
            watch.proc.send_signal(signal.SIGCONT)
        # the agent's last batch, and the controller's after it (each daemon sends on its own timer)
        final = wait_for(lambda: (st := watch.state())["run"]["status"] == "finished"
                         and st["peers"]["controller"]["state"] == "idle" and st, "the last batches", 60)
        metrics = {f.name: f for f in text_string_to_metric_families(watch.get("metrics").decode())}
    assert len(set(seen)) >= 3 and seen == sorted(seen)  # the position index grows while it scans
    # under trial: one of Algorithm 1's subgroups (a lattice line, 13 elements at most), never a
    # mix of the controller's configuration and an older one the UE reported
    from ris_core.model.signal_model import layout_from_config

    lines = {frozenset(int(i) for i in layout_from_config(cfg).indices(m)) for gs in layout_from_config(cfg).group_sets
             for m in gs}
    flipped = [g for g in subgroups if g]
    assert flipped and all(frozenset(g) in lines for g in flipped)
    assert final["positions_recorded"] == final["positions_total"] == n
    assert len(final["element_states"]) == 127
    kept = json.loads((out / "kept.json").read_text())["kept"]
    assert final["element_states"] == kept == final["kept_states"]  # idle: the RIS shows what is kept
    assert final["peers"]["controller"]["state"] == "idle" and final["counters"]["telemetry_lost"] == 0
    assert final["trials"] == sum(1 for _ in open(out / "trace.csv")) - 1
    assert metrics["ris_watch_positions_recorded"].samples[0].value == n
    assert metrics["ris_watch_trials"].samples[0].value == final["trials"]
    assert {s.labels["peer"] for s in metrics["ris_watch_peer_up"].samples} == {"ue_agent", "controller", "emulator"}
    # kept.csv: the kept configuration wherever it changed; its last row is kept.json's
    rows = [ln.split(",") for ln in (out / "kept.csv").read_text().splitlines()[1:]]
    assert rows[-1][1] == encode_states(kept) and [int(r[0]) for r in rows] == sorted(int(r[0]) for r in rows)
    with Watch(str(out), log=tmp_path / "replay.log") as replay:
        st = replay.state()
        page = replay.get("/").decode()
        assert "/static/app.js" in page and "http" not in page.replace("http-equiv", "")  # no CDN
        for bad, code in (("api/state?since=x", 400), ("static/..%2Frun.json", 404), ("static/nope.js", 404)):
            try:
                replay.get(bad)
                raise AssertionError(f"{bad} was served")
            except urllib.error.HTTPError as exc:
                assert exc.code == code, bad
        post = urllib.request.Request(replay.url + "api/state", data=b"{}", method="POST")
        try:
            urllib.request.urlopen(post, timeout=10)
            raise AssertionError("a POST was served")
        except urllib.error.HTTPError as exc:
            assert exc.code == 405  # read-only: nothing but GET
    assert st["mode"] == "replay" and st["positions_recorded"] == n and st["element_states"] == kept
    assert st["trials"] == final["trials"] and st["step"] == "complete"
    _replay_of_an_older_run_without_kept_csv_shows_kept_json(out, tmp_path, n)


def test_watch_without_a_monitor_address_or_run_directory_is_one_line_exit_2(tmp_path, capsys):
    from daemon_harness import run_main
    from ris_testbed.cli import main as cli_main

    no_monitor = tmp_path / "no-monitor.yaml"  # the default names one (as deploy/testbed.yaml does)
    no_monitor.write_text("network:\n  monitor: {host: null}\n")
    # refusals before anything listens: the CLI's main in process (tests/daemon_harness.py)
    run = run_main(cli_main, ["watch", "--config", str(no_monitor), "--http", "127.0.0.1:0"], capsys)
    assert run.returncode == 2 and "network.monitor" in run.stderr and "Traceback" not in run.stderr
    run = run_main(cli_main, ["watch", str(tmp_path / "nothing")], capsys)
    assert run.returncode == 2 and "no such run directory" in run.stderr and len(run.stderr.splitlines()) == 1
    bad = run_main(cli_main, ["watch", "--http", "nowhere"], capsys)
    assert bad.returncode == 2 and "HOST:PORT" in bad.stderr


def _replay_of_an_older_run_without_kept_csv_shows_kept_json(run_dir, tmp_path, n: int):
    """(Part of the running-scan test, on a copy of its run directory: any run's files serve, and
    its daemons are the costliest processes here.)"""
    import shutil

    from ris_testbed.watch.replay import load_run

    # a copy of the run directory as a run older than kept.csv left it
    out = Path(shutil.copytree(run_dir, tmp_path / "older"))
    (out / "kept.csv").unlink()
    state, _ = load_run(out)
    kept = json.loads((out / "kept.json").read_text())["kept"]
    assert state.snapshot(0.0)["element_states"] == kept and state.snapshot(0.0)["positions_recorded"] == n
    assert np.isfinite([e[3] for e in state.events if e[1] == "position"]).all()
    shutil.rmtree(out)


def test_one_watch_follows_its_config_file_across_runs_on_new_ports(tmp_path):
    """`make demo` writes its run config afresh (new ports) every run: the watch started on it
    greets the new daemons and shows the new run."""
    from ris_testbed.procs import DaemonSet, run_config

    cfg = monitored_config(points=(3, 4))
    path = run_config(cfg, tmp_path / "run.yaml")
    with Watch("--config", str(path), log=tmp_path / "watch.log") as watch:
        for run in (1, 2):
            if run == 2:
                time.sleep(0.05)  # a new mtime
                run_config(cfg, path)  # the same config on other free ports, as the demo writes it
                deadline = time.monotonic() + 10
                while watch.state()["generation"] != 2 and time.monotonic() < deadline:
                    time.sleep(0.1)
            d = DaemonSet(path, tmp_path / f"logs{run}")
            with d:
                d.start("emulator")
                d.start("controller")
                d.start("ue_agent", "--threshold-dbm", "-60", "--out", str(tmp_path / f"out{run}"))
                assert d.wait("ue_agent", 120) == 0
                st = wait_for(lambda: (s := watch.state())["positions_recorded"] == 12 and s, "the agent's last batch",
                              60)
            assert st["generation"] == run and st["positions_recorded"] == 12
            assert st["peers"]["ue_agent"]["state"] != "unknown"
    assert "config_reloaded" in (tmp_path / "watch.log").read_text()


def test_watch_follows_a_moving_ue_along_its_path_then_replays_it(tmp_path):
    # a continuous scan (issue 18) with watch attached: the UE's position in /api/state moves along
    # the path, the samples recorded grow, and the page's counters are by hold tick and scan time
    from ris_core.model.mobility import Trajectory
    from ris_core.model.scan import scan_positions

    # 0.05 m/s: 9 s of scan, so the view is asked at least ten times while the UE moves even
    # when a loaded machine makes each GET take half a second (at 0.1 m/s it was asked 9 times)
    cfg = moving_config(speed_m_s=0.05)
    path_xy = scan_positions(cfg)[:, :2]
    with live_scan(tmp_path, cfg, threshold=-50.0) as (watch, daemons, out):
        layout = json.loads(watch.get("api/layout"))
        assert layout["scan_mode"] == "continuous" and len(layout["path_m"]) == len(path_xy)
        seen = []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and daemons.procs["ue_agent"].poll() is None:
            st = watch.state()
            if st["ue_x_m"] is not None:
                seen.append(st)
            time.sleep(0.1)
        assert daemons.wait("ue_agent", 120) == 0
        # the agent's last batch, and the controller's after it (each daemon sends on its own timer)
        final = wait_for(lambda: (st := watch.state())["run"]["status"] == "finished"
                         and st["peers"]["controller"]["state"] == "idle" and st, "the last batches", 60)
    assert final["scan_mode"] == "continuous" and final["mode"] == "live"
    assert len(seen) >= 10, "the view saw too little of a 9 s scan"
    # the UE moves, and always stays on its path (within a cm of the segments between waypoints)
    where = np.array([[s["ue_x_m"], s["ue_y_m"]] for s in seen])
    assert len({tuple(w) for w in where.round(4)}) >= 5
    a, b = path_xy[:-1], path_xy[1:]
    seg = b - a
    u = np.clip(((where[:, None, :] - a) * seg).sum(-1) / (seg ** 2).sum(-1), 0, 1)
    dist = np.linalg.norm(where[:, None, :] - (a + u[..., None] * seg), axis=-1).min(axis=1)
    assert dist.max() < 0.01
    # and along it in time: the scan time and the distance travelled grow together
    traj = Trajectory.from_config(cfg)
    t = [s["scan_time_s"] for s in seen]
    assert t == sorted(t) and t[-1] > t[0] + 2.0
    expected = traj.positions_at(np.array(t))[:, :2]
    assert np.abs(expected - where).max() < 0.05  # where the model puts the UE then (one batch late at most)
    counts = [s["samples_recorded"] for s in seen]
    assert counts == sorted(counts) and counts[-1] > counts[0]
    ticks = [s["position_index"] for s in seen]
    assert ticks == sorted(ticks) and ticks[-1] > ticks[0]
    assert final["path_duration_s"] == traj.duration_s and final["scan_time_s"] >= traj.duration_s
    timeline = list(csv.DictReader(open(out / "timeline.csv")))
    assert final["samples_recorded"] == len(timeline)
    assert final["ue_x_m"] == float(timeline[-1]["x_m"]) and final["ue_y_m"] == float(timeline[-1]["y_m"])
    assert final["positions_recorded"] == len(path_xy)  # every cell of the path has a power on the map
    assert final["trials"] == sum(r["phase"] == "trial" for r in timeline) > 0
    # the replay of the run directory: the path, the UE where it ended, every sample by scan time
    with Watch(str(out), log=tmp_path / "replay.log") as replay:
        st = replay.state()
    assert st["mode"] == "replay" and st["scan_mode"] == "continuous"
    assert (st["ue_x_m"], st["ue_y_m"]) == (final["ue_x_m"], final["ue_y_m"])
    assert st["samples_recorded"] == len(timeline) and st["positions_recorded"] == len(path_xy)
    samples = [e for e in st["events"] if e[1] == "sample"]
    assert len(samples) == len(timeline) and [e[2] for e in samples] == [round(float(r["t_s"]), 4) for r in timeline]
    trials = [e for e in st["events"] if e[1] == "trial"]
    assert len(trials) == final["trials"] and st["adaptations"] == final["adaptations"]
    assert st["eta_s"] == 0.0
    # the kept configuration, by scan time (kept.csv): the run's first one, then each change after
    # an adaptation; the replay ends showing the last, which is what the live view ended with
    from ris_core.net.telemetry import decode_states

    kept = list(csv.DictReader(open(out / "kept.csv")))
    assert kept and list(kept[0]) == ["t_s", "tick", "kept"]
    assert float(kept[0]["t_s"]) == 0.0 and 1 <= len(kept) <= final["adaptations"] + 1
    times = [float(r["t_s"]) for r in kept]
    assert times == sorted(times) and times[-1] <= float(timeline[-1]["t_s"])
    trial_times = np.array([float(r["t_s"]) for r in timeline if r["phase"] == "trial"])
    assert all(np.abs(trial_times - k).min() < 1e-5 for k in times[1:])  # each at an adaptation's last trial
    last = decode_states(kept[-1]["kept"]).tolist()
    assert final["kept_states"] == last and st["element_states"] == last
