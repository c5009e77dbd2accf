"""A continuous scan on (fake) hardware: the GRBL table drives the path, the UE records where it was.

The fake lab (a fake GRBL table with acceleration on a pty, a fake SCPI meter, a fake OpenSourceRIS
board) runs in its own process, or in a thread of the test where the test acts on the table's state;
ris-controller and ue-agent run as daemons, no channel emulator.
The table's corners and acceleration make it lag the constant-speed model, and timeline.csv must
show the table's reported positions, not the model's.
"""

import asyncio
import contextlib

import numpy as np
import yaml

from daemon_harness import rows, run_main, small_config
from ris_core.drivers.grbl import GrblPositioner, TableLimits
from ris_core.model.mobility import Trajectory
from ris_core.model.scan import scan_positions
from ris_core.node import loop
from ris_testbed.procs import DaemonSet, run_config
from test_hardware_loop import lab_config, start_fake_lab
from ue_agent.daemon import main as ue_agent_main
from ue_agent.mobile import MovingUeCore

ACCEL_MM_S2 = 500.0
MAX_RATE_MM_MIN = 12000.0  # 0.2 m/s
SPEED_M_S = 0.1


def arc_length(points_m: np.ndarray, path_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance along the polyline ``path_m`` of each point's nearest point on it, and how far off
    the polyline each point is (both metres)."""
    a, b = path_m[:-1], path_m[1:]
    seg = b - a
    length = np.linalg.norm(seg, axis=1)
    start = np.concatenate([[0.0], np.cumsum(length)])[:-1]
    d = points_m[:, None, :] - a[None, :, :]
    w = np.clip(np.einsum("nsk,sk->ns", d, seg) / length**2, 0.0, 1.0)
    nearest = a[None] + w[..., None] * seg[None]
    off = np.linalg.norm(points_m[:, None, :] - nearest, axis=2)
    k = np.argmin(off, axis=1)
    i = np.arange(len(points_m))
    return start[k] + w[i, k] * length[k], off[i, k]


@contextlib.contextmanager
def lab_in_a_thread(cfg: dict, link_dir):
    """The fake lab (table with acceleration on a pty, meter, board) served by a thread of this
    process, so a test can read and act on the table's own state; yields ``(lab, table_state,
    call_soon)``: ``call_soon(fn, *args)`` runs ``fn`` in the lab's thread, and ``table_state(ahead_s=0)`` is (moving, position in m) now, or ``ahead_s`` later if
    nothing commands the table meanwhile (the fake table is a model of time)."""
    import threading

    from ris_testbed.fakes import FakeLab

    loop_ = asyncio.new_event_loop()
    lab = FakeLab.from_config(cfg, link_dir=link_dir, table_options={"accel_mm_s2": ACCEL_MM_S2})
    started = threading.Event()

    def serve():
        asyncio.set_event_loop(loop_)
        loop_.run_until_complete(lab.start())
        started.set()
        loop_.run_forever()
        loop_.run_until_complete(lab.stop())

    def table_state(ahead_s: float = 0.0):
        async def state():
            now = lab.table.now() + ahead_s
            return lab.table.moving(now), lab.table.position_mm(now) / 1000.0
        return asyncio.run_coroutine_threadsafe(state(), loop_).result(10)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        assert started.wait(30)
        yield lab, table_state, loop_.call_soon_threadsafe
    finally:
        loop_.call_soon_threadsafe(loop_.stop)
        thread.join(10)


def wait_table_along(table_state, waypoints_m: np.ndarray, s_min_m: float, proc, tail, timeout_s=60.0):
    """Until the table, moving, is ``s_min_m`` along the path (its own position, a condition, not a
    guess of how far it gets in a sleep under load); the agent must still be running."""
    import time

    deadline = time.monotonic() + timeout_s
    while True:
        moving, where_m = table_state()
        s, _ = arc_length(np.array([where_m]), waypoints_m)
        if moving and s[0] > s_min_m:
            return
        assert time.monotonic() < deadline and proc.poll() is None, (moving, float(s[0]), tail())
        time.sleep(0.01)


def test_continuous_scan_on_a_fake_grbl_table_records_the_tables_positions(tmp_path, capsys):
    cfg = small_config(controller={"max_trials": 8})
    cfg["scan"].update(points=[2, 3], step_m=0.1, origin_m=[0.6, 0.2, 0.0], mode="continuous",
                       speed_m_s=SPEED_M_S, hold_period_s=0.02)
    cfg["drivers"] = {
        "ris": {"type": "opensourceris", "port": "/dev/null", "bit_map": {"rows": 16, "cols": 16}},
        "power_sensor": {"type": "scpi", "host": "127.0.0.1", "port": 1},
        "positioner": {"type": "grbl", "port": "/dev/null", "origin_m": [0.0, 0.0, 0.0]},
    }
    base = run_config(cfg, tmp_path / "base.yaml")
    lab, drivers = start_fake_lab(base, tmp_path / "links", "--accel-mm-s2", str(ACCEL_MM_S2),
                                  "--max-rate-mm-min", str(MAX_RATE_MM_MIN))
    try:
        path = lab_config(base, drivers, tmp_path)
        doc = yaml.safe_load(path.read_text())
        too_fast = dict(doc, scan=dict(doc["scan"], speed_m_s=0.5))
        too_fast_path = tmp_path / "too_fast.yaml"
        too_fast_path.write_text(yaml.safe_dump(too_fast))
        with DaemonSet(path, tmp_path / "logs") as d:
            d.start("controller")
            d.start("ue_agent", "--threshold-dbm", "-50", "--out", str(tmp_path / "out"))
            assert d.wait("ue_agent", 120) == 0, d.tail("ue_agent")
            # 0.5 m/s is beyond the table's 12000 mm/min: refused in one line, before it moves (its
            # exit status and line, in this process: the table's state afterwards is what matters)
            refused = run_main(ue_agent_main, ["--config", str(too_fast_path), "--threshold-dbm", "-50",
                                               "--out", str(tmp_path / "out_fast")], capsys)
        # where the table is now: the refused run must have left it idle at the first run's end
        table = GrblPositioner(drivers["positioner"]["port"], boot_s=0.0, origin_m=[0.0, 0.0, 0.0])

        async def where():
            try:
                return await table.position_m(), table.last_status.state
            finally:
                await table.close()

        final_m, state = asyncio.run(where())
    finally:
        lab.terminate()
        lab.wait(timeout=10)

    assert refused.returncode == 1, refused.stderr
    errors = [ln for ln in refused.stderr.splitlines() if ln.startswith("ue-agent: error:")]  # beside the log
    assert len(errors) == 1 and "faster than the table can move" in errors[0], refused.stderr
    assert "Traceback" not in refused.stderr
    waypoints = scan_positions(cfg)
    assert state == "Idle" and np.allclose(final_m, waypoints[-1], atol=1e-4)

    timeline = rows(tmp_path / "out" / "timeline.csv")
    assert len(timeline) > 100
    assert all(r["power_dbm"] == "" and r["measured_dbm"] != "" for r in timeline)  # a real sensor
    t = np.array([float(r["t_s"]) for r in timeline])
    xyz = np.array([[float(r[k]) for k in ("x_m", "y_m", "z_m")] for r in timeline])
    assert np.all(np.diff(t) > 0) and t[0] >= 0
    s, off = arc_length(xyz, waypoints)
    length = float(np.sum(np.linalg.norm(np.diff(waypoints, axis=0), axis=1)))  # 0.5 m
    # on the serpentine (status reports 0.1 s apart cut a corner the table nearly stops in by < 2 mm)
    assert off.max() < 0.003, off.max()
    # forwards only, from the start to the end of the path
    assert np.all(np.diff(s) > -0.0005)
    assert s[0] < 0.002 and abs(s[-1] - length) < 0.001
    # never ahead of the constant-speed model, and behind it by what the acceleration costs:
    # v^2 / (2 a) = 10 mm at the first start alone, more after each corner
    model = Trajectory.along(waypoints, SPEED_M_S)
    s_model = np.minimum(t * SPEED_M_S, length)
    assert np.all(s <= s_model + 0.002)
    assert np.max(s_model - s) > 0.008
    # the scan lasted as long as the table took, longer than the model's 5 s
    limits = TableLimits(np.full(3, MAX_RATE_MM_MIN), np.full(3, ACCEL_MM_S2), 0.01, "test")
    plan = GrblPositioner("/dev/null", origin_m=[0.0, 0.0, 0.0]).plan_path(waypoints, SPEED_M_S, limits)
    assert plan.duration_s > model.duration_s + SPEED_M_S * 1000.0 / ACCEL_MM_S2
    assert t[-1] >= plan.duration_s - 0.05
    # and where the planner model says the table is at each instant, within a few mm
    predicted = np.array([plan.position_m(v) for v in t])
    assert np.max(np.linalg.norm(predicted - xyz, axis=1)) < 0.006
    # the loop ran: trials were answered while the table moved
    assert sum(r["phase"] == "trial" for r in timeline) > 0


def test_ctrl_c_stops_the_table_mid_path_and_keeps_the_rows(tmp_path):
    import signal
    import time

    cfg = small_config(controller={"max_trials": 8})
    cfg["scan"].update(points=[2, 3], step_m=0.1, origin_m=[0.6, 0.2, 0.0], mode="continuous",
                       speed_m_s=0.05, hold_period_s=0.02)  # 0.5 m at 5 cm/s: 10 s and more
    cfg["drivers"] = {
        "ris": {"type": "opensourceris", "port": "/dev/null", "bit_map": {"rows": 16, "cols": 16}},
        "power_sensor": {"type": "scpi", "host": "127.0.0.1", "port": 1},
        "positioner": {"type": "grbl", "port": "/dev/null", "origin_m": [0.0, 0.0, 0.0]},
    }
    waypoints = scan_positions(cfg)
    base = run_config(cfg, tmp_path / "base.yaml")
    with lab_in_a_thread(cfg, tmp_path / "links") as (lab, table_state, _):
        drivers = lab.drivers_config(cfg["drivers"])
        path = lab_config(base, drivers, tmp_path)
        with DaemonSet(path, tmp_path / "logs") as d:
            d.start("controller")
            agent = d.start("ue_agent", "--threshold-dbm", "-50", "--out", str(tmp_path / "out"))
            deadline = time.monotonic() + 30
            while b"path_started" not in (tmp_path / "logs" / "ue_agent.log").read_bytes():
                assert time.monotonic() < deadline and agent.poll() is None, d.tail("ue_agent")
                time.sleep(0.05)
            # the table well under way (0.03 m, 0.6 s at 5 cm/s, by its own position): then Ctrl-C
            wait_table_along(table_state, waypoints, 0.03, agent, lambda: d.tail("ue_agent"))
            agent.send_signal(signal.SIGINT)
            assert agent.wait(timeout=30) == 130, d.tail("ue_agent")  # Ctrl-C: the scan is not done
        table = GrblPositioner(drivers["positioner"]["port"], boot_s=0.0, origin_m=[0.0, 0.0, 0.0])

        async def twice():
            try:
                first = later = await table.position_m()
                # asked every 50 ms for 0.3 s, not once after one long sleep: it never moves
                until = time.monotonic() + 0.3
                while time.monotonic() < until:
                    await asyncio.sleep(0.05)
                    later = await table.position_m()
                    assert np.allclose(first, later, atol=1e-6), (first, later)
                return first, later, table.last_status.state
            finally:
                await table.close()

        first_m, later_m, state = asyncio.run(twice())
        # and by the table's own model: nothing commands it, it stays there
        still_moving, ahead_m = table_state(ahead_s=10.0)
    waypoints = scan_positions(cfg)
    s, _ = arc_length(np.array([first_m, later_m]), waypoints)
    # stopped early on the path (Ctrl-C came 0.03 m in), and it stays there
    assert state == "Idle" and np.allclose(first_m, later_m, atol=1e-6)
    assert not still_moving and np.allclose(ahead_m, later_m, atol=1e-6)
    assert 0.02 < s[0] < 0.2
    timeline = rows(tmp_path / "out" / "timeline.csv")
    assert len(timeline) > 10
    xyz = np.array([[float(r[k]) for k in ("x_m", "y_m", "z_m")] for r in timeline])
    s_rows, off = arc_length(xyz, waypoints)
    assert off.max() < 0.003 and np.all(np.diff(s_rows) > -0.0005)
    assert s_rows[-1] <= s[0] + 0.002  # no row beyond where the table stopped
    assert yaml.safe_load((tmp_path / "out" / "run.json").read_text())["status"] == "interrupted"


def test_a_trajectory_file_with_a_grbl_table_is_refused_in_one_line(tmp_path, capsys):
    (tmp_path / "path.csv").write_text("t_s,x_m,y_m,z_m\n0,0.6,0.2,0\n2,0.6,0.4,0\n")
    cfg = small_config()
    cfg["scan"].update(mode="continuous", trajectory_file=str(tmp_path / "path.csv"))
    cfg["drivers"]["positioner"] = {"type": "grbl", "port": "/dev/null", "origin_m": [0.0, 0.0, 0.0]}
    path = run_config(cfg, tmp_path / "run.yaml")
    out = run_main(ue_agent_main, ["--config", str(path), "--out", str(tmp_path / "out")], capsys)  # refused at start
    assert out.returncode == 2, out.stderr
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "scan.trajectory_file" in lines[0] and "one speed" in lines[0], out.stderr
    assert not (tmp_path / "out" / "run.json").exists()  # nothing touched


def test_on_a_table_the_core_ends_when_the_table_is_done_and_leaves_positions_to_the_shell():
    trajectory = Trajectory.along([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]], 0.1)  # the model: 1 s
    core = MovingUeCore(trajectory, -50.0, 1, 0.5, table_path=True)
    act = core.start()[0]
    samples = []

    def measure(act, t_s, dbm, done):
        out = core.handle(loop.PowerMeasured(act.position_index, act.measurement_index, (dbm,), float("nan"),
                                             t_s, done))
        samples.extend(a for a in out if isinstance(a, loop.RecordSample))
        return out

    # past the model's 1 s the table is still moving (it lags): the scan goes on
    out = measure(act, 1.4, -40.0, False)
    assert not any(isinstance(a, loop.ScanComplete) for a in out)
    # below P_TS as the table arrives: the adaptation runs to its end before the scan ends
    out = measure(out[-1], 1.6, -60.0, False)
    assert isinstance(out[-1], loop.RequestAdaptation)
    out = core.handle(loop.TrialAnnounced(core.adaptation_id, 1, "t1"))
    out = measure(out[0], 1.7, -45.0, True)
    assert isinstance(out[-1], loop.ReportBit) and not any(isinstance(a, loop.ScanComplete) for a in out)
    out = core.handle(loop.AdaptationEnded(core.adaptation_id, 1, loop.FinishReason.EARLY_STOP))
    out = measure(out[0], 1.8, -45.0, True)
    assert isinstance(out[-1], loop.ScanComplete)
    assert [s.phase for s in samples] == ["hold", "hold", "trial", "hold"]
    assert all(s.position_m is None for s in samples)  # where the table was: the shell's to say
    # a table's measurement must say whether the path is done
    core = MovingUeCore(trajectory, -50.0, 1, 0.5, table_path=True)
    act = core.start()[0]
    try:
        core.handle(loop.PowerMeasured(act.position_index, act.measurement_index, (-40.0,), float("nan"), 0.1))
    except ValueError as exc:
        assert "path_done" in str(exc)
    else:
        raise AssertionError("a measurement without path_done was accepted on a table")


def test_a_path_that_fails_midway_is_one_line_and_the_table_stops(tmp_path):
    """The table raises an alarm mid-path (as a limit switch would): ue-agent ends with one error
    line, the table is stopped, and the rows measured until then are kept."""
    import time

    cfg = small_config(controller={"max_trials": 8})
    cfg["scan"].update(points=[2, 3], step_m=0.1, origin_m=[0.6, 0.2, 0.0], mode="continuous",
                       speed_m_s=0.05, hold_period_s=0.02)
    cfg["drivers"] = {
        "ris": {"type": "opensourceris", "port": "/dev/null", "bit_map": {"rows": 16, "cols": 16}},
        "power_sensor": {"type": "scpi", "host": "127.0.0.1", "port": 1},
        "positioner": {"type": "grbl", "port": "/dev/null", "origin_m": [0.0, 0.0, 0.0]},
    }
    # the lab in a thread of this process, so the test can act on the table's state
    waypoints = scan_positions(cfg)
    with lab_in_a_thread(cfg, tmp_path / "links") as (lab, table_state, call_soon):
        cfg_file = run_config(cfg, tmp_path / "base.yaml")
        doc = yaml.safe_load(cfg_file.read_text())
        doc["drivers"] = lab.drivers_config(cfg["drivers"])
        path = tmp_path / "lab.yaml"
        path.write_text(yaml.safe_dump(doc))
        log = tmp_path / "logs" / "ue_agent.log"
        with DaemonSet(path, tmp_path / "logs") as d:
            d.start("controller")
            agent = d.start("ue_agent", "--threshold-dbm", "-50", "--out", str(tmp_path / "out"))
            deadline = time.monotonic() + 30
            while b"path_started" not in log.read_bytes():
                assert time.monotonic() < deadline and agent.poll() is None, d.tail("ue_agent")
                time.sleep(0.05)
            # the table 0.03 m along (0.6 s at 5 cm/s, by its own position): then the alarm
            wait_table_along(table_state, waypoints, 0.03, agent, lambda: d.tail("ue_agent"))
            moving, _ = table_state()
            assert moving
            call_soon(setattr, lab.table, "alarm", True)
            assert agent.wait(timeout=30) == 1, d.tail("ue_agent")
        # the agent has exited, so nothing commands the table: where it is 0.3 s on is where it stays
        first_moving, first_m = table_state()
        later_moving, later_m = table_state(ahead_s=0.3)
    text = log.read_text()
    errors = [ln for ln in text.splitlines() if ln.startswith("ue-agent: error:")]
    assert len(errors) == 1 and "Alarm during the path" in errors[0], text[-2000:]
    assert "Traceback" not in text
    assert not first_moving and not later_moving and np.allclose(first_m, later_m)
    waypoints = scan_positions(cfg)
    s_table, _ = arc_length(np.array([first_m]), waypoints)
    assert 0.02 < s_table[0] < 0.2  # stopped where it was, the alarm came 0.03 m in
    timeline = rows(tmp_path / "out" / "timeline.csv")
    assert len(timeline) > 10
    xyz = np.array([[float(r[k]) for k in ("x_m", "y_m", "z_m")] for r in timeline])
    s_rows, off = arc_length(xyz, waypoints)
    assert off.max() < 0.003 and s_rows[-1] <= s_table[0] + 0.002
