"""GRBL positioner against the fake table, in memory on a virtual clock (with twins on a real pty,
where the serial port is what is tested): G-code on the wire, polling until Idle at the target,
coordinates, alarms, stalls, timeouts, garbage and reconnection; continuous paths (exact bytes
against a script, flow control, limits, timestamped positions, stop)."""

from __future__ import annotations

import asyncio
import contextlib
import re

import numpy as np
import pytest

from ris_core.drivers import DeviceTimeout, create_driver
from ris_core.drivers.grbl import RX_BUFFER_BYTES, GrblPositioner, TableLimits, parse_status
from ris_core.errors import ConfigError, DeviceError
from ris_testbed.fakes import FakeGrbl
from ris_testbed.fakes.memory import expected_protocol, in_memory

pytestmark = pytest.mark.virtual_clock
TIMEOUT_S = 0.3


@contextlib.asynccontextmanager
async def memory(dev: FakeGrbl):
    """``dev`` reached in memory (no pty); ``path`` only names it."""
    dev.path, dev.on_pty = "/dev/ttyACM-fake", False
    try:
        yield dev
    finally:
        await dev.stop()


@pytest.fixture
async def fake():
    async with memory(FakeGrbl(rapid_mm_s=1000.0)) as f:
        yield f


@pytest.fixture
async def pty_fake():
    f = FakeGrbl(rapid_mm_s=1000.0)
    await f.start()
    f.on_pty = True
    yield f
    await f.stop()


def table(fake, **kw) -> GrblPositioner:
    kw.setdefault("timeout_s", TIMEOUT_S)
    kw.setdefault("boot_s", 0.0)
    kw.setdefault("poll_interval_s", 0.01)
    kw.setdefault("reconnect_attempts", 2)
    kw.setdefault("reconnect_delay_s", 0.01)
    t = GrblPositioner(port=fake.path, **kw)
    return t if fake.on_pty else in_memory(t, fake)


async def test_exact_gcode_and_arrival(fake):
    t = table(fake, origin_m=[0.34, 0.0, 0.0])
    await t.move_to((0.39, 0.02, 0.0))
    # (0.39 - 0.34) m = 50 mm in x, 20 mm in y
    assert fake.lines == ["$$", "G21", "G90", "G0 X50.000 Y20.000"]
    assert b"$$\nG21\nG90\nG0 X50.000 Y20.000\n?" in bytes(fake.rx)
    assert bytes(fake.rx).startswith(b"?")  # the connection starts with a status query
    loop_now = asyncio.get_running_loop().time()
    assert fake.position_mm(loop_now).tolist() == pytest.approx([50.0, 20.0, 0.0])
    assert not fake.moving(loop_now)  # it returned on arrival, not on 'ok'
    assert await t.position_m() == pytest.approx((0.39, 0.02, 0.0))
    await t.close()


async def test_move_takes_as_long_as_the_table(fake):
    fake.rapid_mm_s = 200.0
    t = table(fake)
    loop = asyncio.get_running_loop()
    start = loop.time()  # the table's and the driver's clock (virtual in memory)
    await t.move_to((0.04, 0.03, 0.0))  # 50 mm at 200 mm/s = 0.25 s
    assert loop.time() - start >= 0.24
    await t.close()


async def test_feed_rate_uses_g1(fake):
    t = table(fake, feed_mm_min=60000)
    await t.move_to((0.01, 0.0, 0.0))
    assert fake.moves == ["G1 X10.000 Y0.000 F60000"]
    await t.close()


def test_status_report_formats():
    s = parse_status("<Idle|MPos:1.000,-2.500,0.000|FS:0,0|WCO:0.500,0.000,0.000>")
    assert s.state == "Idle" and s.mpos_mm == (1.0, -2.5, 0.0) and s.wco_mm == (0.5, 0.0, 0.0)
    s = parse_status("<Run,MPos:5.000,6.000,7.000,WPos:4.000,6.000,7.000>")  # Grbl 0.9
    assert s.state == "Run" and s.wpos_mm == (4.0, 6.0, 7.0)
    s = parse_status("<Hold:0|WPos:1.0,2.0,3.0|FS:0,0>")
    assert s.state == "Hold" and s.sub == 0 and s.wpos_mm == (1.0, 2.0, 3.0)
    assert parse_status("<Hold:1|MPos:1,2,3>").sub == 1 and parse_status("<Run|MPos:1,2,3>").sub is None
    for bad in ("Idle|MPos:1,2,3", "<Idle|FS:0,0>", "<|MPos:1,2,3>"):
        with pytest.raises(ValueError):
            parse_status(bad)


