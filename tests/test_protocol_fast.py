"""The codec's fast paths: the trusted decoder builds exactly what the validating constructors
build, checks everything the constructors used to check for it, and the constructors' fast paths
agree with their general paths."""

from __future__ import annotations

import dataclasses
import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ris_core.errors import ProtocolError
from ris_core.protocol import (
    HEADER_SIZE,
    MAX_DATAGRAM,
    MAX_READINGS,
    Applied,
    Apply,
    Arrived,
    Datagram,
    Feedback,
    Finished,
    FinishReason,
    Hello,
    Measure,
    Move,
    MsgType,
    Nack,
    NackCode,
    Readings,
    Role,
    StatusReply,
    TrialReady,
    Trigger,
    decode,
    encode,
)

BOOT = 99


def wire(msg, role=Role.UE, key=None):
    return encode(msg, role=role, boot_id=BOOT, seq=3, txn_id=4, key=key)


def raw(msg_type: int, payload: bytes) -> bytes:
    head = struct.pack(">2sBBBBQIIH", b"RT", 1, msg_type, 2, 0, BOOT, 1, 1, len(payload))
    return head + payload


def fields(msg) -> dict:
    """Every attribute with its exact type (arrays by dtype, shape, values and writability)."""
    out = {}
    for f in dataclasses.fields(msg):
        v = getattr(msg, f.name)
        if isinstance(v, np.ndarray):
            out[f.name] = ("ndarray", v.dtype, v.shape, v.tolist(), v.flags.writeable)
        elif isinstance(v, tuple):
            out[f.name] = ("tuple", tuple((type(x), x) for x in v))
        else:
            out[f.name] = (type(v), v)
    return out


CONSTRUCTED = [
    Apply(7, np.array([1, 0, 1, 1, 0, 0, 0, 1, 1], dtype=np.uint8)),
    Applied(8, [3, 0, 2, 1, 3], 2),
    Apply(9, [15, 0, 7, 8], 4),
    Measure(1, 2, 5),
    Readings(1, 2, (-60.25, -61.5, 0.0), -60.75),
    Readings(3, 4, (-1e-300,)),  # truth NaN
    Move(1, (0.5, -1.25, 3.0)),
    Arrived(2, (0.0, 0.0, 0.0)),
    Trigger(2**32 - 1),
    TrialReady(5, 65535, "G1_3 ~"),
    TrialReady(5, 1),
    Feedback(5, 2, True, False),
    Feedback(5, 3, False, True),
    Finished(5, 0, FinishReason.EXHAUSTED),
    Nack(NackCode.BUSY, "later"),
    Nack(200, "unknown code"),
    StatusReply({"a": [1, 2], "b": {"c": 1.5}}),
    Hello(),
]


@pytest.mark.parametrize("msg", CONSTRUCTED, ids=lambda m: type(m).__name__)
def test_decoded_message_is_what_the_constructor_builds(msg):
    back = decode(wire(msg)).message
    assert type(back) is type(msg)
    assert fields(back) == fields(msg) or (
        isinstance(msg, Readings) and math.isnan(msg.truth_dbm) and back == msg
    )
    assert back == msg
    if not isinstance(msg, StatusReply):  # a dict field: unhashable either way
        assert hash(back) == hash(msg)
    assert repr(back) == repr(msg)
    with pytest.raises(dataclasses.FrozenInstanceError):
        back.x = 1  # type: ignore[attr-defined]
    # and the decoded message re-encodes to the same bytes (nothing lost by skipping __init__)
    assert wire(back) == wire(msg)


def test_decoded_datagram_is_the_same_frozen_dataclass():
    data = wire(Trigger(4), role=Role.TOOL)
    dg = decode(data)
    assert dg == Datagram(1, MsgType.TRIGGER, Role.TOOL, 0, BOOT, 3, 4, Trigger(4), False)
    assert hash(dg) == hash(Datagram(1, MsgType.TRIGGER, Role.TOOL, 0, BOOT, 3, 4, Trigger(4)))
    assert dg.msg_type is MsgType.TRIGGER and dg.sender_role is Role.TOOL and dg.role is Role.TOOL
    assert dg.is_request and dataclasses.is_dataclass(dg)
    assert dataclasses.replace(dg, seq=9).seq == 9
    with pytest.raises(dataclasses.FrozenInstanceError):
        dg.seq = 5  # type: ignore[misc]


