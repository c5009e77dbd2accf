"""OpenRIS driver against the fake Pi socket server (in memory on a virtual clock; over a real
loopback socket where the socket is what is tested: one client at a time, and twins of the wire,
timeout and reconnection tests): the 1025-byte message, the element orientation (authors' MATLAB
mapping and the wire order), tiles the server knows, acknowledgements, timeouts, garbage and
reconnection."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from structlog.testing import capture_logs

from ris_core.drivers import DeviceTimeout, create_driver
from ris_core.drivers.openris import MESSAGE_BYTES, OpenRis, parse_tile_message, tile_message
from ris_core.errors import ConfigError, DeviceError
from ris_core.model.layout import hexagonal_layout
from ris_testbed.fakes import FakeOpenRis
from ris_testbed.fakes.memory import expected_protocol, in_memory

pytestmark = pytest.mark.virtual_clock
TIMEOUT_S = 0.3


@pytest.fixture
async def fake():
    f = FakeOpenRis(port=13591)  # in memory: the port only names it
    f.on_socket = False
    yield f
    await f.stop()


@pytest.fixture
async def socket_fake():
    f = FakeOpenRis()
    await f.start()
    f.on_socket = True
    yield f
    await f.stop()


def connect(d, fake):
    return d if fake.on_socket else in_memory(d, fake)


def driver(fake, **kw) -> OpenRis:
    kw.setdefault("timeout_s", TIMEOUT_S)
    kw.setdefault("reconnect_attempts", 2)
    kw.setdefault("reconnect_delay_s", 0.01)
    return connect(OpenRis(host="127.0.0.1", port=fake.port, **kw), fake)


def message_with_bits(tile: int, ones: list[tuple[int, int]]) -> bytes:
    """A 1025-byte message whose 16 x 32 bit matrix is 0 except at ``ones``: (MATLAB row,
    MATLAB column), both counted from 1 as in the authors' code."""
    m = [["0"] * 32 for _ in range(16)]
    for row, col in ones:
        m[row - 1][col - 1] = "1"
    return f"{tile:02d}".encode() + ";".join(" ".join(r) for r in m).encode()


def expected_message(tile: int, codes_row0: list[int]) -> bytes:
    """Written out by hand from the format of set_config.m: mat2str of the 16 x 32 bit matrix."""
    row0 = []
    for code in codes_row0 + [0] * (16 - len(codes_row0)):
        row0 += [str(code >> 1), str(code & 1)]  # int2bit: most significant bit first
    rows = [" ".join(row0)] + [" ".join(["0"] * 32)] * 15
    return f"{tile:02d}".encode() + ";".join(rows).encode()


async def test_exact_bytes_on_the_wire(fake):
    d = driver(fake, bit_map="openris_wire")  # the wire order: element k on row k // 16, pair k % 16
    await d.apply([1, 2, 3, 0, 2])
    want = expected_message(1, [1, 2, 3, 0, 2])
    assert len(want) == MESSAGE_BYTES == 1025
    assert bytes(fake.rx) == want
    assert want.startswith(b"010 1 1 0 1 1 0 0 1 0 0 0")
    assert fake.tiles[1][:6].tolist() == [1, 2, 3, 0, 2, 0]
    await d.close()


# The authors send element matrix ``conf`` (16 x 16, values 1..4) as
# ``set_config(mapbits_singletile(fliplr(conf)), 1, sock)`` (sendset.m). Each case below is worked
# by hand through mapbits_singletile.m, MATLAB indices from 1:
#   fliplr:  confmat(r, c) = conf(r, 17 - c)
#   g:       value 1 -> 1, 2 -> 3, 3 -> 2, 4 -> 4;  bt1 = g.'  so bt1(d, r) = g(r, d)
#   bits:    conf_t1(d, 2r-1:2r) = int2bit(bt1(d, r) - 1, 2).'  (high bit first)
#   rot90(rot90(.)) on 16 x 32:  (a, b) -> (17 - a, 33 - b)
# The driver's alphabet index s is the authors' value s + 1 (state_codes default: code = s).
MATLAB_SINGLE_ELEMENTS = [
    # conf(1,1) = 2: confmat(1,16) = 2 -> g = 3 -> bt1(16,1) = 3 -> conf_t1(16,1:2) = [1 0]
    #   -> (16,1) -> (1,32) = 1 and (16,2) -> (1,31) = 0
    (0, 1, [(1, 32)]),
    # conf(1,2) = 3: confmat(1,15) = 3 -> g = 2 -> bt1(15,1) = 2 -> conf_t1(15,1:2) = [0 1]
    #   -> (15,1) -> (2,32) = 0 and (15,2) -> (2,31) = 1
    (1, 2, [(2, 31)]),
    # conf(3,1) = 4: confmat(3,16) = 4 -> g = 4 -> bt1(16,3) = 4 -> conf_t1(16,5:6) = [1 1]
    #   -> (16,5) -> (1,28) and (16,6) -> (1,27)
    (32, 3, [(1, 27), (1, 28)]),
    # conf(16,16) = 2: confmat(16,1) = 2 -> g = 3 -> bt1(1,16) = 3 -> conf_t1(1,31:32) = [1 0]
    #   -> (1,31) -> (16,2) = 1 and (1,32) -> (16,1) = 0
    (255, 1, [(16, 2)]),
    # conf(2,5) = 2: confmat(2,12) = 2 -> g = 3 -> bt1(12,2) = 3 -> conf_t1(12,3:4) = [1 0]
    #   -> (12,3) -> (5,30) = 1 and (12,4) -> (5,29) = 0
    (16 + 4, 1, [(5, 30)]),
]