async def test_work_offset_is_applied():
    # G-code and positions are work coordinates: machine position - WCO (the fake moves in its
    # machine frame and reports MPos)
    async with memory(FakeGrbl(rapid_mm_s=1000.0, work_offset_mm=(10.0, 0.0, 0.0))) as dev:
        t = table(dev)
        await t.move_to((0.005, 0.0, 0.0))
        assert dev.moves == ["G0 X5.000 Y0.000"]
        assert dev.position_mm(dev.now()).tolist() == pytest.approx([15.0, 0.0, 0.0])
        assert await t.position_m() == pytest.approx((0.005, 0.0, 0.0))
        await t.close()


def test_the_fake_reports_its_offset_as_grbl_does():
    # report.c: WCO in the first report after a reset, then every 10th idle (every 30th busy);
    # $# lists G54-G59, G28, G30, G92 and TLO; $13=1 prints inches to 4 decimals
    dev = FakeGrbl(work_offset_mm=(100.0, 50.0, 0.0))
    with_wco = [i for i in range(25) if b"|WCO:100.000,50.000,0.000>" in dev.status_report(0.0)]
    assert with_wco == [0, 10, 20]
    params = dev.execute("$#", 0.0).decode().split("\r\n")
    assert params[0] == "[G54:100.000,50.000,0.000]" and params[-3:] == ["[TLO:0.000]", "ok", ""]
    assert [p[:4] for p in params[1:9]] == ["[G55", "[G56", "[G57", "[G58", "[G59", "[G28", "[G30", "[G92"]
    assert dev.execute("$13=1", 0.0) == b"ok\r\n" and b"$13=1\r\n" in dev.execute("$$", 0.0)
    assert dev.execute("$#", 0.0).startswith(b"[G54:3.9370,1.9685,0.0000]\r\n")
    dev.soft_reset(0.0)  # the table at machine zero: work (-100, -50) mm
    assert dev.status_report(0.0) == b"<Idle|MPos:0.0000,0.0000,0.0000|FS:0,0|WCO:3.9370,1.9685,0.0000>\r\n"


async def test_an_offset_reported_late_is_waited_for_on_connect():
    # A controller not reset by opening the port (reset_on_open False) is mid-way between two
    # WCO reports: the driver polls until one comes instead of taking the offset as zero.
    async with memory(FakeGrbl(work_offset_mm=(100.0, 50.0, 0.0), reset_on_open=False)) as dev:
        dev._rest = np.array([130.0, 70.0, 0.0])  # machine mm: work (30, 20)
        dev.wco_counter = 7
        t = table(dev, origin_m=[0.2, 0.1, 0.0])
        assert await t.position_m() == pytest.approx((0.23, 0.12, 0.0))
        await t.move_to((0.25, 0.1, 0.0))
        assert dev.position_mm(dev.now()).tolist() == pytest.approx([150.0, 50.0, 0.0])
        await t.close()


async def test_inch_reports_are_read_as_inches():
    # $13=1: Grbl reports every coordinate in inches (G-code stays mm with G21)
    async with memory(FakeGrbl(rapid_mm_s=1000.0, work_offset_mm=(100.0, 50.0, 0.0), report_inches=True)) as dev:
        dev._rest = np.array([130.0, 70.0, 0.0])
        t = table(dev)
        assert await t.position_m() == pytest.approx((0.03, 0.02, 0.0), abs=1e-5)
        await t.move_to((0.06, 0.01, 0.0))  # arrival is judged in mm: 1.1811 in is 30 mm, not 1.2 mm
        assert dev.position_mm(dev.now()).tolist() == pytest.approx([160.0, 60.0, 0.0])
        assert await t.position_m() == pytest.approx((0.06, 0.01, 0.0), abs=1e-5)
        await t.close()


