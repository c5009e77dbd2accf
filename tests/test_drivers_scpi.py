"""SCPI power sensor against the fake instrument (in memory on a virtual clock; a few tests also over
a real loopback socket, where the socket is what is tested), a script of exact exchanges and a
stand-in PyVISA resource manager: wire bytes, set-up, strict parsing, timeouts, garbage and
reconnection."""

from __future__ import annotations

import asyncio
import math
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ris_core.drivers import DeviceTimeout, create_driver
from ris_core.drivers.scpi import ScpiPowerSensor, parse_number
from ris_core.errors import DeviceError
from ris_testbed.fakes import FakeScpiInstrument
from ris_testbed.fakes.memory import HANG_UP, expected_protocol, in_memory

pytestmark = pytest.mark.virtual_clock
TIMEOUT_S = 0.3


@pytest.fixture
async def fake():
    f = FakeScpiInstrument(port=5025, power_dbm=lambda: -63.25)  # in memory: the port only names it
    f.on_socket = False
    yield f
    await f.stop()


@pytest.fixture
async def socket_fake():
    f = FakeScpiInstrument(power_dbm=lambda: -63.25)
    await f.start()
    f.on_socket = True
    yield f
    await f.stop()


def sensor(fake, **kw) -> ScpiPowerSensor:
    kw.setdefault("timeout_s", TIMEOUT_S)
    kw.setdefault("reconnect_attempts", 2)
    kw.setdefault("reconnect_delay_s", 0.01)
    return connect(ScpiPowerSensor(host="127.0.0.1", port=fake.port, **kw), fake)


def connect(driver, fake):
    return driver if fake.on_socket else in_memory(driver, fake)


async def test_exact_bytes_on_the_wire(fake):
    s = sensor(fake)
    assert await s.read_dbm(2) == [-63.25, -63.25]
    assert bytes(fake.rx) == b"*IDN?\nMEAS:POW?\nMEAS:POW?\n"
    assert s.idn == "RIS-Testbed,FakePowerMeter,0,1.0"
    await s.close()


async def test_custom_query_and_setup(fake):
    s = connect(create_driver("power_sensor", {"type": "scpi", "host": "127.0.0.1", "port": fake.port,
                                               "query": "FETC?", "setup": ["UNIT:POW DBM", "SENS:FREQ 23.8e9"],
                                               "identify": False, "timeout_s": TIMEOUT_S}, source="t.yaml"), fake)
    assert await s.read_dbm(1) == [-63.25]
    assert bytes(fake.rx) == b"UNIT:POW DBM\nSENS:FREQ 23.8e9\n*OPC?\nSYST:ERR?\nFETC?\n"
    assert fake.commands == ["UNIT:POW DBM", "SENS:FREQ 23.8e9"]
    await s.close()


async def test_setup_error_in_the_queue_is_reported(fake):
    fake.reject_headers = frozenset({"SENS:FRQ"})
    s = sensor(fake, setup=["SENS:FRQ 23.8e9"], reconnect_attempts=1)
    with pytest.raises(DeviceError, match=r'setup commands left an error: -113,"Undefined header"'):
        await s.read_dbm(1)
    await s.close()


async def test_readings_follow_the_instrument(fake):
    values = iter([-70.0, -69.5, -1.25e-3])
    fake.power_dbm = lambda: next(values)
    s = sensor(fake)
    got = await s.read_dbm(3)
    assert got == pytest.approx([-70.0, -69.5, -1.25e-3], rel=1e-8)
    await s.close()


async def test_silent_instrument_times_out(fake):
    s = sensor(fake)
    await s.read_dbm(1)
    fake.mode = "silent"
    loop = asyncio.get_running_loop()
    start = loop.time()  # the virtual clock: the bound is the driver's, whatever the machine's load
    with pytest.raises(DeviceTimeout) as info:
        await s.read_dbm(1)
    assert str(info.value) == f"scpi at 127.0.0.1:{fake.port}: no answer to 'MEAS:POW?' within 0.3 s"
    assert loop.time() - start < 1.5
    fake.mode = "normal"
    assert await s.read_dbm(1) == [-63.25]
    await s.close()


async def test_garbage_is_quoted(fake):
    s = sensor(fake)
    await s.read_dbm(1)
    fake.mode = "garbage"
    with pytest.raises(DeviceError) as info:
        await s.read_dbm(1)
    assert str(info.value) == (f"scpi at 127.0.0.1:{fake.port}: answer to 'MEAS:POW?' is not a power reading "
                               "(not a number): '-6.5E+01 dBm?'")
    await s.close()


