"""The codec's trusted decode path: the decoder builds (without the constructor) exactly what the
validating constructors build, and checks everything the constructors would have checked (with
the same validator per field type)."""

from __future__ import annotations

import ast
import math
import pathlib
import pickle
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ris_core.errors import LocalProtocolError, ProtocolError, RemoteProtocolError
from ris_core.net.protocol import (
    HEADER_SIZE,
    MAX_DATAGRAM,
    MAX_READINGS,
    VERSION,
    Applied,
    Apply,
    Arrived,
    Datagram,
    Feedback,
    Finished,
    FinishReason,
    Hello,
    HelloReply,
    Invite,
    InviteReply,
    Measure,
    Move,
    MsgType,
    SENDERS,
    Nack,
    NackCode,
    Readings,
    Role,
    RunStarted,
    StartRun,
    StatusReply,
    StatusRequest,
    Telemetry,
    TrialReady,
    Trigger,
    decode,
    encode,
)

BOOT = 99
PEER_BOOT = 123


def wire(msg, role=Role.UE, key=None):
    return encode(msg, role=role, boot_id=BOOT, seq=3, txn_id=4, peer_boot_id=PEER_BOOT, key=key)


def raw(msg_type: int, payload: bytes) -> bytes:
    """A version-3 header (role UE, instance 0, no flags) and ``payload``, however wrong the payload is."""
    head = struct.pack(">2sBBBBHQQIIIH", b"RT", VERSION, msg_type, 2, 0, 0, BOOT, PEER_BOOT, 1, 1, 0, len(payload))
    return head + payload


def fields(msg) -> dict:
    """Every field with its exact type (tuples element by element)."""
    out = {}
    for name in msg.FIELDS:
        v = getattr(msg, name)
        if isinstance(v, tuple):
            out[name] = ("tuple", tuple((type(x), x) for x in v))
        else:
            out[name] = (type(v), v)
    return out


CONSTRUCTED = [
    Apply(7, np.array([1, 0, 1, 1, 0, 0, 0, 1, 1], dtype=np.uint8)),
    Applied(8, [3, 0, 2, 1, 3], 2),
    Apply(9, [15, 0, 7, 8], 4),
    Measure(1, 2, 5),
    Readings(1, 2, (-60.25, -61.5, 0.0), -60.75),
    Readings(3, 4, (-1e-300,)),  # truth NaN
    Readings(3, 4, (-70.0,), -69.0, 12.5),  # with the emulated time
    Move(1, (0.5, -1.25, 3.0)),
    Arrived(2, (0.0, 0.0, 0.0)),
    Arrived(2, (1.0, 2.0, 3.0), 4.5),
    Trigger(2**32 - 1),
    TrialReady(5, 65535, "G1_3 ~"),
    TrialReady(5, 1),
    Feedback(5, 2, True, False),
    Feedback(5, 3, False, True),
    Invite(2**32 - 1),
    InviteReply(0),
    InviteReply(9),
    Finished(5, 0, FinishReason.EXHAUSTED),
    Finished(5, 40, FinishReason.BUDGET, 17, [1, 0, 0, 1, 1], 1),  # with the kept configuration
    Finished(6, 3, FinishReason.EARLY_STOP, 2, [3, 1, 2], 2),
    StartRun(2**64 - 1),
    StartRun(8, [0, 1, 1, 0, 1, 0, 1, 1, 1], 1),  # a resumed run
    RunStarted(8, 4),
    RunStarted(8, 4, [2, 0, 3], 2),
    Nack(NackCode.BUSY, "later"),
    Nack(NackCode.WRONG_BOOT, "addressed to another boot"),
    Nack(200, "unknown code"),
    StatusRequest(),
    StatusReply({"a": [1, 2], "b": {"c": 1.5}}),
    Telemetry({"trial": 3, "power_dbm": -61.5}),
    Hello(),
    HelloReply(),
]