async def test_work_positions_need_no_offset_and_a_missing_offset_is_one_line():
    async with memory(FakeGrbl(work_offset_mm=(100.0, 50.0, 0.0), reset_on_open=False)) as dev:
        dev.report_mpos = False  # $10=0: WPos, the work position itself
        dev._rest = np.array([130.0, 70.0, 0.0])
        dev.wco_counter = 7
        t = table(dev)
        assert await t.position_m() == pytest.approx((0.03, 0.02, 0.0))
        assert bytes(dev.rx).count(b"?") == 2  # the connection's first report, and this one
        await t.close()
    async with memory(FakeGrbl(work_offset_mm=(100.0, 50.0, 0.0))) as dev:
        original = dev.status_report
        dev.status_report = lambda now: re.sub(rb"\|WCO:[^|>]*", b"", original(now))  # built without WCO
        t = table(dev, reconnect_attempts=1)
        with pytest.raises(DeviceError, match=r"no work offset \(WCO:\) in 31 status reports reporting MPos: "
                                              r"set \$10=0 so that Grbl reports work positions$"):
            await t.position_m()
        assert dev.moves == []
        await t.close()


async def test_z_and_travel_limits_are_refused_before_moving(fake):
    t = table(fake, travel_mm=[600, 920])
    with pytest.raises(DeviceError, match="cannot move in z"):
        await t.move_to((0.1, 0.1, 0.05))
    with pytest.raises(DeviceError, match=r"Y = 950\.000 mm is outside the travel 0\.\.920 mm"):
        await t.move_to((0.1, 0.95, 0.0))
    assert fake.moves == []
    await t.close()


async def test_alarm_on_start(fake):
    fake.alarm = True
    t = table(fake, reconnect_attempts=1)
    with pytest.raises(DeviceError, match=r"controller is in Alarm \(home it with \$H, or set unlock: true\)"):
        await t.move_to((0.01, 0.0, 0.0))
    await t.close()
    t = table(fake, unlock=True)
    await t.move_to((0.01, 0.0, 0.0))
    assert fake.lines[:4] == ["$X", "$$", "G21", "G90"] and not fake.alarm
    await t.close()


async def test_alarm_during_move(fake):
    fake.rapid_mm_s = 10.0
    t = table(fake)
    await t.move_to((0.0, 0.0, 0.0))

    async def trip():
        await asyncio.sleep(0.05)
        fake.alarm = True

    task = asyncio.create_task(trip())
    with pytest.raises(DeviceError, match="controller entered Alarm during the move to X20.000 Y0.000"):
        await t.move_to((0.02, 0.0, 0.0))
    await task
    await t.close()


async def test_stalled_table_times_out(fake):
    t = table(fake, move_timeout_s=0.2)
    await t.move_to((0.01, 0.0, 0.0))
    fake.stall = True
    with pytest.raises(DeviceTimeout, match=r"did not reach X20\.000 Y0\.000 within 0\.2 s \(state Run, at 10\.000, 0\.000 mm\)"):
        await t.move_to((0.02, 0.0, 0.0))
    await t.close()


async def test_error_answer(fake):
    t = table(fake)
    await t.move_to((0.0, 0.0, 0.0))
    fake.alarm = True  # G-code is refused with error:9 while in Alarm
    with pytest.raises(DeviceError, match=r"'G0 X1\.000 Y0\.000' refused: error:9"):
        await t.move_to((0.001, 0.0, 0.0))
    await t.close()


async def test_silent_controller(fake):
    fake.mode = "silent"
    t = table(fake, reconnect_attempts=1)
    loop = asyncio.get_running_loop()
    start = loop.time()  # the virtual clock: the bound is the driver's, whatever the machine's load
    with pytest.raises(DeviceError, match=r"cannot connect \(1 attempt\): no status report within 0\.3 s"):
        await t.move_to((0.01, 0.0, 0.0))
    assert loop.time() - start < 1.5
    fake.mode = "normal"
    await t.close()


async def test_silent_during_move(fake):
    t = table(fake)
    await t.move_to((0.0, 0.0, 0.0))
    fake.mode = "silent"
    with pytest.raises(DeviceTimeout, match="no answer to 'G0 X10.000 Y0.000' within 0.3 s"):
        await t.move_to((0.01, 0.0, 0.0))
    await t.close()


async def test_garbage(fake):
    t = table(fake)
    await t.move_to((0.0, 0.0, 0.0))
    fake.mode = "garbage"
    with pytest.raises(DeviceError) as info:
        await t.move_to((0.01, 0.0, 0.0))
    assert str(info.value).startswith(f"grbl on {fake.path}: ")
    await t.close()


