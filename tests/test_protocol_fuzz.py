"""Property tests of the codec: round trips, canonical encoding, and fuzzing with garbage."""

from __future__ import annotations

import math
import struct

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ris_core.errors import ProtocolError
from ris_core.net.protocol import (
    HEADER_SIZE,
    MAX_LABEL_BYTES,
    TAG_SIZE,
    VERSION,
    MAX_READINGS,
    Applied,
    Apply,
    Arrived,
    Feedback,
    FinishReason,
    Finished,
    Hello,
    HelloReply,
    Measure,
    Move,
    Ack,
    Nack,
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

FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

u16 = st.integers(0, 2**16 - 1)
u32 = st.integers(0, 2**32 - 1)
u64 = st.integers(0, 2**64 - 1)
f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
f64 = st.floats(allow_nan=False, allow_infinity=False)


@st.composite
def states_messages(draw):
    bits = draw(st.integers(1, 4))
    n = draw(st.integers(1, 400))
    states = draw(st.lists(st.integers(0, 2**bits - 1), min_size=n, max_size=n))
    cls = draw(st.sampled_from([Apply, Applied]))
    return cls(draw(u32), np.array(states, dtype=np.uint8), bits)


@st.composite
def configurations(draw):
    """(states, bits) of an optional configuration (None: the message carries none)."""
    if draw(st.booleans()):
        return None, 1
    bits = draw(st.integers(1, 4))
    n = draw(st.integers(1, 200))
    return np.array(draw(st.lists(st.integers(0, 2**bits - 1), min_size=n, max_size=n)), dtype=np.uint8), bits


@st.composite
def configured_messages(draw):
    states, bits = draw(configurations())
    kind = draw(st.sampled_from([Finished, StartRun, RunStarted]))
    if kind is Finished:
        return Finished(draw(u32), draw(u16), draw(st.sampled_from(list(FinishReason))), draw(u32), states, bits)
    if kind is StartRun:
        return StartRun(draw(u64), states, bits)
    return RunStarted(draw(u64), draw(u32), states, bits)


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**63) | f64 | st.text(max_size=10),
    lambda children: st.lists(children, max_size=4)
    | st.dictionaries(st.text(max_size=6), children, max_size=4),
    max_leaves=12,
)

messages = st.one_of(
    states_messages(),
    st.builds(Measure, u32, u32, st.integers(1, MAX_READINGS)),
    st.builds(
        Readings,
        u32,
        u32,
        st.lists(f32, min_size=1, max_size=50).map(tuple),
        st.floats(width=32, allow_infinity=False),
        st.floats(allow_infinity=False),
    ),
    st.builds(Move, u32, st.tuples(f64, f64, f64)),
    st.builds(Arrived, u32, st.tuples(f64, f64, f64), st.floats(allow_infinity=False)),
    st.builds(Trigger, u32),
    st.builds(
        TrialReady,
        u32,
        st.integers(1, 2**16 - 1),
        st.text(st.characters(min_codepoint=0x20, max_codepoint=0x7E), max_size=MAX_LABEL_BYTES),
    ),
    st.builds(Feedback, u32, st.integers(1, 2**16 - 1), st.booleans(), st.booleans()),
    st.builds(Finished, u32, u16, st.sampled_from(list(FinishReason))),
    configured_messages(),
    st.just(StatusRequest()),
    st.builds(StatusReply, st.dictionaries(st.text(max_size=8), json_values, max_size=6)),
    st.builds(Telemetry, st.dictionaries(st.text(max_size=8), json_values, max_size=6)),
    st.builds(Nack, st.integers(0, 255), st.text(max_size=300)),
    st.builds(Ack, u32),
    st.just(Hello()),
    st.just(HelloReply()),
)
keys = st.none() | st.binary(min_size=16, max_size=64)
headers = st.fixed_dictionaries(
    {
        "role": st.sampled_from(list(Role)),
        "boot_id": st.integers(1, 2**64 - 1),
        "peer_boot_id": u64,
        "seq": u32,
        "txn_id": u32,
        "instance": st.integers(0, 2**16 - 1),
    }
)