def test_decoded_states_are_private_and_read_only():
    buf = bytearray(wire(Apply(1, [1, 0, 1, 1])))
    msg = decode(buf).message
    buf[HEADER_SIZE + 7] = 0x00  # the caller reuses its receive buffer
    assert msg.states.tolist() == [1, 0, 1, 1]
    assert msg.states.dtype == np.uint8
    with pytest.raises(ValueError):
        msg.states[0] = 0


def _reference_states(bitmap: bytes, n: int, bits: int) -> list[int]:
    """Independent bit reader: MSB first, element 0 first."""
    value = int.from_bytes(bitmap, "big")
    total = 8 * len(bitmap)
    return [(value >> (total - (i + 1) * bits)) & ((1 << bits) - 1) for i in range(n)]


@settings(max_examples=120, deadline=None)
@given(st.integers(1, 4), st.integers(1, 300), st.randoms(use_true_random=False))
def test_multibit_bitmaps_decode_like_a_plain_bit_reader(bits, n, rnd):
    nbytes = (n * bits + 7) // 8
    value = rnd.getrandbits(n * bits) << (8 * nbytes - n * bits)  # zero padding
    bitmap = value.to_bytes(nbytes, "big")
    data = raw(0x10, struct.pack(">IHB", 1, n, bits) + bitmap)
    states = decode(data).message.states
    assert states.tolist() == _reference_states(bitmap, n, bits)
    assert decode(data).message == Apply(1, _reference_states(bitmap, n, bits), bits)


@pytest.mark.parametrize("bits", [1, 2, 3, 4])
@pytest.mark.parametrize("n", [1, 2, 3, 5, 7, 9, 13])
def test_every_padding_bit_is_checked(bits, n):
    nbytes = (n * bits + 7) // 8
    pad = 8 * nbytes - n * bits
    base = raw(0x90, struct.pack(">IHB", 1, n, bits) + bytes(nbytes))
    assert decode(base).message.states.tolist() == [0] * n
    for k in range(pad):
        bad = bytearray(base)
        bad[-1] |= 1 << k
        with pytest.raises(ProtocolError):
            decode(bytes(bad))


def _readings_payload(values, truth=-1.0, count=None):
    n = len(values) if count is None else count
    return struct.pack(">IIdH", 1, 2, truth, n) + struct.pack(f">{len(values)}d", *values)


@pytest.mark.parametrize(
    "data",
    [
        # checks the constructors made and the decoder now makes itself
        raw(0xA0, _readings_payload([1.0] * (MAX_READINGS + 1))),  # fits untagged, too many
        raw(0xA0, _readings_payload([])),
        raw(0xA0, _readings_payload([1.0, math.inf])),
        raw(0xA0, _readings_payload([1.0], truth=-math.inf)),
        raw(0xA0, _readings_payload([1.0, 2.0], count=1)),
        raw(0x20, struct.pack(">IIH", 1, 1, 0)),
        raw(0x20, struct.pack(">IIH", 1, 1, MAX_READINGS + 1)),
        raw(0xC0, struct.pack(">IHB", 1, 1, 33) + b"x" * 33),
        raw(0xC0, struct.pack(">IHB", 1, 1, 2) + b"a\x7f"),
        raw(0xC0, struct.pack(">IHB", 1, 1, 2) + b"a\x1f"),
        raw(0xC0, struct.pack(">IHB", 1, 0, 0)),
        raw(0x41, struct.pack(">IHB", 1, 0, 0)),
        raw(0xC1, struct.pack(">IHB", 1, 1, 5)),
        raw(0xB0, struct.pack(">Iddd", 1, 0.0, 0.0, -math.inf)),
        raw(0x30, struct.pack(">Iddd", 1, math.nan, 0.0, 0.0)),
    ],
    ids=lambda d: f"type{d[3]:02x}-len{len(d)}",
)
def test_decoder_validates_what_it_no_longer_asks_the_constructor(data):
    assert len(data) <= MAX_DATAGRAM
    with pytest.raises(ProtocolError):
        decode(data)