async def test_reconnect_after_drop(fake):
    t = create_driver("positioner", {"type": "grbl", "port": fake.path, "timeout_s": TIMEOUT_S, "boot_s": 0,
                                     "poll_interval_s": 0.01}, source="t.yaml")
    t = t if fake.on_pty else in_memory(t, fake)
    await t.move_to((0.01, 0.0, 0.0))
    fake.drop()
    await t.move_to((0.02, 0.01, 0.0))
    assert t.connects == 2
    assert fake.lines[-3:] == ["G21", "G90", "G0 X20.000 Y10.000"]  # set-up again on the new link
    fake.mode = "drop"
    await t.move_to((0.0, 0.0, 0.0))
    assert t.connects == 3
    await t.close()
    await t.close()


# --- continuous paths ---------------------------------------------------------------------------

IDLE0 = b"<Idle|MPos:0.000,0.000,0.000|FS:0,0>\r\n"
SETTINGS = (b"$11=0.010\r\n$110=30000.000\r\n$111=30000.000\r\n$112=1000.000\r\n"
            b"$120=5000.000\r\n$121=5000.000\r\n$122=100.000\r\nok\r\n")
# the first report after a reset carries the work offset; $$ for $13 (and the limits) on connect
CONNECT = [(b"?", IDLE0.replace(b">", b"|WCO:0.000,0.000,0.000>")), (b"$$\n", SETTINGS),
           (b"G21\n", b"ok\r\n"), (b"G90\n", b"ok\r\n")]


def scripted_table() -> GrblPositioner:
    return GrblPositioner(port="/dev/ttyACM0", timeout_s=TIMEOUT_S, boot_s=0.0, poll_interval_s=0.01)


SERPENTINE_M = [(0.0, 0.0, 0.0), (0.05, 0.0, 0.0), (0.10, 0.0, 0.0),  # collinear points: one line per row
                (0.10, 0.02, 0.0), (0.05, 0.02, 0.0), (0.0, 0.02, 0.0),
                (0.0, 0.04, 0.0), (0.10, 0.04, 0.0), (0.10, 0.06, 0.0), (0.0, 0.06, 0.0)]
SERPENTINE_GCODE = [b"G1 X100.000 Y0.000 F30000\n", b"G1 X100.000 Y20.000\n", b"G1 X0.000 Y20.000\n",
                    b"G1 X0.000 Y40.000\n", b"G1 X100.000 Y40.000\n", b"G1 X100.000 Y60.000\n",
                    b"G1 X0.000 Y60.000\n"]


async def test_path_exact_bytes_with_character_counting():
    first = b"".join(SERPENTINE_GCODE[:6])  # 122 bytes: the seventh (18) no longer fits in 127
    assert len(first) == 122 and len(first) + len(SERPENTINE_GCODE[6]) > RX_BUFFER_BYTES - 1
    script = CONNECT + [
        (b"G0 X0.000 Y0.000\n", b"ok\r\n"), (b"?", IDLE0),  # to the start, wait until there
        (first, b"ok\r\n"),  # only the first line is answered: 96 bytes still in the buffer
        (b"?", b"<Run|MPos:10.000,0.000,0.000|FS:9000,0>\r\n"),
        (SERPENTINE_GCODE[6], b"ok\r\n" * 6),  # sent once 96 + 18 <= 127
        (b"?", b"<Idle|MPos:0.000,60.000,0.000|FS:0,0>\r\n"),
    ]
    # expected_protocol checks on leaving that exactly these bytes went out, in order, all of them
    async with expected_protocol(scripted_table, script) as t:
        plan = await t.start_path(SERPENTINE_M, 0.5)
        assert [g.encode() + b"\n" for g in plan.gcode] == SERPENTINE_GCODE
        assert plan.feed_mm_min == 30000.0
        await t.wait_path()
        assert t.path_done()
        assert t._path.max_in_flight <= RX_BUFFER_BYTES - 1


async def test_impossible_speed_is_refused_in_one_line_before_anything_moves():
    script = CONNECT
    async with expected_protocol(scripted_table, script) as t:  # on leaving: no G0, no G1 went out
        with pytest.raises(DeviceError) as info:
            await t.start_path(SERPENTINE_M, 0.6)
        msg = str(info.value)
        assert "\n" not in msg
        assert msg == (f"grbl on {t.port}: 0.6 m/s (36000 mm/min) is faster than the table can move: at "
                       "most 30000 mm/min (0.5 m/s) from (0, 0, 0) mm to (100, 0, 0) mm (the controller's "
                       "$110-$112/$120-$122)")
        await asyncio.sleep(0.05)