@FUZZ
@given(messages, headers, keys)
def test_round_trip(msg, header, key):
    data = encode(msg, key=key, **header)
    dg = decode(data, key=key, require_auth=key is not None)
    assert dg.message == msg
    assert type(dg.message) is type(msg)
    assert (dg.sender_role, dg.boot_id, dg.peer_boot_id, dg.seq, dg.txn_id, dg.instance) == (
        header["role"],
        header["boot_id"],
        header["peer_boot_id"],
        header["seq"],
        header["txn_id"],
        header["instance"],
    )
    assert dg.version == VERSION
    assert dg.msg_type == msg.MSG_TYPE
    assert dg.authenticated is (key is not None)
    # a keyed datagram does not verify under another key
    if key is not None:
        try:
            decode(data, key=key + b"x")
        except ProtocolError:
            pass
        else:
            raise AssertionError("accepted under the wrong key")


def _check_decode(data: bytes, key: bytes | None = None) -> None:
    """decode() either succeeds or raises ProtocolError; anything else fails the test."""
    try:
        dg = decode(data, key=key)
    except ProtocolError:
        return
    # Strict parsing means one byte string per value: re-encoding gives the input back
    # (JSON text and NaN bit patterns are the exceptions: many spellings, one value).
    msg = dg.message
    if isinstance(msg, (StatusReply, Telemetry)):
        return
    if isinstance(msg, Readings) and (math.isnan(msg.truth_dbm) or math.isnan(msg.time_s)):
        return
    if isinstance(msg, Arrived) and math.isnan(msg.time_s):
        return
    again = encode(
        msg, role=dg.sender_role, boot_id=dg.boot_id, seq=dg.seq, txn_id=dg.txn_id,
        peer_boot_id=dg.peer_boot_id, hold_us=dg.hold_us, key=key, instance=dg.instance,
    )
    assert again == data


@FUZZ
@given(st.binary(max_size=300), keys)
def test_random_bytes(data, key):
    _check_decode(data, key)


@FUZZ
@given(st.integers(0, 255), st.sampled_from(list(Role)), st.binary(max_size=120))
def test_random_payload_under_valid_header(msg_type, role, payload):
    # Valid header, any type byte, arbitrary payload: exercises every payload parser.
    data = struct.pack(">2sBBBBHQQIIIH", b"RT", VERSION, msg_type, role, 0, 0, 1, 0, 1, 1, 0, len(payload)) + payload
    _check_decode(data)


@st.composite
def mutated(draw):
    msg = draw(messages)
    key = draw(keys)
    data = bytearray(encode(msg, role=Role.UE, boot_id=7, seq=1, txn_id=2, peer_boot_id=5, key=key))
    kind = draw(st.sampled_from(["flip", "truncate", "extend", "payload", "payload_fix_len"]))
    if kind == "flip":
        for _ in range(draw(st.integers(1, 4))):
            i = draw(st.integers(0, len(data) - 1))
            data[i] ^= 1 << draw(st.integers(0, 7))
    elif kind == "truncate":
        del data[draw(st.integers(0, len(data) - 1)) :]
    elif kind == "extend":
        data += draw(st.binary(min_size=1, max_size=40))
    else:
        # rewrite part of the payload; optionally fix payload_len so the length check passes
        # and the payload parser has to find the damage
        end = len(data) - (TAG_SIZE if key is not None else 0)
        start = draw(st.integers(HEADER_SIZE, max(HEADER_SIZE, end)))
        cut = draw(st.integers(start, max(start, end)))
        data[start:cut] = draw(st.binary(max_size=20))
        if kind == "payload_fix_len":
            plen = len(data) - HEADER_SIZE - (TAG_SIZE if key is not None else 0)
            if 0 <= plen < 2**16:
                data[HEADER_SIZE - 2:HEADER_SIZE] = plen.to_bytes(2, "big")  # the header's last field
    return bytes(data), key


@FUZZ
@given(mutated())
def test_mutated_datagrams(case):
    data, key = case
    _check_decode(data, key)
    _check_decode(data, None)
