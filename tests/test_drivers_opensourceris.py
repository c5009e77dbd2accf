"""OpenSourceRIS driver against the fake board (which keeps the firmware's rules: dropped
characters, deaf after a restart, no command behind an unanswered one), in memory on a virtual
clock, with twins on a real pty where the serial port is what is tested: wire bytes, bit order,
read-back, the echo check, timeouts, garbage, restarts and reconnection."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from structlog.testing import capture_logs

from ris_core.drivers import DeviceTimeout, create_driver, read_back
from ris_core.drivers.opensourceris import OpenSourceRis, parse_pattern_hex, pattern_hex
from ris_core.errors import ConfigError, DeviceError
from ris_core.model.layout import hexagonal_layout
from ris_testbed.fakes import FakeOpenSourceRis
from ris_testbed.fakes.memory import expected_protocol, in_memory
from ris_testbed.fakes.opensourceris import BANNER

pytestmark = pytest.mark.virtual_clock
TIMEOUT_S = 0.3
DEAF_S = 0.05  # the real board: about 0.5 s


@pytest.fixture
async def fake():
    f = FakeOpenSourceRis(reset_deaf_s=DEAF_S)
    f.path = "/dev/ttyUSB-fake-opensourceris"  # in memory: the path only names it
    f.on_pty = False
    yield f
    await f.stop()


@pytest.fixture
async def pty_fake():
    f = FakeOpenSourceRis(reset_deaf_s=DEAF_S)
    await f.start()
    f.on_pty = True
    yield f
    await f.stop()


def driver(fake, **kw) -> OpenSourceRis:
    kw.setdefault("timeout_s", TIMEOUT_S)
    kw.setdefault("reconnect_attempts", 2)
    kw.setdefault("reconnect_delay_s", 0.01)
    d = OpenSourceRis(port=fake.path, **kw)
    return d if fake.on_pty else in_memory(d, fake)


def test_pattern_hex_bit_order():
    bits = np.zeros(256, dtype=int)
    bits[0] = 1  # most significant bit of the first digit
    assert pattern_hex(bits) == "8" + "0" * 63
    bits[:] = 0
    bits[255] = 1
    assert pattern_hex(bits) == "0" * 63 + "1"
    bits[:] = 0
    bits[[4, 5, 6, 7]] = 1
    assert pattern_hex(bits) == "0F" + "0" * 62


@settings(max_examples=50, deadline=None)
@given(st.lists(st.integers(0, 1), min_size=256, max_size=256))
def test_pattern_hex_round_trip(bits):
    digits = pattern_hex(bits)
    assert len(digits) == 64 and digits == digits.upper()
    assert parse_pattern_hex(digits).tolist() == bits
    assert int(digits, 16) == int("".join(map(str, bits)), 2)


async def test_exact_bytes_on_the_wire(fake):
    d = driver(fake)
    states = [0] * 256
    states[0] = states[255] = 1
    await d.apply(states)
    # connect checks the board with ?Pattern, then one pattern command
    assert bytes(fake.rx) == b"?Pattern\n!0X8" + b"0" * 62 + b"1\n"
    assert fake.pattern[0] == 1 and fake.pattern[255] == 1 and fake.pattern.sum() == 2
    await d.close()


async def test_paper_layout_through_the_grid_map(fake):
    layout = hexagonal_layout()
    d = in_memory(create_driver("ris", {"type": "opensourceris", "port": fake.path, "timeout_s": TIMEOUT_S,
                                        "bit_map": {"rows": 16, "cols": 16}}, source="t.yaml",
                                context={"layout": layout}), fake)
    states = [0] * 127
    states[0] = 1  # element 1, the centre: row 7, column 7 -> board bit 119 -> hex digit 29, value 1
    await d.apply(states)
    assert fake.commands[-1] == b"!0X" + b"0" * 29 + b"1" + b"0" * 34
    assert np.flatnonzero(fake.pattern).tolist() == [119]
    rng = np.random.default_rng(3)
    states = rng.integers(0, 2, 127).tolist()
    await d.apply(states)
    assert int(fake.pattern.sum()) == sum(states)
    assert await read_back(d) == states
    await d.close()


async def test_state_values_invert_the_bits(fake):
    d = driver(fake, state_values=[1, 0])
    await d.apply([0, 1, 0])
    assert fake.pattern[:3].tolist() == [1, 0, 1]
    assert fake.pattern[3:].sum() == 0  # cells beyond the elements stay 0
    assert await d.read_back() == [0, 1, 0]
    await d.close()


async def test_states_outside_the_alphabet_are_refused_before_sending(fake):
    d = driver(fake)
    with pytest.raises(DeviceError, match=r"state 2 of element index 1 is outside the alphabet 0\.\.1"):
        await d.apply([0, 2, 1])
    with pytest.raises(DeviceError, match="do not fit on a board of 256"):
        await d.apply([0] * 300)
    assert fake.rx == b""
    await d.close()


async def test_echo_check_catches_a_pattern_corrupted_on_the_serial_line(fake):
    """``?Pattern`` echoes the hex string the firmware last accepted; it never reads the shift
    registers, so a stuck element cannot show. What the check does catch: a command corrupted on
    the line into another valid pattern, which the board accepted and now echoes."""
    d = driver(fake, echo_check=True)
    await d.apply([1, 1, 1])
    assert fake.commands[-1] == b"?PATTERN"
    original = fake.execute

    def corrupting_line(line, *, command, now=None):
        if command and line.startswith(b"0X"):
            line = line[:2] + b"C" + line[3:]  # a bit flipped on the wire: 4 -> C, element 0 set
        return original(line, command=command, now=now)

    fake.execute = corrupting_line
    with pytest.raises(DeviceError, match=r"the board answered #OK but \?Pattern reports another pattern, 1 bits "
                                          r"from the one sent \(the command changed on its way, e\.g\. on the "
                                          r"serial line\)$"):
        await d.apply([0, 1, 0])
    await d.close()


async def test_echo_check_says_the_board_did_not_apply_a_pattern_it_acknowledged(fake):
    """A board that answers #OK and still echoes its previous pattern did not take the command:
    nothing was corrupted on the line (main.c copies the new string before answering #OK)."""
    d = driver(fake, echo_check=True)
    await d.apply([1, 1, 1])
    original = fake.execute

    def acknowledging_only(line, *, command, now=None):
        if command and line.startswith(b"0X"):
            fake.commands.append(b"!" + line[:-1])
            return b"#OK\n"  # acknowledged, pattern kept
        return original(line, command=command, now=now)

    fake.execute = acknowledging_only
    with pytest.raises(DeviceError, match=r"the board answered #OK but \?Pattern still reports its previous "
                                          r"pattern \(2 bits from the one sent\): it did not apply it$") as info:
        await d.apply([0, 1, 0])
    assert "serial line" not in str(info.value)
    assert d.last_board[:3].tolist() == [1, 1, 1]  # what the board reports, not what was sent
    await d.close()


def test_verify_is_the_old_name_of_echo_check():
    d = create_driver("ris", {"type": "opensourceris", "port": "/dev/null", "verify": True}, source="t.yaml")
    assert d.echo_check is True and d.verify is True
    d = create_driver("ris", {"type": "opensourceris", "port": "/dev/null", "echo_check": True}, source="t.yaml")
    assert d.echo_check is True
    assert create_driver("ris", {"type": "opensourceris", "port": "x"}, source="t.yaml").echo_check is False
    with pytest.raises(ConfigError, match=r"t\.yaml: drivers\.ris\.verify: is the old name of echo_check"):
        create_driver("ris", {"type": "opensourceris", "port": "x", "verify": True, "echo_check": False},
                      source="t.yaml")
    with pytest.raises(ConfigError, match=r"drivers\.ris\.echo_check: must be true or false"):
        create_driver("ris", {"type": "opensourceris", "port": "x", "echo_check": "yes"}, source="t.yaml")


def restart_events(logs):
    return [e for e in logs if e["event"] == "opensourceris_restarted"]


async def wait_for_banner(fake):
    await asyncio.sleep(DEAF_S + 0.1)  # the banner is now waiting in the driver's input


async def test_restart_before_read_back_reapplies_the_last_state(fake):
    d = driver(fake)
    await d.apply([1, 0, 1])
    fake.restart()  # brown-out: pattern all zeros, banner unasked
    await wait_for_banner(fake)
    with capture_logs() as logs:
        assert await d.read_back() == [1, 0, 1]
    assert fake.pattern[:3].tolist() == [1, 0, 1]  # shown again
    assert d.restarts == 1
    events = restart_events(logs)
    assert len(events) == 1 and events[0]["during"] == "read_back" and events[0]["reapplied"] is True
    assert await d.read_back() == [1, 0, 1] and d.restarts == 1  # and in step afterwards
    await d.close()


async def test_command_lost_while_the_board_restarts_is_repeated(fake):
    d = driver(fake)
    await d.apply([0, 1])
    fake.reset_deaf_s = 0.15  # the ?Pattern surely arrives while it is deaf (and < timeout_s, as 0.5 < 1 s)
    fake.restart()
    with capture_logs() as logs:
        assert await d.read_back() == [0, 1]  # ?Pattern went to a deaf board; banner; recover; repeat
    assert d.restarts == 1 and len(restart_events(logs)) == 1
    pattern = b"!0X4" + b"0" * 63
    # connect's ?Pattern, the apply, the re-apply, the repeated ?Pattern (the lost one never arrived)
    assert fake.commands == [b"?PATTERN", pattern, pattern, b"?PATTERN"]
    await d.close()


async def test_unasked_restart_banner_is_handled(fake):
    d = driver(fake)
    await d.apply([1])
    fake.send(BANNER)  # the board browned out and restarted just before our command
    with capture_logs() as logs:
        await d.apply([1, 1])
    assert fake.pattern[:2].tolist() == [1, 1]
    events = restart_events(logs)
    assert len(events) == 1 and events[0]["during"] == "apply" and events[0]["reapplied"] is False
    await d.apply([0, 1])  # and the answers stay in step afterwards
    assert fake.pattern[:2].tolist() == [0, 1] and d.restarts == 1
    await d.close()


async def test_restart_during_the_echo_check(fake):
    d = driver(fake, echo_check=True)
    original = fake.execute
    fired = []

    def restart_after_ok(line, *, command, now=None):
        out = original(line, command=command, now=now)
        if command and line.startswith(b"0X") and not fired:
            fired.append(True)
            fake.send(out)  # #OK goes out, then the board restarts before the ?Pattern arrives
            fake.restart()
            return b""
        return out

    await d.open()
    fake.execute = restart_after_ok
    with capture_logs() as logs:
        await d.apply([1, 1, 0, 1])  # the echo check's ?Pattern is lost; recover re-applies; echo matches
    assert fake.pattern[:4].tolist() == [1, 1, 0, 1]
    events = restart_events(logs)
    assert len(events) == 1 and events[0]["during"] == "echo_check" and events[0]["reapplied"] is True
    await d.close()


async def test_late_power_up_banner_at_connect_with_one_attempt(fake):
    d = driver(fake, reconnect_attempts=1)
    await d.apply([1])
    await d.close()
    fake.reset_deaf_s = 0.15  # the port is surely open (and its input flushed) before the banner
    fake.restart()  # the board powers up just as the daemon opens the port
    d = driver(fake, reconnect_attempts=1)
    with capture_logs() as logs:
        await d.open()
    assert d.connects == 1 and d.restarts == 1
    events = restart_events(logs)
    assert len(events) == 1 and events[0]["during"] == "connect" and events[0]["reapplied"] is False
    await d.apply([0, 1])
    assert fake.pattern[:2].tolist() == [0, 1]
    await d.close()


async def test_restart_seen_at_reconnect_restores_the_last_state(fake):
    d = driver(fake)
    await d.apply([1, 1, 1])
    fake.drop()
    fake.reset_deaf_s = 0.15
    fake.restart()
    await d.apply([0, 0, 1])  # reconnect: restart seen at connect, old state re-applied, then the new one
    assert fake.pattern[:3].tolist() == [0, 0, 1] and d.restarts == 1
    await d.close()


async def test_silent_board_times_out_without_blocking_the_loop(fake):
    d = driver(fake)
    await d.apply([1])
    fake.mode = "silent"
    ticks = 0

    async def ticker():
        nonlocal ticks
        while True:
            await asyncio.sleep(0.01)
            ticks += 1

    t = asyncio.create_task(ticker())
    loop = asyncio.get_running_loop()
    start = loop.time()  # the driver's clock: virtual in memory, monotonic on the pty
    with pytest.raises(DeviceTimeout) as info:
        await d.apply([0])
    elapsed = loop.time() - start
    t.cancel()
    assert str(info.value) == f"opensourceris on {fake.path}: no answer to !0X.. within 0.3 s"
    assert 0.25 < elapsed < 1.5
    assert ticks >= 10  # the event loop kept running while the driver waited
    fake.mode = "normal"
    await d.apply([0, 1])  # the next call reconnects and works
    assert fake.pattern[:2].tolist() == [0, 1]
    await d.close()


async def test_garbage_answer_is_a_device_error_naming_port_and_text(fake):
    d = driver(fake)
    await d.apply([1])
    fake.mode = "garbage"
    with pytest.raises(DeviceError) as info:
        await d.apply([0])
    msg = str(info.value)
    assert msg.startswith(f"opensourceris on {fake.path}: unexpected answer to !0X..: ")
    assert "garbage" in msg
    fake.mode = "normal"
    await d.apply([0])
    await d.close()


async def test_garbage_on_connect_exhausts_the_attempts(fake):
    fake.mode = "garbage"
    d = driver(fake)
    with pytest.raises(DeviceError, match=r"cannot connect \(2 attempts\): unexpected answer to \?Pattern"):
        await d.apply([1])
    await d.close()


async def test_reconnects_after_the_board_went_away_between_calls(fake):
    d = driver(fake)
    await d.apply([1, 0])
    fake.drop()  # unplugged and plugged in again: a new pty behind the same path
    await d.apply([0, 1])
    assert fake.pattern[:2].tolist() == [0, 1]
    assert d.connects == 2 and fake.drops == 1
    await d.close()


async def test_reconnects_when_the_link_drops_mid_command(fake):
    d = driver(fake)
    await d.apply([1])
    fake.mode = "drop"  # the next command kills the link instead of being answered
    await d.apply([0, 1, 1])
    assert fake.pattern[:3].tolist() == [0, 1, 1]
    assert d.connects == 2 and fake.drops == 1
    await d.close()


async def test_board_gone_for_good_gives_a_bounded_device_error(fake):
    d = driver(fake)
    await d.apply([1])
    await fake.stop()
    loop = asyncio.get_running_loop()
    start = loop.time()  # the virtual clock: the bound is the driver's, whatever the machine's load
    with pytest.raises(DeviceError, match=rf"opensourceris on {fake.path}: cannot connect \(2 attempts\)"):
        await d.apply([0])
    assert loop.time() - start < 2.0
    await d.close()


async def test_reset_and_reset_on_connect(fake):
    d = driver(fake, reset_on_connect=True)
    await d.apply([1])
    assert fake.commands[0] == b"!RESET" and fake.resets == 1
    await d.reset()
    assert fake.resets == 2 and fake.pattern.sum() == 0
    await d.close()


async def test_cancelled_apply_leaves_the_driver_usable(fake):
    d = driver(fake)
    await d.apply([1])
    fake.mode = "silent"
    task = asyncio.create_task(d.apply([0]))
    await asyncio.sleep(0.05)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    fake.mode = "normal"
    await d.apply([0, 1])
    assert fake.pattern[:2].tolist() == [0, 1]
    await d.close()


async def test_close_is_idempotent_and_final(fake):
    unused = driver(fake)
    await unused.close()  # never connected
    await unused.close()
    d = driver(fake)
    await d.apply([1])
    await d.close()
    await d.close()
    with pytest.raises(DeviceError, match="driver is closed"):
        await d.apply([1])


async def test_open_connects_eagerly(fake):
    d = driver(fake)
    await d.open()
    assert fake.commands == [b"?PATTERN"] and d.connects == 1
    await d.close()
    missing = OpenSourceRis(port=fake.path + ".missing", timeout_s=TIMEOUT_S, reconnect_attempts=1)
    with pytest.raises(DeviceError, match=r"cannot connect \(1 attempt\): cannot open"):
        await missing.open()


# --- the same on a real pty (SerialLine, pyserial in a worker thread, is what these test) -----------


@pytest.mark.real_io
async def test_exact_bytes_on_a_pty(pty_fake):
    await test_exact_bytes_on_the_wire(pty_fake)


@pytest.mark.real_io
async def test_silent_board_on_a_pty_times_out_without_blocking_the_loop(pty_fake):
    await test_silent_board_times_out_without_blocking_the_loop(pty_fake)


@pytest.mark.real_io
async def test_reconnects_after_the_pty_went_away_between_calls(pty_fake):
    await test_reconnects_after_the_board_went_away_between_calls(pty_fake)


@pytest.mark.real_io
async def test_restart_on_a_pty_before_read_back_reapplies_the_last_state(pty_fake):
    await test_restart_before_read_back_reapplies_the_last_state(pty_fake)


@pytest.mark.real_io
async def test_cancelled_apply_on_a_pty_leaves_the_driver_usable(pty_fake):
    await test_cancelled_apply_leaves_the_driver_usable(pty_fake)


@pytest.mark.real_io
async def test_open_connects_eagerly_on_a_pty(pty_fake):
    await test_open_connects_eagerly(pty_fake)


# --- exact exchanges ----------------------------------------------------------------------------------


async def test_script_restart_banner_instead_of_an_answer():
    # An unasked restart: the banner arrives where #OK was expected; the driver reads through
    # #READY!, waits for the line to go quiet and repeats its command (apply: no re-apply).
    ones = b"!0XC" + b"0" * 63 + b"\n"
    banner = b"\nOpen Source RIS\nFirmware version: 1.0\nSerial no.: 7\nRow count: 16\nColumn count: 16\n\n#READY!\n"
    factory = lambda: OpenSourceRis(port="/dev/ttyUSB7", timeout_s=1.0, reconnect_attempts=1)  # noqa: E731
    async with expected_protocol(factory, [
        (b"?Pattern\n", b"#0X" + b"0" * 64 + b"\n"),
        (ones, banner),
        (ones, b"#OK\n"),
    ]) as d:
        loop = asyncio.get_running_loop()
        start_s = loop.time()
        await d.apply([1, 1])
        assert d.restarts == 1
        assert loop.time() - start_s == pytest.approx(0.2, abs=1e-6)  # just the quiet wait, on the test's clock
