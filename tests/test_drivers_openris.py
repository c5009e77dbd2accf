"""OpenRIS driver against the fake Pi socket server: the 1025-byte message, acknowledgements,
several tiles, timeouts, garbage and reconnection."""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ris_core.drivers import DeviceTimeout, create_driver
from ris_core.drivers.openris import MESSAGE_BYTES, OpenRis, parse_tile_message, tile_message
from ris_core.errors import DeviceError
from ris_testbed.fakes import FakeOpenRis

TIMEOUT_S = 0.3


@pytest.fixture
async def fake():
    f = FakeOpenRis()
    await f.start()
    yield f
    await f.stop()


def driver(fake, **kw) -> OpenRis:
    kw.setdefault("timeout_s", TIMEOUT_S)
    kw.setdefault("reconnect_attempts", 2)
    kw.setdefault("reconnect_delay_s", 0.01)
    return OpenRis(host="127.0.0.1", port=fake.port, **kw)


def expected_message(tile: int, codes_row0: list[int]) -> bytes:
    """Written out by hand from the format of set_config.m: mat2str of the 16 x 32 bit matrix."""
    row0 = []
    for code in codes_row0 + [0] * (16 - len(codes_row0)):
        row0 += [str(code >> 1), str(code & 1)]  # int2bit: most significant bit first
    rows = [" ".join(row0)] + [" ".join(["0"] * 32)] * 15
    return f"{tile:02d}".encode() + ";".join(rows).encode()


async def test_exact_bytes_on_the_wire(fake):
    d = driver(fake)
    await d.apply([1, 2, 3, 0, 2])
    want = expected_message(1, [1, 2, 3, 0, 2])
    assert len(want) == MESSAGE_BYTES == 1025
    assert bytes(fake.rx) == want
    assert want.startswith(b"010 1 1 0 1 1 0 0 1 0 0 0")
    assert fake.tiles[1][:6].tolist() == [1, 2, 3, 0, 2, 0]
    await d.close()


async def test_several_tiles_and_state_codes(fake):
    d = driver(fake, tiles=[2, 5], state_codes=[0, 3])
    states = [0] * 512
    states[0] = 1      # tile 2, cell 0
    states[256] = 1    # tile 5, cell 0
    states[511] = 1    # tile 5, cell 255
    await d.apply(states)
    assert [m[:2] for m in fake.messages] == [b"02", b"05"]
    assert np.flatnonzero(fake.tiles[2]).tolist() == [0] and fake.tiles[2][0] == 3
    assert np.flatnonzero(fake.tiles[5]).tolist() == [0, 255]
    assert fake.messages[1].endswith(b"1 1")  # the last cell is the last two bits
    await d.close()


async def test_four_state_alphabet_through_a_permuted_code_table(fake):
    # a 2-bit board whose codes are not in phase order (here Gray: 0, 90, 180, 270 deg -> 00 01 11 10):
    # alphabet index k goes out as state_codes[k], bits most significant first
    d = driver(fake, state_codes=[0, 1, 3, 2])
    await d.apply([0, 1, 2, 3, 3, 2])
    assert fake.tiles[1][:7].tolist() == [0, 1, 3, 2, 2, 3, 0]
    assert bytes(fake.rx) == expected_message(1, [0, 1, 3, 2, 2, 3])
    with pytest.raises(DeviceError, match="state"):  # an index beyond the four-entry table
        await d.apply([4])
    await d.close()


async def test_created_from_yaml(fake):
    d = create_driver("ris", {"type": "openris", "host": "127.0.0.1", "port": fake.port, "tile": 3,
                              "timeout_s": TIMEOUT_S}, source="t.yaml")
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
    assert fake.tiles[1][0] == 2 and d.connects == 2
    await d.close()


async def test_silent_server_times_out(fake):
    d = driver(fake)
    fake.mode = "silent"
    start = time.monotonic()
    with pytest.raises(DeviceTimeout, match="no acknowledgement for tile 1 within 0.3 s"):
        await d.apply([1])
    assert time.monotonic() - start < 1.5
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
    d = driver(fake)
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


def test_argument_checks():
    with pytest.raises(ValueError, match="tiles: tile numbers must be distinct"):
        OpenRis(host="h", tiles=[1, 1])
    with pytest.raises(ValueError, match="state_codes: codes are 0..3"):
        OpenRis(host="h", state_codes=[0, 4])


@settings(max_examples=30, deadline=None)
@given(st.integers(1, 99), st.lists(st.integers(0, 3), min_size=256, max_size=256))
def test_message_round_trip(tile, codes):
    msg = tile_message(tile, codes)
    assert len(msg) == MESSAGE_BYTES
    t, parsed = parse_tile_message(msg)
    assert t == tile and parsed.tolist() == codes