async def test_scpi_nan_is_not_a_reading(fake):
    fake.power_dbm = lambda: 9.91e37
    s = sensor(fake)
    with pytest.raises(DeviceError, match="no valid measurement"):
        await s.read_dbm(1)
    await s.close()


async def test_reconnect_after_drop(fake):
    s = sensor(fake)
    await s.read_dbm(1)
    fake.drop()
    assert await s.read_dbm(2) == [-63.25, -63.25]
    assert s.connects == 2
    fake.mode = "drop"
    assert await s.read_dbm(1) == [-63.25]
    assert s.connects == 3
    await s.close()
    await s.close()


async def test_instrument_gone_for_good(fake):
    s = sensor(fake)
    await s.read_dbm(1)
    await fake.stop()
    with pytest.raises(DeviceError, match=r"cannot connect \(2 attempts\)"):
        await s.read_dbm(1)
    await s.close()


async def test_bad_n(fake):
    s = sensor(fake)
    with pytest.raises(DeviceError, match="1 <= n <= 100000"):
        await s.read_dbm(0)
    with pytest.raises(DeviceError, match="1 <= n <= 100000"):
        await s.read_dbm(10**6)
    assert fake.rx == b""  # refused before connecting
    await s.close()


# --- the same over a real loopback socket (TcpStream is what these test) ----------------------------


@pytest.mark.real_io
async def test_exact_bytes_over_a_socket(socket_fake):
    await test_exact_bytes_on_the_wire(socket_fake)


@pytest.mark.real_io
async def test_silent_instrument_times_out_over_a_socket(socket_fake):
    await test_silent_instrument_times_out(socket_fake)


@pytest.mark.real_io
async def test_reconnect_after_drop_over_a_socket(socket_fake):
    await test_reconnect_after_drop(socket_fake)


@pytest.mark.real_io
async def test_instrument_gone_for_good_over_a_socket(socket_fake):
    await test_instrument_gone_for_good(socket_fake)


# --- exact exchanges (a script of bytes out, bytes in) ----------------------------------------------


def scripted(**kw):
    kw.setdefault("timeout_s", TIMEOUT_S)
    kw.setdefault("reconnect_attempts", 1)
    return lambda: ScpiPowerSensor(host="192.0.2.7", **kw)


async def test_script_connect_setup_and_readings():
    async with expected_protocol(scripted(setup=["FREQ:CENT 23.8GHz"], query="CALC:MARK:Y?"), [
        (b"*IDN?\n", b"Keysight,N9020B,MY1,A.33\r\n"),
        (b"FREQ:CENT 23.8GHz\n", None),  # a command: no answer
        (b"*OPC?\n", b"1\n"),
        (b"SYST:ERR?\n", b'+0,"No error"\n'),
        (b"CALC:MARK:Y?\n", b"-4.725E+01\n"),
        (b"CALC:MARK:Y?\n", b" -47.5\r\n"),
    ]) as s:
        assert await s.read_dbm(2) == [-47.25, -47.5]
        assert s.idn == "Keysight,N9020B,MY1,A.33"


async def test_script_silence_is_a_timeout_on_the_virtual_clock():
    loop = asyncio.get_running_loop()
    start_s, wall_s = loop.time(), time.monotonic()
    async with expected_protocol(scripted(timeout_s=30.0), [
        (b"*IDN?\n", b"X,Y,0,1\n"),
        (b"MEAS:POW?\n", None),  # the instrument never answers
    ]) as s:
        with pytest.raises(DeviceTimeout, match=r"scpi at 192\.0\.2\.7:5025: no answer to 'MEAS:POW\?' within 30 s"):
            await s.read_dbm(1)
    assert loop.time() - start_s == pytest.approx(30.0, abs=0.01)  # the driver waited its 30 s ...
    assert time.monotonic() - wall_s < loop.time() - start_s  # ... on the test's clock, ahead of the wall's


async def test_script_hang_up_mid_answer_is_one_line():
    async with expected_protocol(scripted(), [(b"*IDN?\n", HANG_UP)]) as s:
        with pytest.raises(DeviceError) as info:
            await s.read_dbm(1)
    assert str(info.value) == ("scpi at 192.0.2.7:5025: cannot connect (1 attempt): connection closed while waiting "
                               "for the answer to '*IDN?'")


async def test_script_checks_every_byte_and_the_end():
    with pytest.raises(AssertionError, match=r"pair 1: expected b'FETC\?\\n', the driver wrote b'MEAS:POW\?\\n'"):
        async with expected_protocol(scripted(), [(b"*IDN?\n", b"X,Y,0,1\n"), (b"FETC?\n", b"-1\n")]) as s:
            with pytest.raises(DeviceError):
                await s.read_dbm(1)
    with pytest.raises(AssertionError, match="was not used to the end: pair 2 of 3"):
        async with expected_protocol(scripted(), [(b"*IDN?\n", b"X,Y,0,1\n"), (b"MEAS:POW?\n", b"-1\n"),
                                                  (b"MEAS:POW?\n", b"-2\n")]) as s:
            assert await s.read_dbm(1) == [-1.0]


