"""The fakes follow their devices' documented quirks, so that the drivers are tested against the
protocol and not against our own assumptions. Sans-IO where possible (``session.feed(data, now)``),
in memory on a virtual clock for timing, and on a real pty or socket where that is what is tested."""

from __future__ import annotations

import asyncio
import math
import os

import numpy as np
import pytest

from ris_core.drivers import DeviceTimeout, LinkLost
from ris_testbed.fakes import FakeGrbl, FakeOpenRis, FakeOpenSourceRis, FakeScpiInstrument
from ris_testbed.fakes.grbl import BANNER as GRBL_BANNER
from ris_testbed.fakes.opensourceris import BANNER

pytestmark = pytest.mark.virtual_clock

HEX = "0123456789ABCDEF" * 4


# --- OpenSourceRIS firmware parser ---------------------------------------------------------------


def board():
    dev = FakeOpenSourceRis()
    return dev, dev.new_session()


def test_pattern_command_and_read_back():
    dev, fw = board()
    assert fw.feed(b"?Pattern\n", 0) == b"#0X" + b"0" * 64 + b"\n"
    assert fw.feed(f"!0X{HEX}\n".encode(), 0) == b"#OK\n"
    assert fw.feed(b"?Pattern\n", 0) == f"#0X{HEX}\n".encode()
    assert dev.pattern[:8].tolist() == [0, 0, 0, 0, 0, 0, 0, 1]  # "01" -> 0000 0001


def test_lower_case_is_upper_cased_like_the_firmware():
    dev, fw = board()
    assert fw.feed(f"!0x{HEX.lower()}\n".encode(), 0) == b"#OK\n"
    assert fw.feed(b"?pattern\n", 0) == f"#0X{HEX}\n".encode()


def test_carriage_return_discards_the_command():
    dev, fw = board()
    assert fw.feed(f"!0X{HEX}\r\n".encode(), 0) == b""
    assert dev.pattern.sum() == 0
    assert fw.feed(f"!0X{HEX}\n".encode(), 0) == b"#OK\n"  # and the parser is ready again


def test_malformed_commands_get_no_answer():
    dev, fw = board()
    for junk in (b"!0X12\n", b"!0XZZ" + b"0" * 62 + b"\n", b"?Patern\n", b"?Vext1\n", b"hello\n",
                 b"!0X" + b"0" * 70 + b"\n"):
        assert fw.feed(junk, 0) == b"", junk
    assert fw.feed(b"A" * 200 + b"!" + b"1" * 130 + b"\n", 0) == b""  # overflow of the 128-char FIFO
    assert fw.feed(b"?Vext\n", 0) == b"#12.00 V\n"


def test_split_input_and_other_commands():
    dev, fw = board()
    command = f"!0X{HEX}\n".encode()
    assert fw.feed(command[:10], 0) == b""
    assert fw.feed(command[10:], 0) == b"#OK\n"
    assert fw.feed(b"!BT-Key=524953\n", 0) == b"#OK\n"
    assert fw.feed(b"!Reset\n", 0) == b""  # restarting: the banner comes later (see the pty test)
    assert dev.resets == 1 and dev.pattern.sum() == 0
    assert fw.feed(b"?Pattern\n", 0.4) == b""  # deaf for reset_deaf_s = 0.5 s
    assert fw.feed(b"?Pattern\n", 0.6) == b"#0X" + b"0" * 64 + b"\n"
    assert dev.commands == [b"!0X" + HEX.encode(), b"!BT-KEY=524953", b"!RESET", b"?PATTERN"]


def test_banner_is_the_firmwares_eight_lines():
    # main.c initString0..5: "\nOpen Source RIS\n", "Firmware version: 1.1\n", "Serial no.: 000\n"
    # with its last three characters replaced by serialNumber[8..10] of "#SerNo:   0" ("  0"),
    # "Row count: 16\n", "Column count: 16\n", "\n#READY!\n"
    assert BANNER.split(b"\n")[:-1] == [b"", b"Open Source RIS", b"Firmware version: 1.1", b"Serial no.:   0",
                                        b"Row count: 16", b"Column count: 16", b"", b"#READY!"]