def limits(rate=30000.0, accel=1000.0):
    return TableLimits(np.full(3, rate), np.full(3, accel), 0.01, "test")


def test_plan_limits_without_io():
    t = GrblPositioner(port="/dev/null", origin_m=[0.34, 0.0, 0.0])
    row = [(0.34, 0.0, 0.0), (0.94, 0.0, 0.0)]  # 600 mm
    plan = t.plan_path(row, 0.5, limits())  # exactly the table's 30,000 mm/min: allowed
    assert plan.gcode == ("G1 X600.000 Y0.000 F30000",)
    assert plan.duration_s == pytest.approx(0.6 / 0.5 + 500.0 / 1000.0)  # L/v + v/a
    assert plan.at_speed_share == pytest.approx((600 - 250) / 600)
    assert plan.position_m(0.5) == pytest.approx((0.34 + 0.125, 0.0, 0.0))
    assert plan.position_m(99.0) == pytest.approx((0.94, 0.0, 0.0))
    # a diagonal may go faster than either axis: sqrt(2) x 30,000 mm/min along 45 degrees
    t.plan_path([(0.34, 0.0, 0.0), (0.94, 0.6, 0.0)], 0.7, limits())
    with pytest.raises(DeviceError, match=r"0\.5001 m/s \(30006 mm/min\) is faster than the table can move"):
        t.plan_path(row, 0.5001, limits())
    # two 20 mm legs round a corner: v^2 = a L at best, 0.14 m/s
    with pytest.raises(DeviceError, match=r"never reaches 0\.5 m/s on this path: with its acceleration \(1000, 1000 "
                                          r"mm/s\^2\) and the corners it peaks at 0\.14\d m/s \(test\)$"):
        t.plan_path([(0.34, 0.0, 0.0), (0.36, 0.0, 0.0), (0.36, 0.02, 0.0)], 0.5, limits())
    # a finely sampled arc (1 mm steps, 1 m radius) is no obstacle: GRBL keeps its speed through it
    phi = np.arange(0, 0.6, 0.001)
    arc = np.stack([0.34 + np.sin(phi), 1.0 - np.cos(phi), 0 * phi], axis=1)
    plan = t.plan_path(arc, 0.5, limits())
    assert len(plan.gcode) > 400 and plan.at_speed_share > 0.5  # (3-decimal rounding makes a few collinear)
    with pytest.raises(DeviceError, match="maximum feed is unknown: set max_feed_mm_min"):
        t.plan_path(row, 0.5, limits(rate=np.inf))
    with pytest.raises(DeviceError, match="acceleration is unknown: set accel_mm_s2"):
        t.plan_path(row, 0.5, limits(accel=np.inf))
    for bad in (0.0, -1.0, float("nan"), "fast", True):
        with pytest.raises(DeviceError, match="path speed must be a positive number of m/s"):
            t.plan_path(row, bad, limits())
    with pytest.raises(DeviceError, match="at least two"):
        t.plan_path(row[:1], 0.5, limits())
    with pytest.raises(DeviceError, match="cannot move in z"):
        t.plan_path([(0.34, 0.0, 0.0), (0.5, 0.0, 0.1)], 0.5, limits())


def test_grbl_is_a_path_follower_and_static_is_not():
    from ris_core.drivers import PathFollower
    from ris_core.drivers.static import StaticPositioner

    assert isinstance(GrblPositioner(port="/dev/null"), PathFollower)
    assert not isinstance(StaticPositioner(), PathFollower)


def test_limit_keys_are_checked_in_one_line():
    with pytest.raises(ConfigError, match=r"^t\.yaml: drivers\.positioner\.max_feed_mm_min: must be > 0, got -5"):
        create_driver("positioner", {"type": "grbl", "port": "/dev/null", "max_feed_mm_min": -5}, source="t.yaml")
    with pytest.raises(ConfigError, match=r"drivers\.positioner\.accel_mm_s2: must be a number"):
        create_driver("positioner", {"type": "grbl", "port": "/dev/null", "accel_mm_s2": "fast"}, source="t.yaml")