def test_argument_checks():
    with pytest.raises(ValueError, match="exactly one of host"):
        ScpiPowerSensor()
    with pytest.raises(ValueError, match="exactly one of host"):
        ScpiPowerSensor(host="h", resource="TCPIP0::h::INSTR")
    with pytest.raises(ValueError, match="query: must be one SCPI query"):
        ScpiPowerSensor(host="h", query="MEAS:POW")
    with pytest.raises(ValueError, match="setup: must be a list"):
        ScpiPowerSensor(host="h", setup="*RST")


@pytest.mark.parametrize("text, value", [
    ("-6.54321000E+01", -65.4321), (" -65.2\r", -65.2), ("+3", 3.0), ("-.5", -0.5), ("12.", 12.0),
    ("-1.5e-3", -1.5e-3),
])
def test_parse_number_accepts_scpi_numbers(text, value):
    assert parse_number(text) == pytest.approx(value)


@pytest.mark.parametrize("text", [
    "", "dBm", "-65.2 dBm", "-65,2", "1,2", "nan", "inf", "-INF", "0x10", "--5", "5e", "9.91E37", "-9.9E37",
    '0,"No error"',
])
def test_parse_number_rejects_everything_else(text):
    with pytest.raises(ValueError):
        parse_number(text)


@settings(max_examples=100, deadline=None)
@given(st.floats(min_value=-300, max_value=100, allow_nan=False))
def test_parse_number_round_trips_instrument_formats(x):
    for text in (f"{x:.8E}", repr(x), f"{x:+.3f}"):
        assert math.isclose(parse_number(text), float(text), rel_tol=0, abs_tol=0)


# --- PyVISA path -------------------------------------------------------------------------------


class _Instrument:
    def __init__(self, answers):
        self.answers = answers
        self.sent = []
        self.closed = False

    def write(self, line):
        self.sent.append(line)

    def query(self, line):
        import pyvisa

        self.sent.append(line)
        answer = self.answers.get(line)
        if isinstance(answer, Exception):
            raise answer
        if answer is None:
            raise pyvisa.errors.VisaIOError(pyvisa.constants.StatusCode.error_timeout)
        return answer + "\n"

    def close(self):
        self.closed = True


@pytest.fixture
def visa(monkeypatch):
    import pyvisa

    state = {"opened": [], "libraries": []}

    class RM:
        def __init__(self, library=""):
            state["libraries"].append(library)

        def open_resource(self, name):
            if name != "TCPIP0::10.0.0.9::inst0::INSTR":
                raise pyvisa.errors.VisaIOError(pyvisa.constants.StatusCode.error_resource_not_found)
            inst = _Instrument({"*IDN?": "Keysight,N1913A,0,1", "FETC?": "-4.2E+01"})
            state["opened"].append(inst)
            return inst

        def close(self):
            pass

    monkeypatch.setattr(pyvisa, "ResourceManager", RM)
    return state


async def test_visa_resource(visa):
    s = ScpiPowerSensor(resource="TCPIP0::10.0.0.9::inst0::INSTR", query="FETC?", visa_library="@py",
                        timeout_s=0.5)
    assert await s.read_dbm(2) == [-42.0, -42.0]
    inst = visa["opened"][0]
    assert inst.sent == ["*IDN?", "FETC?", "FETC?"]
    assert inst.timeout == 500 and inst.read_termination == "\n" and inst.write_termination == "\n"
    assert visa["libraries"] == ["@py"] and s.idn == "Keysight,N1913A,0,1"
    await s.close()
    assert inst.closed


async def test_visa_timeout_and_missing_resource(visa):
    s = ScpiPowerSensor(resource="TCPIP0::10.0.0.9::inst0::INSTR", query="READ?", timeout_s=0.5)
    with pytest.raises(DeviceTimeout, match=r"scpi at TCPIP0::10\.0\.0\.9::inst0::INSTR: no answer to 'READ\?'"):
        await s.read_dbm(1)
    await s.close()
    s = ScpiPowerSensor(resource="TCPIP0::10.0.0.8::inst0::INSTR", reconnect_attempts=1, reconnect_delay_s=0)
    with pytest.raises(DeviceError, match="cannot connect .*opening the resource"):
        await s.read_dbm(1)
    await s.close()