def test_characters_outside_the_set_drop_the_command_silently():
    dev, fw = board()
    good = f"!0X{HEX}\n".encode()
    for i, bad in enumerate((b" ", b"#", b".", b"\r", b"\t", b"_", b"\x00", b"\xc4")):
        assert fw.feed(good[:20] + bad + good[20:], 0) == b"", bad
    assert fw.feed(b"?Pat-tern\n", 0) == b""  # '-' and '=' only in a command, letters only in a request
    assert fw.feed(b"?Pattern1\n", 0) == b""
    assert dev.pattern.sum() == 0 and dev.commands == []
    assert fw.feed(good, 0) == b"#OK\n"


def test_a_command_right_behind_another_destroys_both():
    dev, fw = board()
    # Sent in one burst: the second '!' arrives while ?Pattern waits for the main loop.
    assert fw.feed(f"?Pattern\n!0X{HEX}\n".encode(), 0) == b""
    assert dev.destroyed == 1 and dev.pattern.sum() == 0 and dev.commands == []
    assert fw.feed(f"!0X{HEX}\n".encode(), 0) == b"#OK\n"  # one at a time is fine
    assert fw.feed(b"?Pattern\n", 0) == f"#0X{HEX}\n".encode()


async def test_reset_is_deaf_then_prints_the_banner_in_memory():
    # The same rules as on the pty below, through a MemoryLink on the virtual clock: 0.5 s deaf
    # (the real board's), read exactly then, at no cost in wall time.
    dev = FakeOpenSourceRis(banner_on_start=False, reset_deaf_s=0.5)
    link = dev.memory_link()
    await link.open()
    loop = asyncio.get_running_loop()
    start = loop.time()
    await link.write(b"!Reset\n")
    await asyncio.sleep(0.05)
    await link.write(b"?Pattern\n")  # lost: the board is still restarting
    with pytest.raises(DeviceTimeout, match=r"fake opensourceris: no answer to \?Pattern within 0\.3 s"):
        await link.readline(0.3, what="?Pattern")
    assert await link.readline(1.0) == b""  # the banner's first line, at power-up ...
    assert loop.time() - start == pytest.approx(0.5)  # ... 0.5 s after the !Reset
    rest = [await link.readline(0.0) for _ in range(7)]
    assert b"\n".join([b""] + rest) + b"\n" == BANNER and dev.resets == 1
    assert dev.commands == [b"!RESET"]
    await link.write(b"?Pattern\n")
    assert await link.readline(0.1) == b"#0X" + b"0" * 64
    dev.drop()  # unplugged: the link sees the end, and a new opening is a new session
    with pytest.raises(LinkLost, match="connection closed"):
        await link.read_available(1.0)
    await link.close()
    await link.open()
    assert dev.connections == 2
    await link.close()
    await dev.stop()
    with pytest.raises(LinkLost, match="cannot connect: Connection refused"):
        await link.open()


@pytest.mark.real_io
async def test_reset_is_deaf_then_prints_the_banner():
    async with FakeOpenSourceRis(banner_on_start=False, reset_deaf_s=0.2) as dev:
        fd = os.open(dev.path, os.O_RDWR | os.O_NOCTTY)
        os.set_blocking(fd, False)
        loop = asyncio.get_running_loop()

        async def read_for(seconds):
            data = b""
            deadline = loop.time() + seconds
            while loop.time() < deadline:
                await asyncio.sleep(0.01)
                try:
                    data += os.read(fd, 1000)
                except BlockingIOError:
                    pass
            return data

        try:
            os.write(fd, b"!Reset\n")
            await asyncio.sleep(0.05)
            os.write(fd, b"?Pattern\n")  # lost: the board is still restarting
            data = await read_for(0.4)
            assert data == BANNER and dev.resets == 1
            assert dev.commands == [b"!RESET"]
            os.write(fd, b"?Pattern\n")
            assert await read_for(0.1) == b"#0X" + b"0" * 64 + b"\n"
            assert dev.resets == 1  # the one !Reset: the lost ?Pattern did not restart it again
        finally:
            os.close(fd)


@pytest.mark.real_io
async def test_pty_is_raw_and_survives_reopening():
    async with FakeOpenSourceRis(banner_on_start=False) as dev:
        loop = asyncio.get_running_loop()
        for _ in range(2):  # a driver opening and closing the port twice
            fd = os.open(dev.path, os.O_RDWR | os.O_NOCTTY)
            try:
                os.write(fd, b"?Pattern\n")
                data = b""
                deadline = loop.time() + 2.0
                while not data.endswith(b"\n") and loop.time() < deadline:
                    await asyncio.sleep(0.01)
                    try:
                        os.set_blocking(fd, False)
                        data += os.read(fd, 100)
                    except BlockingIOError:
                        pass
                assert data == b"#0X" + b"0" * 64 + b"\n"  # no echo, no CR/LF translation
            finally:
                os.close(fd)
        assert dev.connections == 1