def test_largest_readings_and_label_still_decode():
    r = Readings(1, 2, tuple(float(-i) for i in range(MAX_READINGS)), -3.0)
    assert decode(wire(r, key=bytes(32)), key=bytes(32)).message == r
    t = TrialReady(1, 1, " " + "~" * 31)
    assert decode(wire(t)).message == t


# --- constructor fast paths agree with the general paths -------------------------------------


def test_states_fast_path_copies_what_the_caller_can_still_change():
    arr = np.array([0, 1, 1, 0], dtype=np.uint8)
    msg = Apply(1, arr)
    arr[0] = 1
    assert msg.states.tolist() == [0, 1, 1, 0]
    view = arr.view()
    view.setflags(write=False)  # read-only, but its base is writable
    msg = Apply(1, view)
    arr[1] = 0
    assert msg.states.tolist() == [1, 1, 1, 0]
    assert not msg.states.flags.writeable
    assert Apply(1, arr) == Apply(1, arr.tolist()) == Apply(1, arr.astype(np.int64))
    assert Apply(1, arr[::2]).states.tolist() == [1, 1]  # non-contiguous input


@pytest.mark.parametrize("bits", [1, 2, 3, 4])
def test_states_fast_path_range_check(bits):
    top = (1 << bits) - 1
    assert Applied(1, np.array([0, top], dtype=np.uint8), bits).states.tolist() == [0, top]
    with pytest.raises(ValueError):
        Applied(1, np.array([0, top + 1], dtype=np.uint8), bits)
    with pytest.raises(ValueError):
        Applied(1, np.array([255], dtype=np.uint8), bits)


def test_readings_fast_path_normalises_to_python_floats():
    values = np.array([-60.1, -60.2])
    for arg in (tuple(values), list(values), values, (-60.1, -60.2)):
        r = Readings(1, 2, arg, np.float64(-3.0))  # type: ignore[arg-type]
        assert r.readings_dbm == (-60.1, -60.2)
        assert all(type(v) is float for v in r.readings_dbm) and type(r.truth_dbm) is float
    assert Readings(1, 2, (1, 2)).readings_dbm == (1.0, 2.0)
    for bad in ((math.nan,), [1.0, math.inf], (1.0,) * (MAX_READINGS + 1), ()):
        with pytest.raises(ValueError):
            Readings(1, 2, bad)


def test_scalar_fast_paths_keep_the_general_rules():
    assert Feedback(1, 1, np.bool_(True)).worse is True
    with pytest.raises(TypeError):
        Feedback(1, 1, 1)  # type: ignore[arg-type]
    assert Finished(1, 2, 1).reason is FinishReason.BUDGET
    with pytest.raises(ValueError):
        Finished(1, 2, 0)
    assert Measure(np.uint32(4), 1).position_index == 4
    with pytest.raises(TypeError):
        Measure(True, 1)
    assert Nack(4).code is NackCode.BUSY and type(Nack(99).code) is int
    for label in ("\t", "\x7f", "é", "x" * 33):
        with pytest.raises(ValueError):
            TrialReady(1, 1, label)


def test_encode_header_fast_path_and_fallbacks():
    msg = Trigger(1)
    ref = encode(msg, role=Role.UE, boot_id=5, seq=6, txn_id=7)
    assert encode(msg, role=np.int64(2), boot_id=np.uint64(5), seq=np.int32(6), txn_id=7) == ref
    assert encode(msg, role=2, boot_id=5, seq=6, txn_id=7) == ref
    for kw in (dict(role=[2]), dict(role="2"), dict(role=0), dict(seq=True), dict(boot_id=1.0)):
        args = dict(role=Role.UE, boot_id=5, seq=6, txn_id=7) | kw
        with pytest.raises(ProtocolError):
            encode(msg, **args)


