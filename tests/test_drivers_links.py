"""The drivers' links (ris_core.drivers.links) share one interface and one rule: every failure is a
one-line DeviceError (LinkLost: the transport went away; DeviceTimeout: no answer in time). In
memory the rule is checked against any bytes a device may answer, on the virtual clock."""

from __future__ import annotations

import asyncio
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ris_core.drivers import DeviceTimeout, Link, LinkLost, MemoryLink, SerialLine, TcpStream
from ris_core.drivers.grbl import GrblPositioner
from ris_core.drivers.openris import OpenRis
from ris_core.drivers.opensourceris import OpenSourceRis
from ris_core.drivers.scpi import ScpiPowerSensor
from ris_core.errors import DeviceError
from ris_testbed.fakes.memory import HANG_UP, ScriptedDevice, VirtualClockLoop, in_memory

pytestmark = pytest.mark.virtual_clock


class Echo:
    """A peer that answers every write with the same bytes."""

    def open_memory(self, link):
        self.link = link
        return self

    def feed(self, data):
        self.link.deliver(data)

    def close(self):
        pass


def test_the_three_transports_have_the_link_interface():
    for link in (SerialLine("/dev/null", 115200, "x"), TcpStream("h", 1, "x", 1.0), MemoryLink(Echo(), "x")):
        assert isinstance(link, Link) and not link.is_open


async def test_memory_link_lines_chunks_and_timeouts():
    link = MemoryLink(Echo(), "echo")
    with pytest.raises(LinkLost, match="^echo: not connected$"):
        await link.write(b"x")
    await link.open()
    await link.write(b"one\r\ntwo\npart")
    assert await link.readline(1.0) == b"one" and await link.readline(1.0) == b"two"
    loop = asyncio.get_running_loop()
    start = loop.time()
    with pytest.raises(DeviceTimeout, match=r"^echo: incomplete answer to PING within 2\.5 s: b'part'$"):
        await link.readline(2.5, what="PING")
    assert loop.time() - start == pytest.approx(2.5)  # on the loop's clock, not the wall's
    await link.write(b"abcdef")
    assert await link.read_available(1.0, max_bytes=4) == b"abcd" and await link.read_available(1.0) == b"ef"
    assert await link.read_available(0.5) == b""  # nothing: b"" after the timeout
    await link.write(b"stale\n")
    await link.discard_input()
    with pytest.raises(DeviceTimeout, match="^echo: no answer within 0.1 s$"):
        await link.readline(0.1)
    link.hang_up()
    with pytest.raises(LinkLost, match="^echo: link lost: the other end hung up$"):
        await link.write(b"x")
    await link.close()
    await link.close()  # idempotent
    await link.open()  # and open again
    assert link.is_open
    await link.close()


async def test_the_virtual_clock_follows_real_time_while_a_thread_works():
    loop = asyncio.get_running_loop()
    assert isinstance(loop, VirtualClockLoop)
    start, wall = loop.time(), time.monotonic()
    await asyncio.sleep(3600.0)  # an hour of timers: instant
    # the loop's clock ran ahead of the wall's: the hour was never waited for
    assert loop.time() - start == pytest.approx(3600.0) and time.monotonic() - wall < loop.time() - start
    start, wall = loop.time(), time.monotonic()
    task = asyncio.create_task(asyncio.sleep(0.05))  # a timer that must not outrun the thread
    await asyncio.to_thread(time.sleep, 0.2)
    real_s = time.monotonic() - wall
    # the clock went with the thread (the timer fired while it worked), and never past real time
    assert task.done() and 0.05 <= loop.time() - start <= real_s


@pytest.mark.real_io
async def test_tcp_stream_failures_are_one_line():
    silent_writers = []

    async def serve(reader, writer):
        silent_writers.append(writer)  # never answers; closes when told

    server = await asyncio.start_server(serve, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    link = TcpStream("127.0.0.1", port, "instrument", 1.0)
    await link.open()
    await link.write(b"*IDN?\n")
    with pytest.raises(DeviceTimeout, match=r"^instrument: no answer to '\*IDN\?' within 0\.1 s$"):
        await link.readline(0.1, what="'*IDN?'")
    for w in silent_writers:
        w.write(b"half")
        w.close()
    with pytest.raises(LinkLost, match=r"^instrument: connection closed while waiting for the answer \(got b'half'\)$"):
        await link.readline(1.0)
    await link.close()
    server.close()
    await server.wait_closed()
    with pytest.raises(LinkLost, match="^instrument: cannot connect: "):
        await TcpStream("127.0.0.1", port, "instrument", 1.0).open()


# --- any answer from any device: only a one-line DeviceError comes out ---------------------------------

ANSWER = st.one_of(st.binary(max_size=80), st.none(), st.just(HANG_UP),
                   st.sampled_from([b"#OK\n", b"ok\r\n", b"a", b"1\n", b"<Idle|MPos:0,0,0|WCO:0,0,0>\r\n",
                                    b"#0X" + b"0" * 64 + b"\n", b"-6.5E+01\n", b"\n#READY!\n"]))


class Junk(ScriptedDevice):
    """Answers every write with the next of ``answers`` (bytes, None for silence, or HANG_UP)."""

    def __init__(self, answers):
        super().__init__([])
        self.answers = list(answers)

    def feed(self, data):
        self.written += data
        if self.answers:
            self._answer(self.answers.pop(0))


@settings(max_examples=60, deadline=None)
@given(st.lists(ANSWER, max_size=12))
def test_only_a_one_line_device_error_escapes_for_any_answer(answers):
    common = {"timeout_s": 0.5, "reconnect_attempts": 2, "reconnect_delay_s": 0.1}
    calls = [
        (OpenSourceRis(port="/dev/ttyUSB0", echo_check=True, **common), "apply", [1, 0, 1]),
        (OpenRis(host="192.0.2.1", **common), "apply", [1, 2]),
        (ScpiPowerSensor(host="192.0.2.2", setup=["FREQ 1e9"], **common), "read_dbm", 2),
        (GrblPositioner(port="/dev/ttyACM0", boot_s=0.2, move_timeout_s=2.0, **common), "move_to", (0.01, 0.0, 0.0)),
    ]

    async def go():
        for driver, method, arg in calls:
            in_memory(driver, Junk(answers))
            try:
                await getattr(driver, method)(arg)
            except DeviceError as exc:
                assert "\n" not in str(exc) and str(exc).startswith(driver.where + ": ")
            finally:
                await driver.close()

    with asyncio.Runner(loop_factory=VirtualClockLoop) as runner:
        runner.run(go())