@pytest.mark.real_io
async def test_pty_link_follows_drop(tmp_path):
    link = tmp_path / "ttyRIS"
    async with FakeOpenSourceRis(link) as dev:
        dev.drop()
        assert os.path.realpath(link) == dev.slave_name and os.path.exists(link)
        assert dev.drops == 1 and dev.connections == 2
        assert os.readlink(link) == dev.slave_name  # the link points at the new pty
    assert not link.exists()


def test_modes_are_checked():
    with pytest.raises(ValueError):
        FakeOpenSourceRis().mode = "broken"


# --- GRBL ------------------------------------------------------------------------------------------


def grbl():
    dev = FakeGrbl(rapid_mm_s=100.0)
    return dev, dev.new_session()


def test_grbl_lines_and_status():
    dev, c = grbl()
    # the first report after a reset carries the work offset (WCO), as Grbl's does
    assert c.feed(b"?", 0.0) == b"<Idle|MPos:0.000,0.000,0.000|FS:0,0|WCO:0.000,0.000,0.000>\r\n"
    assert c.feed(b"G21\n", 0.0) == b"ok\r\n"
    assert c.feed(b"\n", 0.0) == b"ok\r\n"  # an empty line is answered, for syncing
    assert c.feed(b"G0 X10 Y0\r\n", 0.0) == b"ok\r\nok\r\n"  # \r and \n both end a line
    assert c.feed(b"?", 0.05) == b"<Run|MPos:5.000,0.000,0.000|FS:6000,0>\r\n"  # 100 mm/s
    assert c.feed(b"?", 0.2) == b"<Idle|MPos:10.000,0.000,0.000|FS:0,0>\r\n"


def test_grbl_realtime_query_inside_a_line():
    dev, c = grbl()
    out = c.feed(b"G0 X1?0\n", 0.0)  # '?' is picked out of the stream wherever it is
    assert out == b"<Idle|MPos:0.000,0.000,0.000|FS:0,0|WCO:0.000,0.000,0.000>\r\nok\r\n"
    assert dev.moves == ["G0 X10"]


def test_grbl_errors_and_alarm():
    dev, c = grbl()
    assert c.feed(b"G1 X5\n", 0) == b"error:22\r\n"  # no feed rate yet
    assert c.feed(b"G1 X5 F600\n", 0) == b"ok\r\n"
    assert c.feed(b"G20\n", 0) == b"error:20\r\n"
    assert c.feed(b"G0 X$\n", 0) == b"error:1\r\n"
    dev.alarm = True
    assert c.feed(b"G0 X1\n", 1) == b"error:9\r\n"
    assert c.feed(b"?", 1).startswith(b"<Alarm|")
    assert c.feed(b"$X\n", 1) == b"[MSG:Caution: Unlocked]\r\nok\r\n"
    assert c.feed(b"\x18", 1) == GRBL_BANNER


def test_grbl_relative_moves():
    dev, c = grbl()
    c.feed(b"G91\nG0 X5\nG0 X5 Y-2\n", 0.0)
    assert dev.position_mm(10.0).tolist() == [10.0, -2.0, 0.0]


def status(c, now):
    """(state, position mm, reported speed mm/min) from a '?' at ``now``."""
    from ris_core.drivers.grbl import parse_status

    st = parse_status(c.feed(b"?", now).decode().strip())
    feed = float(c.device.status_report(now).decode().split("FS:")[1].split(",")[0])
    return st.state, np.array(st.mpos_mm), feed


def accelerating_table(**kw):
    dev = FakeGrbl(accel_mm_s2=1000.0, max_rate_mm_min=30000.0, **kw)
    return dev, dev.new_session()