@pytest.mark.parametrize("element, state, ones", MATLAB_SINGLE_ELEMENTS)
async def test_single_elements_in_the_authors_matlab_orientation(fake, element, state, ones):
    d = driver(fake)  # the default bit_map is the authors' orientation
    states = [0] * 256
    states[element] = state
    await d.apply(states)
    assert bytes(fake.rx) == message_with_bits(1, ones)
    await d.close()


# The wire order (bit_map openris_wire, the same as identity): element k = (r, c) = divmod(k, 16)
# on MATLAB row r + 1, columns 2c + 1 and 2c + 2, the code's high bit first.
WIRE_SINGLE_ELEMENTS = [
    (0, 1, [(1, 2)]),             # code 1 = [0 1] on row 1, columns 1:2
    (1, 2, [(1, 3)]),             # code 2 = [1 0] on row 1, columns 3:4
    (32, 3, [(3, 1), (3, 2)]),    # (2, 0): row 3, columns 1:2
    (255, 1, [(16, 32)]),         # (15, 15): row 16, columns 31:32
    (16 + 4, 1, [(2, 10)]),       # (1, 4): row 2, columns 9:10
]


@pytest.mark.parametrize("element, state, ones", WIRE_SINGLE_ELEMENTS)
async def test_single_elements_in_the_wire_orientation(fake, element, state, ones):
    d = driver(fake, bit_map="openris_wire")
    states = [0] * 256
    states[element] = state
    await d.apply(states)
    assert bytes(fake.rx) == message_with_bits(1, ones)
    await d.close()


async def test_identity_is_the_wire_orientation(fake):
    d = driver(fake, bit_map="identity")
    await d.apply([0, 1])
    assert bytes(fake.rx) == message_with_bits(1, [(1, 4)])
    await d.close()


async def test_grid_form_defaults_to_the_authors_orientation(fake):
    # The paper's hexagon on a 16 x 16 grid puts its centre element on grid row 7, column 7 (see
    # docs/drivers.md). As the authors' conf(8, 8) it lands on wire row j = 7, pair 15 - 7 = 8:
    # MATLAB row 8, columns 17:18; code 1 = [0 1] -> column 18. With order row_major: pair 7,
    # columns 15:16 -> column 16.
    layout = hexagonal_layout()
    states = [1] + [0] * 126
    for order, column in ((None, 18), ("row_major", 16)):
        spec = {"rows": 16, "cols": 16} | ({"order": order} if order else {})
        d = connect(OpenRis(host="127.0.0.1", port=fake.port, timeout_s=TIMEOUT_S, bit_map=spec, layout=layout), fake)
        fake.rx.clear()
        await d.apply(states)
        assert bytes(fake.rx) == message_with_bits(1, [(8, column)])
        await d.close()


async def test_mapping_is_logged_once_at_start(fake):
    d = driver(fake)
    with capture_logs() as logs:
        await d.apply([1])
        fake.drop()
        await d.apply([2])  # a reconnection does not repeat it
    mapping = [e for e in logs if e["event"] == "openris_mapping"]
    assert len(mapping) == 1
    assert mapping[0]["bit_map"].startswith("openris_matlab (authors' MATLAB mapbits_singletile(fliplr(conf))")
    assert mapping[0]["tiles"] == [1] and mapping[0]["state_codes"] == [0, 1, 2, 3]
    await d.close()