async def test_configured_limits_tighten_the_controllers():
    async with memory(FakeGrbl(max_rate_mm_min=30000.0, accel_mm_s2=2000.0)) as dev:
        t = table(dev, max_feed_mm_min=6000, accel_mm_s2=4000)
        lim = await t.table_limits()
        assert lim.max_rate_mm_min.tolist() == [6000.0] * 3 and lim.accel_mm_s2.tolist() == [2000.0] * 3
        assert lim.junction_deviation_mm == 0.01
        with pytest.raises(DeviceError,
                           match=r"at most 6000 mm/min .*max_feed_mm_min/accel_mm_s2 and the controller's"):
            await t.start_path([(0.0, 0.0, 0.0), (0.1, 0.0, 0.0)], 0.2)
        assert dev.moves == []
        await t.close()
        dev.lines.clear()
        t = table(dev, read_settings=False)
        with pytest.raises(DeviceError, match="maximum feed is unknown"):
            await t.start_path([(0.0, 0.0, 0.0), (0.1, 0.0, 0.0)], 0.2)
        assert dev.lines == []  # refused before it even connected
        await t.close()


async def test_fake_table_follows_the_path_and_reports_where_it_is():
    # a zigzag of 24 corners: more lines than GRBL's planner holds and more bytes than its buffer
    async with memory(FakeGrbl(max_rate_mm_min=12000.0, accel_mm_s2=20000.0)) as dev:
        t = table(dev)
        pts = [(0.0, 0.0, 0.0)] + [(0.004 * (i + 1), 0.004 * (i % 2), 0.0) for i in range(24)]
        loop = asyncio.get_running_loop()
        plan = await t.start_path(pts, 0.1)
        assert len(plan.gcode) == 24 and sum(len(g) + 1 for g in plan.gcode) > 3 * RX_BUFFER_BYTES
        with pytest.raises(DeviceError, match="cannot move_to while a path is running"):
            await t.move_to((0.0, 0.0, 0.0))
        samples = []
        while not t.path_done():
            samples.append(await t.position_now())
            await asyncio.sleep(0.02)
        assert dev.rx_overflows == 0 and t._path.max_in_flight <= RX_BUFFER_BYTES - 1
        assert dev.planner_peak == dev.planner_blocks  # its planner was full: some oks came late
        assert dev.moves == ["G0 X0.000 Y0.000"] + list(plan.gcode)
        times = [s for _, s in samples]
        assert len(samples) >= 5 and times == sorted(times)
        reported = {tuple(np.round(mm, 3)) for _, mm in dev.reports}
        for (x, y, z), t_s in samples:
            assert tuple(np.round([x * 1000, y * 1000, z * 1000], 3)) in reported  # what the table said
            assert 0.0 <= y <= 0.004 + 1e-6 and 0.0 <= x <= 0.096 + 1e-6
        assert await t.position_m() == pytest.approx((0.096, 0.004, 0.0))
        # position_at: between the reports around each instant; x only grows along this zigzag
        t_first, t_last = t.reports[0][0], t.reports[-1][0]
        xs = [(await t.position_at(float(ti)))[0] for ti in np.linspace(t_first, t_last, 200)]
        assert np.all(np.diff(xs) >= -1e-12) and 0.0 <= xs[0] < 0.004 and xs[-1] == pytest.approx(0.096)
        assert loop.time() - t.path_started_s >= plan.duration_s * 0.9
        await t.move_to((0.0, 0.0, 0.0))  # the link is free again
        await t.close()


async def test_position_at_interpolates_between_reports():
    t = GrblPositioner(port="/dev/null")
    t.reports.extend([(10.0, (0.0, 0.0, 0.0)), (10.1, (0.01, 0.02, 0.0)), (10.2, (0.03, 0.02, 0.0))])
    assert await t.position_at(10.05) == pytest.approx((0.005, 0.01, 0.0))
    assert await t.position_at(10.1) == (0.01, 0.02, 0.0)
    assert await t.position_at(10.15) == pytest.approx((0.02, 0.02, 0.0))
    with pytest.raises(DeviceError, match=r"t = 9\.000000 s is older than the oldest status report kept"):
        await t.position_at(9.0)
    with pytest.raises(DeviceError, match="time must be a finite number of seconds"):
        await t.position_at(float("nan"))


async def test_position_at_waits_for_the_next_report_during_a_path(fake):
    fake.accel_mm_s2[:] = 5000.0
    fake.max_rate_mm_min[:] = 6000.0
    t = table(fake, poll_interval_s=0.05)
    await t.start_path([(0.0, 0.0, 0.0), (0.05, 0.0, 0.0)], 0.05)
    loop = asyncio.get_running_loop()
    await asyncio.sleep(0.2)
    asked = loop.time()
    x = (await t.position_at(asked))[0]
    assert t.reports[-1][0] >= asked  # it waited for a report after the instant it was asked about
    before = [p[0] for ti, p in t.reports if ti <= asked][-1]
    after = [p[0] for ti, p in t.reports if ti >= asked][0]
    assert before <= x <= after and 0.0 < x < 0.05
    await t.wait_path()
    with pytest.raises(DeviceError, match="no status report at or after"):
        await t.position_at(loop.time() + 60.0)  # the future, with the table Idle
    await t.close()


