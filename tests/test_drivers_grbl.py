"""GRBL positioner against the fake table on a pty: G-code on the wire, polling until Idle at the
target, coordinates, alarms, stalls, timeouts, garbage and reconnection."""

from __future__ import annotations

import asyncio
import time

import pytest

from ris_core.drivers import DeviceTimeout, create_driver
from ris_core.drivers.grbl import GrblPositioner, parse_status
from ris_core.errors import DeviceError
from ris_testbed.fakes import FakeGrbl

TIMEOUT_S = 0.3


@pytest.fixture
async def fake():
    f = FakeGrbl(rapid_mm_s=1000.0)
    await f.start()
    yield f
    await f.stop()


def table(fake, **kw) -> GrblPositioner:
    kw.setdefault("timeout_s", TIMEOUT_S)
    kw.setdefault("boot_s", 0.0)
    kw.setdefault("poll_interval_s", 0.01)
    kw.setdefault("reconnect_attempts", 2)
    kw.setdefault("reconnect_delay_s", 0.01)
    return GrblPositioner(port=fake.path, **kw)


async def test_exact_gcode_and_arrival(fake):
    t = table(fake, origin_m=[0.34, 0.0, 0.0])
    await t.move_to((0.39, 0.02, 0.0))
    # (0.39 - 0.34) m = 50 mm in x, 20 mm in y
    assert fake.lines == ["G21", "G90", "G0 X50.000 Y20.000"]
    assert b"G21\nG90\nG0 X50.000 Y20.000\n?" in bytes(fake.rx)
    assert bytes(fake.rx).startswith(b"?")  # the connection starts with a status query
    loop_now = asyncio.get_running_loop().time()
    assert fake.position_mm(loop_now).tolist() == pytest.approx([50.0, 20.0, 0.0])
    assert not fake.moving(loop_now)  # it returned on arrival, not on 'ok'
    assert await t.position_m() == pytest.approx((0.39, 0.02, 0.0))
    await t.close()


async def test_move_takes_as_long_as_the_table(fake):
    fake.rapid_mm_s = 200.0
    t = table(fake)
    start = time.monotonic()
    await t.move_to((0.04, 0.03, 0.0))  # 50 mm at 200 mm/s = 0.25 s
    assert time.monotonic() - start >= 0.24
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
    assert s.state == "Hold" and s.wpos_mm == (1.0, 2.0, 3.0)
    for bad in ("Idle|MPos:1,2,3", "<Idle|FS:0,0>", "<|MPos:1,2,3>"):
        with pytest.raises(ValueError):
            parse_status(bad)


async def test_work_offset_is_applied(fake):
    # Work coordinates = machine position - WCO: a table reporting MPos with a WCO of 10 mm in x
    original = fake.status_report

    def with_wco(now):
        return original(now).replace(b"|FS:", b"|WCO:10.000,0.000,0.000|FS:")

    fake.status_report = with_wco
    t = table(fake)
    # the fake moves in its own (machine) frame; the target 5 mm work = 5 mm machine here, so the
    # driver sees work x = 5 - 10 = -5 and keeps polling until the move times out
    t.move_timeout_s = 0.2
    with pytest.raises(DeviceTimeout, match=r"did not reach X5\.000 Y0\.000 within 0\.2 s \(state Idle, at -5\.000"):
        await t.move_to((0.005, 0.0, 0.0))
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
    assert fake.lines[:3] == ["$X", "G21", "G90"] and not fake.alarm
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
    start = time.monotonic()
    with pytest.raises(DeviceError, match=r"cannot connect \(1 attempt\): no status report within 0\.3 s"):
        await t.move_to((0.01, 0.0, 0.0))
    assert time.monotonic() - start < 1.5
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