async def test_state_codes_for_one_polarisation(fake):
    # Each cell's two bits are its two polarisations (which is which is not published).
    # [0, 2] switches the first bit of the pair only, [0, 1] the second only, [0, 3] both.
    for codes, ones in (([0, 2], [(1, 1)]), ([0, 1], [(1, 2)]), ([0, 3], [(1, 1), (1, 2)])):
        d = driver(fake, bit_map="openris_wire", state_codes=codes)
        fake.rx.clear()
        await d.apply([1])
        assert bytes(fake.rx) == message_with_bits(1, ones)
        await d.close()


async def test_several_tiles_and_state_codes(fake):
    d = driver(fake, tiles=[2, 3], state_codes=[0, 3], bit_map="openris_wire")
    states = [0] * 512
    states[0] = 1      # tile 2, cell 0
    states[256] = 1    # tile 3, cell 0
    states[511] = 1    # tile 3, cell 255
    await d.apply(states)
    assert [m[:2] for m in fake.messages] == [b"02", b"03"]
    assert np.flatnonzero(fake.tiles[2]).tolist() == [0] and fake.tiles[2][0] == 3
    assert np.flatnonzero(fake.tiles[3]).tolist() == [0, 255]
    assert fake.messages[1].endswith(b"1 1")  # the last cell is the last two bits
    await d.close()


async def test_four_state_alphabet_through_a_permuted_code_table(fake):
    # a 2-bit board whose codes are not in phase order (here Gray: 0, 90, 180, 270 deg -> 00 01 11 10):
    # alphabet index k goes out as state_codes[k], bits most significant first (elements in wire order)
    d = driver(fake, state_codes=[0, 1, 3, 2], bit_map="openris_wire")
    await d.apply([0, 1, 2, 3, 3, 2])
    assert fake.tiles[1][:7].tolist() == [0, 1, 3, 2, 2, 3, 0]
    assert bytes(fake.rx) == expected_message(1, [0, 1, 3, 2, 2, 3])
    with pytest.raises(DeviceError, match="state"):  # an index beyond the four-entry table
        await d.apply([4])
    await d.close()


async def test_created_from_yaml(fake):
    d = connect(create_driver("ris", {"type": "openris", "host": "127.0.0.1", "port": fake.port, "tile": 3,
                                      "timeout_s": TIMEOUT_S, "bit_map": "openris_wire"}, source="t.yaml"), fake)
    await d.apply([1])
    assert fake.tiles[3][0] == 1
    assert await d.read_back() is None  # the server cannot report the tiles
    await d.close()


async def test_rejected_configuration(fake):
    d = driver(fake)
    await d.apply([1])
    original = fake.execute

    def short(msg, session):
        return original(msg[:600].ljust(MESSAGE_BYTES, b" "), session)  # fewer than 512 bits arrive

    fake.execute = short
    with pytest.raises(DeviceError, match=r"openris at 127\.0\.0\.1:\d+: tile 1 rejected the configuration \(answer 'b'\)"):
        await d.apply([0])
    fake.execute = original
    await d.apply([2])  # reconnects (the server closed the connection after 'b')
    assert fake.tiles[1][15] == 2 and d.connects == 2  # element (0, 0): wire pair 15
    await d.close()


def test_tiles_the_server_does_not_know_are_one_config_error():
    # tileif.py has pins for tiles 1..3; tile 4 would crash the Pi's server (see the fake's test).
    for spec, key in (({"tile": 4}, "tile"), ({"tiles": [1, 5]}, "tiles[1]"), ({"tile": 0}, "tile")):
        with pytest.raises(ConfigError) as info:
            create_driver("ris", {"type": "openris", "host": "h"} | spec, source="lab.yaml")
        msg = str(info.value)
        assert msg.startswith(f"lab.yaml: drivers.ris.{key}: tile ") and "\n" not in msg
        assert "is not one the server knows (1, 2, 3; set known_tiles" in msg
    d = create_driver("ris", {"type": "openris", "host": "h", "tiles": [1, 4], "known_tiles": [1, 2, 3, 4]},
                      source="lab.yaml")
    assert d.tiles == [1, 4]
    with pytest.raises(ConfigError, match=r"drivers\.ris\.known_tiles\[0\]: must be <= 99"):
        create_driver("ris", {"type": "openris", "host": "h", "known_tiles": [100]}, source="lab.yaml")


@pytest.mark.real_io
async def test_a_second_client_waits_and_its_message_runs_late(socket_fake):
    fake = socket_fake  # listen(1) and one accept at a time: the socket is what is tested
    first = driver(fake)
    await first.apply([1])
    second = driver(fake, reconnect_attempts=1)
    with pytest.raises(DeviceTimeout) as info:
        await second.apply([2])
    assert "no acknowledgement for tile 1 within 0.3 s" in str(info.value)
    assert "another client may hold the board" in str(info.value)
    assert len(fake.messages) == 1  # the second client's message is queued, unread
    await first.close()  # the server now reads the queued message and executes it, late
    for _ in range(100):
        if len(fake.messages) == 2:
            break
        await asyncio.sleep(0.01)
    assert len(fake.messages) == 2
    assert fake.tiles[1][15] == 2  # element (0, 0) in the authors' orientation: wire pair 15
    await second.close()