async def test_stop_path_holds_and_resets():
    async with memory(FakeGrbl(max_rate_mm_min=6000.0, accel_mm_s2=5000.0)) as dev:
        t = table(dev)
        await t.start_path([(0.0, 0.0, 0.0), (0.1, 0.0, 0.0)], 0.05)  # 2 s
        await asyncio.sleep(0.2)
        await t.stop_path()
        await asyncio.sleep(0.05)  # let the fake read what was written
        assert re.search(rb"!\?+\x18$", bytes(dev.rx))  # hold, poll until held, reset
        x = (await t.position_m())[0]
        assert 0.001 < x < 0.05
        await asyncio.sleep(0.1)
        assert (await t.position_m())[0] == pytest.approx(x)  # it stays stopped
        assert t.path_done()
        await t.move_to((0.0, 0.0, 0.0))
        await t.close()


async def test_alarm_during_path_is_one_line_and_the_path_is_failed():
    async with memory(FakeGrbl(max_rate_mm_min=6000.0, accel_mm_s2=5000.0)) as dev:
        t = table(dev)
        await t.start_path([(0.0, 0.0, 0.0), (0.1, 0.0, 0.0)], 0.05)
        await asyncio.sleep(0.1)
        dev.alarm = True
        with pytest.raises(DeviceError, match=r"controller entered Alarm during the path$"):
            await t.wait_path()
        with pytest.raises(DeviceError, match="Alarm"):
            t.path_done()
        await t.close()


async def test_close_during_a_path_stops_the_table():
    async with memory(FakeGrbl(max_rate_mm_min=6000.0, accel_mm_s2=5000.0)) as dev:
        t = table(dev)
        await t.start_path([(0.0, 0.0, 0.0), (0.1, 0.0, 0.0)], 0.05)
        await asyncio.sleep(0.1)
        await t.close()
        loop = asyncio.get_running_loop()
        assert not dev.moving(loop.time())


async def test_positions_are_stamped_with_the_instant_the_table_reported():
    # driver and table share one manual clock: each stamp is exactly the instant of the report,
    # and the reported positions follow the path's trapezoid (0.5 m/s, 1000 mm/s^2, 300 mm)
    now = [0.0]
    async with memory(FakeGrbl(max_rate_mm_min=30000.0, accel_mm_s2=1000.0, clock=lambda: now[0])) as dev:
        t = table(dev)
        t.clock = lambda: now[0]
        plan = await t.start_path([(0.0, 0.0, 0.0), (0.3, 0.0, 0.0)], 0.5)
        assert plan.duration_s == pytest.approx(0.3 / 0.5 + 0.5 / 1.0)  # L/v + v/a
        while not dev.moves[1:]:  # the table plans the G1 when it reads it, still at t = 0
            await asyncio.sleep(0.001)
        xs = []
        while not t.path_done():
            now[0] += 0.02
            (x, _, _), t_s = await t.position_now()
            # stamped in the middle of [the '?' sent, the answer in less its time on the wire]: a
            # '?' sent after this call, while the clock stood still, so exactly now
            assert t_s == pytest.approx(now[0], abs=1e-12)
            made = [mm[0] for t_fake, mm in dev.reports if abs(t_fake - t_s) <= 0.02 + 1e-9]
            assert any(abs(x * 1000 - m) <= 5e-4 for m in made)
            xs.append(x)
        assert len(xs) >= 40 and xs[-1] == pytest.approx(0.3)
        # what the table reported, on its own clock (the move was planned at t = 0)
        log = {}
        for t_fake, mm in dev.reports:
            log[round(t_fake, 9)] = mm[0]
        times = np.array(sorted(log))
        x_mm = np.array([log[k] for k in times])
        speed = np.diff(x_mm) / np.diff(times)
        assert speed.max() <= 500.0 + 1e-6 and speed.min() >= -1e-9  # never above the feed
        # mean speeds over consecutive intervals differ by at most a x (the time between their
        # midpoints), at 1000 mm/s^2
        mid = 0.5 * (times[1:] + times[:-1])
        assert np.all(np.abs(np.diff(speed)) <= 1000.0 * np.diff(mid) + 1e-6)
        assert speed.max() == pytest.approx(500.0)  # and it does reach the speed
        moving = times[np.diff(x_mm, append=x_mm[-1]) > 0]
        assert moving[-1] == pytest.approx(plan.duration_s, abs=0.021)  # arrives when L/v + v/a says
        for t_fake, xm in zip(times, x_mm):
            assert xm / 1000.0 == pytest.approx(plan.position_m(t_fake)[0], abs=1e-6)  # the driver's prediction
        await t.close()