def test_bench_codec_reports_every_message():
    from ris_testbed.bench import CODEC_TRIAL_MESSAGES, bench_codec

    r = bench_codec(number=20, repeats=1)
    assert set(CODEC_TRIAL_MESSAGES) <= set(r["messages"])
    for e in r["messages"].values():
        assert all(e[k] > 0 for k in ("encode_us", "decode_us", "encode_auth_us", "decode_auth_us"))
    assert r["messages"]["apply"]["bytes"] == HEADER_SIZE + 7 + 16
    total = sum(r["messages"][m]["decode_us"] for m in CODEC_TRIAL_MESSAGES)
    assert r["trial_decode_us"] == pytest.approx(total, abs=0.01)


# --- the endpoint's raw path: encode_trusted, peek_plain, Readings.pack_payload ----------------------

def _trial_messages():
    states = np.zeros(127, dtype=np.uint8)
    states[::3] = 1
    return [Feedback(3, 4, True), Apply(5, states, 1), Applied(5, states, 1), TrialReady(3, 5, "G1_2"),
            Measure(1, 2, 5), Readings(1, 2, (-60.0, -61.5), float("nan")), Trigger(9), Hello()]


@pytest.mark.parametrize("key", [None, bytes(range(32))])
def test_encode_trusted_gives_encodes_bytes(key):
    from ris_core.protocol import encode_trusted

    for msg in _trial_messages():
        header = dict(role=Role.CONTROLLER, boot_id=77, seq=8, txn_id=2**32 - 1, key=key)
        assert encode_trusted(msg, **header) == encode(msg, **header)


def test_encode_trusted_still_refuses_a_datagram_over_the_limit():
    from ris_core.protocol import encode_trusted

    big = StatusReply({"log": "x" * MAX_DATAGRAM})
    with pytest.raises(ProtocolError, match="STATUS_REPLY needs"):
        encode_trusted(big, role=Role.EMULATOR, boot_id=1, seq=1, txn_id=1)


def test_readings_pack_payload_is_its_encode_payload():
    for r in (Readings(1, 2, (-60.0,), -59.5), Readings(2**32 - 1, 0, (-1.0, 2.0, 3.5), float("nan"))):
        assert Readings.pack_payload(r.position_index, r.measurement_index, r.readings_dbm, r.truth_dbm) \
            == r.encode_payload()


def test_peek_plain_reads_what_decode_reads_and_declines_whatever_decode_refuses():
    from ris_core.protocol import peek_plain

    for msg in _trial_messages():
        data = encode(msg, role=Role.UE, boot_id=12, seq=3, txn_id=4)
        dg = decode(data)
        assert peek_plain(data) == (dg.msg_type, dg.sender_role, 12, 4, msg.encode_payload())
        assert peek_plain(encode(msg, role=Role.UE, boot_id=12, seq=3, txn_id=4, key=bytes(32))) is None
    data = encode(Measure(1, 2, 5), role=Role.UE, boot_id=12, seq=3, txn_id=4)
    bad = [
        data[:HEADER_SIZE - 1],  # shorter than the header
        b"XT" + data[2:],  # magic
        data[:2] + b"\x02" + data[3:],  # version
        data[:5] + b"\x02" + data[6:],  # a reserved flag
        data + b"\0",  # length
        data[:3] + b"\x7e" + data[4:],  # unknown message type
        data[:4] + b"\x09" + data[5:],  # unknown role
        data[:6] + bytes(8) + data[14:],  # boot_id 0
    ]
    for d in bad:
        with pytest.raises(ProtocolError):
            decode(d)
        assert peek_plain(d) is None
    assert peek_plain(bytearray(data)) is None  # only bytes, as a socket gives them