async def test_silent_server_times_out(fake):
    d = driver(fake)
    fake.mode = "silent"
    loop = asyncio.get_running_loop()
    start = loop.time()  # the virtual clock: the bound is the driver's, whatever the machine's load
    with pytest.raises(DeviceTimeout, match="no acknowledgement for tile 1 within 0.3 s"):
        await d.apply([1])
    assert loop.time() - start < 1.5
    fake.mode = "normal"
    await d.apply([1])
    await d.close()


async def test_garbage_acknowledgement(fake):
    d = driver(fake)
    fake.mode = "garbage"
    with pytest.raises(DeviceError, match=r"unexpected acknowledgement for tile 1: b'\?'"):
        await d.apply([1])
    await d.close()


async def test_reconnect_after_the_server_dropped_the_link(fake):
    d = driver(fake, bit_map="openris_wire")
    await d.apply([1])
    fake.drop()
    await d.apply([3])
    assert fake.tiles[1][0] == 3 and d.connects == 2 and fake.connections == 2
    fake.mode = "drop"
    await d.apply([2])
    assert fake.tiles[1][0] == 2 and d.connects == 3
    await d.close()


async def test_server_gone_for_good(fake):
    d = driver(fake)
    await d.apply([1])
    await fake.stop()
    with pytest.raises(DeviceError, match=r"cannot connect \(2 attempts\): cannot connect"):
        await d.apply([1])
    await d.close()
    await d.close()


@pytest.mark.real_io
async def test_exact_bytes_over_a_socket(socket_fake):
    await test_exact_bytes_on_the_wire(socket_fake)


@pytest.mark.real_io
async def test_silent_server_times_out_over_a_socket(socket_fake):
    await test_silent_server_times_out(socket_fake)


@pytest.mark.real_io
async def test_reconnect_after_the_server_dropped_the_link_over_a_socket(socket_fake):
    await test_reconnect_after_the_server_dropped_the_link(socket_fake)


@pytest.mark.real_io
async def test_server_gone_for_good_over_a_socket(socket_fake):
    await test_server_gone_for_good(socket_fake)


async def test_script_two_tiles_exact_messages_and_a_silent_pi():
    a = tile_message(1, [1] + [0] * 255)
    b = tile_message(2, [0] * 255 + [3])
    factory = lambda: OpenRis(host="192.0.2.9", tiles=[1, 2], bit_map="openris_wire", timeout_s=5.0,  # noqa: E731
                              reconnect_attempts=1)
    async with expected_protocol(factory, [(a, b"a"), (b, b"a"), (a, None)]) as d:
        await d.apply([1] + [0] * 510 + [3])
        start_s = asyncio.get_running_loop().time()
        with pytest.raises(DeviceTimeout, match=r"openris at 192\.0\.2\.9:13591: no acknowledgement for tile 1 "
                                                r"within 5 s"):
            await d.apply([1] + [0] * 511)
        assert asyncio.get_running_loop().time() - start_s == pytest.approx(5.0, abs=0.01)


def test_argument_checks():
    with pytest.raises(ValueError, match="tiles: entries must be distinct"):
        OpenRis(host="h", tiles=[1, 1])
    with pytest.raises(ValueError, match=r"state_codes\[1\]: must be <= 3, got 4"):
        OpenRis(host="h", state_codes=[0, 4])


@settings(max_examples=30, deadline=None)
@given(st.integers(1, 99), st.lists(st.integers(0, 3), min_size=256, max_size=256))
def test_message_round_trip(tile, codes):
    msg = tile_message(tile, codes)
    assert len(msg) == MESSAGE_BYTES
    t, parsed = parse_tile_message(msg)
    assert t == tile and parsed.tolist() == codes


def test_docs_quote_the_real_tile_error_and_the_default_mapping():
    from pathlib import Path

    docs = (Path(__file__).resolve().parents[1] / "docs" / "drivers.md").read_text()
    with pytest.raises(ConfigError) as info:
        create_driver("ris", {"type": "openris", "host": "192.168.4.1", "tile": 4}, source="deploy/lab.yaml")
    assert str(info.value) in docs
    assert "| `bit_map` | `openris_matlab` |" in docs and "| `known_tiles` | `[1, 2, 3]` |" in docs
    assert OpenRis(host="h").bit_map.description.startswith("openris_matlab")