@pytest.mark.parametrize("msg", CONSTRUCTED, ids=lambda m: type(m).__name__)
def test_decoded_message_is_what_the_constructor_builds(msg):
    back = decode(wire(msg)).message
    assert type(back) is type(msg)
    assert fields(back) == fields(msg) or (
        isinstance(msg, (Readings, Arrived)) and back == msg  # NaN fields: equal by the codec's rule
    )
    assert back == msg and not back != msg
    assert hash(back) == hash(msg)
    assert repr(back) == repr(msg)
    with pytest.raises(AttributeError):
        back.x = 1  # type: ignore[attr-defined]
    with pytest.raises(TypeError):
        back[0] = 1  # type: ignore[index]
    # and the decoded message re-encodes to the same bytes (nothing lost on the trusted path)
    assert wire(back) == wire(msg)


@pytest.mark.parametrize("msg", [m for m in CONSTRUCTED if hasattr(m, "states")], ids=lambda m: type(m).__name__)
def test_decoded_configuration_is_the_constructed_one(msg):
    back = decode(wire(msg)).message
    if msg.states is None:
        assert back.states is None and not back.has_configuration
    else:
        assert back.states.tolist() == msg.states.tolist() and back.states.dtype == np.uint8
        assert back.n_elements == msg.n_elements and back.bits_per_element == msg.bits_per_element


def test_messages_of_different_types_with_equal_fields_differ():
    assert Apply(1, [1, 0]) != Applied(1, [1, 0]) and Applied.echo(Apply(1, [1, 0])) == Applied(1, [1, 0])
    assert Hello() != HelloReply() and hash(Hello()) != hash(HelloReply())
    assert StatusReply({"a": 1}) != Telemetry({"a": 1})


def test_decoded_datagram_is_a_record_of_the_header_and_message():
    data = wire(Trigger(4), role=Role.TOOL)
    dg = decode(data)
    expected = Datagram(VERSION, MsgType.TRIGGER, Role.TOOL, 0, BOOT, PEER_BOOT, 3, 4, 0, Trigger(4), False)
    assert dg == expected and hash(dg) == hash(expected)
    assert (dg.version, dg.msg_type, dg.sender_role, dg.flags, dg.boot_id, dg.peer_boot_id, dg.seq, dg.txn_id,
            dg.hold_us, dg.message, dg.authenticated, dg.instance) == tuple(expected)
    assert decode(encode(Trigger(4), role=Role.UE, boot_id=BOOT, seq=3, txn_id=4, instance=7)).instance == 7
    assert dg.msg_type is MsgType.TRIGGER and dg.sender_role is Role.TOOL and dg.is_request
    assert not decode(wire(HelloReply())).is_request
    with pytest.raises(AttributeError):
        dg.seq = 5  # type: ignore[misc]
    tagged = decode(wire(Trigger(4), key=bytes(32)), key=bytes(32))
    assert tagged.authenticated and tagged.flags == 1 and tagged.message == Trigger(4)


def test_decoded_states_are_private_and_read_only():
    buf = bytearray(wire(Apply(1, [1, 0, 1, 1])))
    msg = decode(buf).message
    buf[-1] = 0x00  # the caller reuses its receive buffer
    assert msg.states.tolist() == [1, 0, 1, 1]
    assert msg.states.dtype == np.uint8
    with pytest.raises(ValueError):
        msg.states[0] = 0


def test_decode_refuses_every_malformed_header_field():
    data = wire(Measure(1, 2, 5))
    assert decode(data).message == Measure(1, 2, 5)
    bad = [
        data[:HEADER_SIZE - 1],  # shorter than the header
        b"XT" + data[2:],  # magic
        data[:2] + b"\x01" + data[3:],  # protocol version 1
        data[:5] + b"\x02" + data[6:],  # a reserved flag
        data + b"\0",  # length
        data[:-1],
        data[:3] + b"\x7e" + data[4:],  # unknown message type
        data[:4] + b"\x09" + data[5:],  # unknown role
        data[:2] + b"\x02" + data[3:],  # protocol version 2 (a v2 peer)
        data[:8] + bytes(8) + data[16:],  # boot_id 0
        b"\0" * (MAX_DATAGRAM + 1),  # longer than any datagram
    ]
    for d in bad:
        with pytest.raises(ProtocolError):
            decode(d)