def test_grbl_straight_move_is_a_trapezoid():
    # 600 mm at 500 mm/s (30,000 mm/min) and 1000 mm/s^2: 0.5 s up to speed over 125 mm, 0.95 s
    # cruising, 0.5 s braking: arrives at L/v + v/a = 1.7 s
    dev, c = accelerating_table()
    assert c.feed(b"G1 X600 F30000\n", 0.0) == b"ok\r\n"
    state, pos, feed = status(c, 0.25)
    assert state == "Run" and pos[0] == pytest.approx(0.5 * 1000 * 0.25**2, abs=1e-3) and feed == 250 * 60
    assert status(c, 1.0)[1][0] == pytest.approx(125 + 500 * 0.5, abs=1e-3)
    assert status(c, 1.6999)[0] == "Run"
    state, pos, feed = status(c, 1.7001)
    assert state == "Idle" and pos.tolist() == [600.0, 0.0, 0.0] and feed == 0
    t = np.linspace(0.0, 1.8, 1801)
    x = np.array([dev.position_mm(ti)[0] for ti in t])
    v = np.diff(x) / np.diff(t)
    assert v.max() <= 500.0 + 1e-6  # never above the feed
    assert np.abs(np.diff(v) / np.diff(t)[1:]).max() <= 1000.0 * 1.01  # never above the acceleration
    assert np.all(np.diff(x) >= 0)


def test_grbl_feed_is_clamped_to_the_max_rate_as_grbl_does():
    dev, c = accelerating_table()
    c.feed(b"G1 X600 F60000\n", 0.0)  # asks 1000 mm/s, the table's $110 is 30,000 mm/min
    assert status(c, 1.0)[2] == 30000
    assert not dev.moving(1.7001)


def test_grbl_corner_slows_down_by_junction_deviation():
    dev, c = accelerating_table()
    c.feed(b"G1 X300 F30000\nG1 Y300\n", 0.0)
    # a 90 degree corner: v^2 = a_j * deviation * s / (1 - s), s = sin(45 deg), a_j = sqrt(2) a
    s = math.sqrt(0.5)
    v_corner = math.sqrt(math.sqrt(2) * 1000.0 * 0.01 * s / (1 - s))
    blocks = dev._blocks
    assert blocks[0].exit_mm_s == pytest.approx(v_corner) and v_corner < 6.0
    t_corner = blocks[0].t_end_s
    assert dev.position_mm(t_corner).tolist() == pytest.approx([300.0, 0.0, 0.0])
    assert dev.speed_mm_s(t_corner - 1e-3) < 8.0
    # every position lies on the two legs
    for t in np.linspace(0, blocks[1].t_end_s, 200):
        p = dev.position_mm(t)
        assert min(abs(p[1]), abs(p[0] - 300.0)) < 1e-9


def test_grbl_straight_junctions_are_passed_at_full_speed():
    dev, c = accelerating_table()
    c.feed(b"G1 X200 F30000\nG1 X400\nG1 X600\n", 0.0)
    assert not dev.moving(1.7001) and dev.moving(1.6999)  # the same as one 600 mm move


def test_grbl_replans_from_the_instant_a_line_arrives():
    # the second line comes while the first move accelerates: the table does not stop in between
    dev, c = accelerating_table()
    c.feed(b"G1 X200 F30000\n", 0.0)
    c.feed(b"G1 X600\n", 0.1)
    assert status(c, 0.5)[2] == 30000
    assert not dev.moving(1.7001) and dev.moving(1.6999)


def test_grbl_planner_full_delays_ok_and_receive_buffer_overflows():
    dev, c = accelerating_table(planner_blocks=3)
    out = c.feed(b"G1 X10 F30000\nG1 X10 Y10\nG1 X20 Y10\nG1 X20 Y20\n", 0.0)
    assert out == b"ok\r\nok\r\nok\r\n"  # the fourth waits for a free planner slot
    assert dev.moves == ["G1 X10 F30000", "G1 X10 Y10", "G1 X20 Y10"]
    first_done = dev._blocks[0].t_end_s
    assert c.feed(b"", first_done - 1e-6) == b""
    assert c.feed(b"", first_done + 1e-6) == b"ok\r\n"
    assert dev.moves[-1] == "G1 X20 Y20"
    # while a line waits, 127 more bytes fit; the rest is lost as on the real controller
    c.feed(b"G1 X0 Y0\n" * 3, first_done + 2e-6)  # planner full again, 18 bytes wait
    c.feed(b"x" * 200, first_done + 3e-6)
    assert dev.rx_overflows == 200 - (127 - 18)
    assert dev.rx_peak == 127


def test_grbl_settings():
    dev, c = accelerating_table()
    report = c.feed(b"$$\n", 0.0)
    assert report == (b"$10=1\r\n$11=0.010\r\n$13=0\r\n$110=30000.000\r\n$111=30000.000\r\n$112=30000.000\r\n"
                      b"$120=1000.000\r\n$121=1000.000\r\n$122=1000.000\r\nok\r\n")
    assert c.feed(b"$120=250\n", 0.0) == b"ok\r\n" and dev.accel_mm_s2[0] == 250.0