async def test_injected_clock_drives_the_fake_table():
    now = [0.0]
    async with memory(FakeGrbl(max_rate_mm_min=30000.0, accel_mm_s2=1000.0, clock=lambda: now[0])) as dev:
        t = table(dev)
        await t.position_m()
        # plan a 600 mm move in the fake's own time, then look at it at chosen instants
        dev._session.feed(b"G1 X600 F30000\n", dev.now())
        for t_fake, x_mm in [(0.25, 31.25), (1.0, 375.0), (5.0, 600.0)]:
            now[0] = t_fake
            assert (await t.position_m())[0] == pytest.approx(x_mm / 1000.0)
        await t.close()


async def test_stalled_table_fails_the_path_in_one_line(fake):
    fake.accel_mm_s2[:] = 5000.0
    fake.max_rate_mm_min[:] = 6000.0
    t = table(fake, move_timeout_s=0.2)
    await t.move_to((0.0, 0.0, 0.0))
    fake.stall = True
    await t.start_path([(0.0, 0.0, 0.0), (0.01, 0.0, 0.0)], 0.1)  # 0.12 s if it moved: 1.5 x that + 0.2 s allowed
    with pytest.raises(DeviceTimeout, match=r"did not finish the path within 0\.38 s \(state Run, at 0\.000, 0\.000 mm\)$"):
        await t.wait_path()
    await t.close()


@pytest.mark.parametrize("failure", ["silent", "drop", "garbage"])
async def test_a_controller_failing_mid_path_fails_the_path_in_one_line(fake, failure):
    fake.accel_mm_s2[:] = 5000.0
    fake.max_rate_mm_min[:] = 6000.0
    t = table(fake, move_timeout_s=5.0)
    await t.start_path([(0.0, 0.0, 0.0), (0.1, 0.0, 0.0)], 0.05)  # 2 s
    await asyncio.sleep(0.1)
    if failure == "drop":
        fake.drop()
    else:
        fake.mode = failure
    with pytest.raises(DeviceError) as info:
        await t.wait_path()
    msg = str(info.value)
    assert msg.startswith(f"grbl on {fake.path}: ") and "\n" not in msg
    if failure == "silent":
        assert msg.endswith("no status report within 0.3 s during the path")
    fake.mode = "normal"
    await t.move_to((0.0, 0.0, 0.0))  # the next call connects again (and resets a held controller)
    assert not fake.hold and fake.position_mm(asyncio.get_running_loop().time()).tolist() == [0.0, 0.0, 0.0]
    await t.close()


async def test_a_controller_found_holding_is_reset_on_connect(fake):
    fake.hold = True  # e.g. a path stopped by someone else without the reset
    t = table(fake)
    await t.move_to((0.01, 0.0, 0.0))
    assert bytes(fake.rx).startswith(b"?\x18") and not fake.hold
    assert fake.lines == ["$$", "G21", "G90", "G0 X10.000 Y0.000"]
    await t.close()


# --- the same on a real pty (SerialLine, pyserial in a worker thread, is what these test) -----------


@pytest.mark.real_io
async def test_exact_gcode_and_arrival_on_a_pty(pty_fake):
    await test_exact_gcode_and_arrival(pty_fake)


@pytest.mark.real_io
async def test_silent_controller_on_a_pty(pty_fake):
    await test_silent_controller(pty_fake)


@pytest.mark.real_io
async def test_reconnect_after_drop_on_a_pty(pty_fake):
    await test_reconnect_after_drop(pty_fake)


@pytest.mark.real_io
async def test_a_controller_dropped_mid_path_on_a_pty(pty_fake):
    await test_a_controller_failing_mid_path_fails_the_path_in_one_line(pty_fake, "drop")