def _unvalidated_builds(packages: tuple[str, ...]) -> list[tuple[str, str]]:
    """(file, enclosing function) of every ``X.__new__(...)`` call and ``__set__`` use: the ways to
    build an object without its constructor (the decoder's trusted path)."""
    root = pathlib.Path(__file__).resolve().parents[1]
    uses = []
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            tree = ast.parse(path.read_text(encoding="utf-8"))
            for func in ast.walk(tree):
                if not isinstance(func, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    continue
                for node in ast.walk(func):
                    if isinstance(node, ast.Attribute) and node.attr in ("__new__", "__set__"):
                        uses.append((path.relative_to(root).as_posix(), func.name))
    return uses


def test_messages_are_built_unvalidated_only_by_the_wire_table():
    """Skipping the constructor is the decoder's privilege, after its own checks: only the code
    that writes the decoders from the table (``compile_codec``, ris_core/net/wire/codec.py) touches
    ``__set__``."""
    uses = _unvalidated_builds(("ris_core", "ris_controller", "ue_agent", "channel_emulator", "ris_testbed"))
    assert {u for u in uses if u[0].startswith("ris_core/net/wire/")} == {("ris_core/net/wire/codec.py", "compile_codec")}
    assert [u for u in uses if not u[0].startswith("ris_core/net/wire/")] == []


# One bad value per field type, given to the constructor and put on the wire: the one validator
# of its type refuses it both ways, as a local error and as a remote one.
_PAD = struct.pack(">IHB", 1, 9, 1) + b"\xff\x40"  # 9 one-bit states with padding bit 9 set
REFUSED_BOTH_WAYS = [
    ("u16 trial >= 1", lambda: TrialReady(1, 0), raw(0xC0, struct.pack(">IHB", 1, 0, 0))),
    ("u16 n_readings range", lambda: Measure(1, 1, MAX_READINGS + 1), raw(0x20, struct.pack(">IIH", 1, 1, MAX_READINGS + 1))),
    ("finite float64", lambda: Readings(1, 1, (math.nan,)),
     raw(0xA0, struct.pack(">IIddH", 1, 1, 0.0, 0.0, 1) + struct.pack(">d", math.nan))),
    ("float64 or NaN", lambda: Arrived(1, (0.0, 0.0, 0.0), math.inf),
     raw(0xB0, struct.pack(">Idddd", 1, 0.0, 0.0, 0.0, math.inf))),
    ("position", lambda: Move(1, (0.0, math.nan, 0.0)), raw(0x30, struct.pack(">Iddd", 1, 0.0, math.nan, 0.0))),
    ("label", lambda: TrialReady(1, 1, "a\x7f"), raw(0xC0, struct.pack(">IHB", 1, 1, 2) + b"a\x7f")),
    ("finish reason", lambda: Finished(1, 1, 9), raw(0xC1, struct.pack(">IHBIHB", 1, 1, 9, 0, 0, 0))),
    ("states padding", lambda: Apply(1, packed=b"\xff\x40", n_elements=9), raw(0x10, _PAD)),
    ("states width", lambda: Apply(1, [0], 5), raw(0x10, struct.pack(">IHB", 1, 1, 5) + b"\x00")),
    ("JSON", lambda: StatusReply({"a": math.nan}), raw(0x82, b'{"a":NaN}')),
]


@pytest.mark.parametrize("what, construct, data", REFUSED_BOTH_WAYS, ids=[c[0] for c in REFUSED_BOTH_WAYS])
def test_a_value_refused_by_the_constructor_is_refused_by_the_decoder(what, construct, data):
    with pytest.raises(LocalProtocolError) as local:
        construct()
    assert not isinstance(local.value, RemoteProtocolError) and isinstance(local.value, ValueError)
    with pytest.raises(RemoteProtocolError) as remote:
        decode(data)
    assert not isinstance(remote.value, LocalProtocolError)


def test_local_and_remote_errors_are_both_protocol_errors():
    assert issubclass(LocalProtocolError, ProtocolError) and issubclass(RemoteProtocolError, ProtocolError)
    with pytest.raises(LocalProtocolError):
        encode(Apply(1, np.zeros(20000, dtype=np.uint8), 4), role=Role.CONTROLLER, boot_id=1, seq=1, txn_id=1)
    with pytest.raises(LocalProtocolError):
        encode(Hello(), role=Role.UE, boot_id=0, seq=1, txn_id=1)


@pytest.mark.parametrize("msg", CONSTRUCTED, ids=lambda m: type(m).__name__)
def test_messages_pickle_to_equal_messages(msg):
    back = pickle.loads(pickle.dumps(msg))  # Dask and multiprocessing pickle them
    assert type(back) is type(msg) and back == msg and hash(back) == hash(msg) and wire(back) == wire(msg)


def test_every_message_type_has_its_senders():
    assert set(SENDERS) == set(MsgType)
    assert SENDERS[MsgType.APPLY] == {Role.CONTROLLER} and SENDERS[MsgType.FEEDBACK] == {Role.UE}
    assert Role.TOOL not in SENDERS[MsgType.TELEMETRY] and Role.TOOL in SENDERS[MsgType.STATUS_REQUEST]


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


# --- the validating constructors ---------------------------------------------------------------

@pytest.mark.parametrize("bits", [1, 2, 3, 4])
def test_states_range_check(bits):
    top = (1 << bits) - 1
    assert Applied(1, np.array([0, top], dtype=np.uint8), bits).states.tolist() == [0, top]
    with pytest.raises(ValueError):
        Applied(1, np.array([0, top + 1], dtype=np.uint8), bits)
    with pytest.raises(ValueError):
        Applied(1, np.array([255], dtype=np.uint8), bits)
    # one-byte states are checked as bytes, wider ones as numbers: both refuse the same values
    for dtype in (np.int8, np.int16, np.uint16, np.int64):
        assert Applied(1, np.array([top, 0], dtype=dtype), bits).states.tolist() == [top, 0]
        for bad in ([0, top + 1], [-1, 0]) if np.dtype(dtype).kind == "i" else ([0, top + 1],):
            with pytest.raises(ValueError):
                Applied(1, np.array(bad, dtype=dtype), bits)


def test_readings_normalise_to_python_floats():
    values = np.array([-60.1, -60.2])
    for arg in (tuple(values), list(values), values, (-60.1, -60.2)):
        r = Readings(1, 2, arg, np.float64(-3.0))  # type: ignore[arg-type]
        assert r.readings_dbm == (-60.1, -60.2)
        assert all(type(v) is float for v in r.readings_dbm) and type(r.truth_dbm) is float
    assert Readings(1, 2, (1, 2)).readings_dbm == (1.0, 2.0)
    for bad in ((math.nan,), [1.0, math.inf], (1.0,) * (MAX_READINGS + 1), ()):
        with pytest.raises(ValueError):
            Readings(1, 2, bad)


def test_scalar_constructor_rules():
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


def test_encode_header_accepts_integers_and_refuses_the_rest():
    msg = Trigger(1)
    ref = encode(msg, role=Role.UE, boot_id=5, seq=6, txn_id=7)
    assert encode(msg, role=np.int64(2), boot_id=np.uint64(5), seq=np.int32(6), txn_id=7) == ref
    assert encode(msg, role=2, boot_id=5, seq=6, txn_id=7) == ref
    for kw in (dict(role=[2]), dict(role="2"), dict(role=0), dict(seq=True), dict(boot_id=1.0),
               dict(boot_id=0), dict(peer_boot_id=-1), dict(peer_boot_id=2**64), dict(txn_id=2**32)):
        args = dict(role=Role.UE, boot_id=5, seq=6, txn_id=7) | kw
        with pytest.raises(ProtocolError):
            encode(msg, **args)