def test_grbl_hold_and_reset():
    dev, c = accelerating_table()
    c.feed(b"G1 X600 F30000\n", 0.0)
    c.feed(b"!", 1.0)
    # stopped where it was (the first report since the reset: with the offset)
    assert c.feed(b"?", 2.0) == b"<Hold:0|MPos:375.000,0.000,0.000|FS:0,0|WCO:0.000,0.000,0.000>\r\n"
    assert c.feed(b"\x18", 2.0) == GRBL_BANNER
    assert status(c, 2.0)[0] == "Idle"


def test_grbl_injectable_clock():
    t = [0.0]
    dev = FakeGrbl(accel_mm_s2=1000.0, max_rate_mm_min=30000.0, clock=lambda: t[0])
    assert dev.now() == 0.0
    t[0] = 12.5
    assert dev.now() == 12.5


# --- SCPI and OpenRIS ----------------------------------------------------------------------------


def test_scpi_parser():
    dev = FakeScpiInstrument(power_dbm=lambda: -65.4321)
    s = dev.new_session()
    assert s.feed(b"*IDN?;*OPC?\n", 0) == b"RIS-Testbed,FakePowerMeter,0,1.0;1\n"
    assert s.feed(b"MEAS:POW?\r\n", 0) == b"-6.54321000E+01\n"
    assert s.feed(b"BOGUS?\n", 0) == b""  # unknown query: no answer, an error queued
    assert s.feed(b"SYST:ERR?\n", 0) == b'-113,"Undefined header"\n'
    assert s.feed(b"SYST:ERR?\n", 0) == b'0,"No error"\n'
    assert s.feed(b"FREQ 1e9\nfetc?\n", 0) == b"-6.54321000E+01\n"
    assert dev.commands == ["FREQ 1e9"]


def test_openris_server_needs_whole_messages():
    from ris_core.drivers.openris import tile_message

    dev = FakeOpenRis()
    s = dev.new_session()
    msg = tile_message(2, [3] + [0] * 255)
    assert s.feed(msg[:500], 0) == b""
    assert s.feed(msg[500:], 0) == b"a"
    assert dev.tiles[2][0] == 3
    bad = b"xx" + msg[2:]
    assert s.feed(bad, 0) == b"" and s.closing  # the real server dies on int('xx')


async def test_openris_server_dies_on_a_tile_it_has_no_pins_for_in_memory():
    from ris_core.drivers.openris import tile_message

    dev = FakeOpenRis(port=13591)
    link = dev.memory_link()
    await link.open()
    await link.write(tile_message(4, [0] * 256))
    with pytest.raises(LinkLost, match="connection closed"):  # closed, no answer
        await link.read_available(2.0)
    await link.close()
    assert dev.crashed and 4 not in dev.tiles
    with pytest.raises(LinkLost, match="Connection refused"):
        await link.open()


@pytest.mark.real_io
async def test_openris_server_dies_on_a_tile_it_has_no_pins_for():
    """tileif.setconf indexes three pin lists: tile 4 raises, the script exits, nobody connects again."""
    from ris_core.drivers.openris import tile_message

    async with FakeOpenRis() as dev:
        reader, writer = await asyncio.open_connection(dev.host, dev.port)
        writer.write(tile_message(4, [0] * 256))
        assert await asyncio.wait_for(reader.read(1), 2.0) == b""  # closed, no answer
        writer.close()
        assert dev.crashed and 4 not in dev.tiles
        with pytest.raises(OSError):
            await asyncio.open_connection(dev.host, dev.port)


@pytest.mark.real_io
async def test_openris_server_serves_one_client_at_a_time():
    from ris_core.drivers.openris import tile_message

    async with FakeOpenRis() as dev:
        r1, w1 = await asyncio.open_connection(dev.host, dev.port)
        r2, w2 = await asyncio.open_connection(dev.host, dev.port)
        w2.write(tile_message(2, [1] * 256))
        with pytest.raises(asyncio.TimeoutError):
            await asyncio.wait_for(r2.read(1), 0.2)  # connected, but not read while the first is served
        w1.write(tile_message(1, [3] * 256))
        assert await asyncio.wait_for(r1.read(1), 2.0) == b"a"
        assert dev.waiting == 1 and 2 not in dev.tiles
        w1.close()
        assert await asyncio.wait_for(r2.read(1), 2.0) == b"a"  # served once the first has gone
        assert dev.tiles[2].tolist() == [1] * 256
        w2.close()
