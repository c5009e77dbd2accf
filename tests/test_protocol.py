"""Codec: golden vectors written from the byte layout in docs/protocol.md, and strict rejection."""

from __future__ import annotations

import hashlib
import hmac
import math
import struct

import numpy as np
import pytest

from ris_core.errors import ProtocolError
from ris_core.net.protocol import (
    HEADER_SIZE,
    MAX_DATAGRAM,
    MAX_READINGS,
    Applied,
    Ack,
    Apply,
    Arrived,
    AuthenticationError,
    Datagram,
    Feedback,
    FinishReason,
    Finished,
    Hello,
    Invite,
    InviteReply,
    Measure,
    Move,
    MsgType,
    Nack,
    NackCode,
    Readings,
    Role,
    StatusReply,
    StatusRequest,
    TrialReady,
    Trigger,
    WrongVersion,
    decode,
    encode,
)

KEY = bytes(range(32))
BOOT = 1734100000000000  # 0x000629279E814800, the UE's
CTL_BOOT = 1734100038038208  # 0x00062927A0C5B2C0, the controller's

# The worked example of docs/protocol.md, assembled by hand field by field: UE instance 2 of a
# multi-UE testbed (a single UE is instance 0).
FEEDBACK_BODY_HEX = (
    "5254"  # magic "RT"
    "03"  # version
    "41"  # FEEDBACK
    "02"  # role UE
    "01"  # flags: AUTH
    "0002"  # instance 2
    "000629279e814800"  # boot_id (the UE's)
    "00062927a0c5b2c0"  # peer_boot_id (the controller's, as the UE knows it)
    "0000002a"  # seq 42
    "1a2b3c4d"  # txn_id
    "00000000"  # hold_us (0 in a request)
    "0007"  # payload_len
    "00000007"  # adaptation_id 7
    "0003"  # trial 3
    "01"  # worse=1, above_threshold=0
)
# HMAC-SHA256 of the 45 bytes above under key 00..1f, computed with
# `xxd -r -p | openssl dgst -sha256 -mac HMAC -macopt hexkey:00010203...1f`.
FEEDBACK_TAG_HEX = "c5f79be609a529a2ad9d481404f64a646f68981d8b5e8e414d101fd5a624ee60"
# The controller's Ack of that Feedback (seq 902, held 1000 us, the RIS needs 6250 us), by hand.
ACK_BODY_HEX = (
    "5254" "03" "80" "01" "01"  # magic, version 3, ACK, role CONTROLLER, flags AUTH
    "0000"  # instance 0
    "00062927a0c5b2c0" "000629279e814800"  # boot_id (the controller's), peer_boot_id (the UE's)
    "00000386" "1a2b3c4d"  # seq 902, the Feedback's txn_id
    "000003e8"  # hold_us 1000: acknowledged 1 ms after it arrived
    "0004" "0000186a"  # payload_len 4, expected_us 6250 (from the Feedback's arrival)
)
ACK_TAG_HEX = "dcad7b09756f682bf8e3ba86116d5f63cdecc39cb84f3bdb6054c0244e517dee"


def enc(msg, key=None, **kw):
    args = dict(role=Role.UE, boot_id=BOOT, seq=1, txn_id=5) | kw
    return encode(msg, key=key, **args)


def test_feedback_golden_vector_with_auth():
    data = encode(
        Feedback(7, 3, True), role=Role.UE, boot_id=BOOT, peer_boot_id=CTL_BOOT, seq=42, txn_id=0x1A2B3C4D, key=KEY,
        instance=2,
    )
    assert data.hex() == FEEDBACK_BODY_HEX + FEEDBACK_TAG_HEX
    # and the tag is the standard HMAC, not something private to our code
    body = bytes.fromhex(FEEDBACK_BODY_HEX)
    assert hmac.new(KEY, body, hashlib.sha256).hexdigest() == FEEDBACK_TAG_HEX
    dg = decode(data, key=KEY, require_auth=True)
    assert dg == Datagram(
        3, MsgType.FEEDBACK, Role.UE, 1, BOOT, CTL_BOOT, 42, 0x1A2B3C4D, 0, Feedback(7, 3, True), True, 2
    )


def test_ack_golden_vector():
    data = encode(Ack(6250), role=Role.CONTROLLER, boot_id=CTL_BOOT, peer_boot_id=BOOT, seq=902, txn_id=0x1A2B3C4D,
                  hold_us=1000, key=KEY)
    assert data.hex() == ACK_BODY_HEX + ACK_TAG_HEX
    assert hmac.new(KEY, bytes.fromhex(ACK_BODY_HEX), hashlib.sha256).hexdigest() == ACK_TAG_HEX
    dg = decode(data, key=KEY, require_auth=True)
    assert dg.message == Ack(6250) and dg.msg_type is MsgType.ACK and not dg.is_request and dg.hold_us == 1000


# docs/protocol.md §9: the controller invites UE 2 into joint adaptation 12 (seq 904), and UE 2
# answers 42 ms later, having joined with its own adaptation 8 (seq 44), by hand field by field.
INVITE_BODY_HEX = (
    "5254" "03" "42" "01" "01"  # magic, version 3, INVITE, role CONTROLLER, flags AUTH
    "0000"  # instance 0: the sender's (the controller's), not the invited UE's
    "00062927a0c5b2c0" "000629279e814800"  # boot_id (the controller's), peer_boot_id (UE 2's)
    "00000388" "5eed0001" "00000000"  # seq 904, txn_id, hold_us (a request)
    "0004" "0000000c"  # payload_len 4, adaptation 12
)
INVITE_TAG_HEX = "f7ea978b141fe0b311625cde50f7aaee303d293c22fcf43d1d0f71b81a264ce1"
INVITE_REPLY_BODY_HEX = (
    "5254" "03" "c2" "02" "01"  # magic, version 3, INVITE_REPLY, role UE, flags AUTH
    "0002"  # instance 2
    "000629279e814800" "00062927a0c5b2c0"  # boot_id (UE 2's), peer_boot_id (the controller's)
    "0000002c" "5eed0001" "0000a410"  # seq 44, the Invite's txn_id, hold_us 42000
    "0004" "00000008"  # payload_len 4, adaptation_id 8 (the UE's Trigger's)
)
INVITE_REPLY_TAG_HEX = "215fdb716e6e96ae82feb9331e4d43ac9eac2c262539d9c02acb96ad100de2cb"


def test_invite_golden_vectors():
    data = encode(Invite(12), role=Role.CONTROLLER, boot_id=CTL_BOOT, peer_boot_id=BOOT, seq=904, txn_id=0x5EED0001,
                  key=KEY)
    assert data.hex() == INVITE_BODY_HEX + INVITE_TAG_HEX
    assert hmac.new(KEY, bytes.fromhex(INVITE_BODY_HEX), hashlib.sha256).hexdigest() == INVITE_TAG_HEX
    dg = decode(data, key=KEY, require_auth=True)
    assert dg.message == Invite(12) and dg.is_request and dg.sender_role is Role.CONTROLLER
    reply = encode(InviteReply(8), role=Role.UE, boot_id=BOOT, peer_boot_id=CTL_BOOT, seq=44, txn_id=0x5EED0001,
                   hold_us=42000, key=KEY, instance=2)
    assert reply.hex() == INVITE_REPLY_BODY_HEX + INVITE_REPLY_TAG_HEX
    assert hmac.new(KEY, bytes.fromhex(INVITE_REPLY_BODY_HEX), hashlib.sha256).hexdigest() == INVITE_REPLY_TAG_HEX
    back = decode(reply, key=KEY, require_auth=True)
    assert back.message == InviteReply(8) and back.message.joined and back.instance == 2 and back.hold_us == 42000
    assert not InviteReply(0).joined  # 0: the UE will not join (its scan is over)


# docs/protocol.md §9: under the shared virtual clock UE 2 ends turn 17 (its next timer at 0.25 s,
# one message sent to the emulator, then one to the controller; its seq 45), and the emulator grants
# it turn 18, its timers at 0.25 s once 12 messages of the run have reached it (seq 310, 1.5 ms later).
EMU_BOOT = 1734100012345678  # 0x000629279F3DA94E, the emulator's
CLOCK_ASK_BODY_HEX = (
    "5254" "03" "43" "02" "01"  # magic, version 3, CLOCK_ASK, role UE, flags AUTH
    "0002"  # instance 2
    "000629279e814800" "000629279f3da94e"  # boot_id (UE 2's), peer_boot_id (the emulator's)
    "0000002d" "5eed0002" "00000000"  # seq 45, txn_id, hold_us (a request)
    "0018"  # payload_len 24
    "00000011" "3fd0000000000000" "00"  # turn 17, timer_s 0.25, stopped 0
    "02" "00" "00000001" "01" "00000001"  # 2 pairs: 1 to the emulator (0), then 1 to the controller (1)
)
CLOCK_ASK_TAG_HEX = "0591b2b865cd14c5798f5b6b30571c168de426e3b28ef7cecb060d94ed249827"
CLOCK_GRANT_BODY_HEX = (
    "5254" "03" "c3" "03" "01"  # magic, version 3, CLOCK_GRANT, role EMULATOR, flags AUTH
    "0000"  # instance 0
    "000629279f3da94e" "000629279e814800"  # boot_id (the emulator's), peer_boot_id (UE 2's)
    "00000136" "5eed0002" "000005dc"  # seq 310, the ClockAsk's txn_id, hold_us 1500
    "001d"  # payload_len 29
    "00000012" "02" "3fd0000000000000" "0000000c" "ff"  # turn 18, step TIMER, now_s 0.25, expect 12, no peer
    "02" "01" "00000002" "03" "00000001"  # order: 2 runs, 2 from the controller (1), then 1 from UE 1 (3)
)
CLOCK_GRANT_TAG_HEX = "823feb068356dc76378eefa5fd584ad1a28dd5f66f48fc9df16e644e07155ddc"


def test_clock_golden_vectors():
    from ris_core.net.protocol import ClockAsk, ClockGrant, ClockStep

    ask = ClockAsk(17, 0.25, 0, ((0, 1), (1, 1)))
    data = encode(ask, role=Role.UE, boot_id=BOOT, peer_boot_id=EMU_BOOT, seq=45, txn_id=0x5EED0002, key=KEY,
                  instance=2)
    assert data.hex() == CLOCK_ASK_BODY_HEX + CLOCK_ASK_TAG_HEX
    assert hmac.new(KEY, bytes.fromhex(CLOCK_ASK_BODY_HEX), hashlib.sha256).hexdigest() == CLOCK_ASK_TAG_HEX
    dg = decode(data, key=KEY, require_auth=True)
    assert dg.message == ask and dg.is_request and dg.instance == 2 and dg.message.sent == ((0, 1), (1, 1))
    grant = ClockGrant(18, ClockStep.TIMER, 0.25, 12, 255, ((1, 2), (3, 1)))
    reply = encode(grant, role=Role.EMULATOR, boot_id=EMU_BOOT, peer_boot_id=BOOT, seq=310, txn_id=0x5EED0002,
                   hold_us=1500, key=KEY)
    assert reply.hex() == CLOCK_GRANT_BODY_HEX + CLOCK_GRANT_TAG_HEX
    assert hmac.new(KEY, bytes.fromhex(CLOCK_GRANT_BODY_HEX), hashlib.sha256).hexdigest() == CLOCK_GRANT_TAG_HEX
    back = decode(reply, key=KEY, require_auth=True)
    assert back.message == grant and back.message.step is ClockStep.TIMER and not back.is_request
    none = ClockAsk(0, float("nan"), 0, ())  # a daemon joining: no timer (NaN), nothing sent
    assert decode(encode(none, role=Role.CONTROLLER, boot_id=CTL_BOOT, seq=1, txn_id=1)).message == none


@pytest.mark.parametrize("bad", [dict(sent=((1, 1), (1, 2))), dict(stopped=3), dict(timer_s=float("inf")),
                                 dict(sent=((256, 1),))])
def test_a_bad_clock_ask_is_refused_at_construction(bad):
    from ris_core.net.protocol import ClockAsk, LocalProtocolError

    fields = dict(turn=1, timer_s=0.5, stopped=0, sent=()) | bad
    with pytest.raises(LocalProtocolError):
        ClockAsk(**fields)


def test_only_the_emulator_grants_turns():
    from ris_core.net.protocol import MAX_SERVICE_S, REPLY_TYPES, SENDERS

    assert SENDERS[MsgType.CLOCK_ASK] == {Role.CONTROLLER, Role.UE} and SENDERS[MsgType.CLOCK_GRANT] == {Role.EMULATOR}
    assert REPLY_TYPES[MsgType.CLOCK_ASK] == {MsgType.CLOCK_GRANT, MsgType.NACK}
    assert MAX_SERVICE_S[MsgType.CLOCK_ASK] == 0.0  # never acknowledged: held until the daemon's turn


def test_only_the_controller_invites_and_only_a_ue_answers():
    from ris_core.net.protocol import MAX_SERVICE_S, REPLY_TYPES, SENDERS

    assert SENDERS[MsgType.INVITE] == {Role.CONTROLLER} and SENDERS[MsgType.INVITE_REPLY] == {Role.UE}
    assert REPLY_TYPES[MsgType.INVITE] == {MsgType.INVITE_REPLY, MsgType.NACK}
    assert MsgType.INVITE.is_request and not MsgType.INVITE_REPLY.is_request
    assert MAX_SERVICE_S[MsgType.INVITE] > 0  # the UE holds it until its hold tick: acknowledged, not resent


def test_a_version_2_datagram_is_refused_naming_both_versions():
    v2 = bytes.fromhex("525402410201000629279e81480000062927a0c5b2c00000002a1a2b3c4d00000000000700000007000301")
    with pytest.raises(WrongVersion, match=r"^peer speaks protocol v2, this is v3$") as exc:
        decode(v2)
    assert exc.value.version == 2 and isinstance(exc.value, ProtocolError)
    with pytest.raises(WrongVersion):
        decode(v2[:3])  # even cut short right after the version byte


@pytest.mark.parametrize("instance", [-1, 0x10000, 1.5])
def test_instance_is_a_u16(instance):
    with pytest.raises(ProtocolError):
        enc(Hello(), instance=instance)
    assert decode(enc(Hello(), instance=0xFFFF)).instance == 0xFFFF


def test_feedback_golden_vector_without_auth():
    msg = Feedback(7, 3, False, True)
    data = encode(msg, role=Role.UE, boot_id=BOOT, peer_boot_id=CTL_BOOT, seq=42, txn_id=0x1A2B3C4D)
    expected = bytearray.fromhex(FEEDBACK_BODY_HEX)
    expected[5] = 0x00  # no AUTH flag (instance 0 too)
    expected[6:8] = b"\x00\x00"
    expected[-1] = 0x02  # above_threshold only
    assert data == bytes(expected)
    assert decode(data).message == Feedback(7, 3, False, True)


def test_apply_bitmap_is_msb_first_element0_first():
    states = [1, 0, 1, 1, 0, 0, 0, 1, 1, 1]
    data = enc(Apply(9, np.array(states, dtype=np.uint8)))
    payload = data[HEADER_SIZE:]
    # config_id, n_elements=10, bits=1, then 0b10110001, 0b11000000 (padding zero)
    assert payload == bytes.fromhex("00000009" "000a" "01" "b1" "c0")
    assert np.array_equal(decode(data).message.states, states)


def test_apply_multibit_packing():
    # 3 elements of 4 bits: 0xA, 0x3, 0xF -> a3 f0
    # 3 elements of 3 bits: 5, 2, 7 -> 101 010 111 -> 0xab 0x80
    p4 = enc(Apply(1, [10, 3, 15], 4))[HEADER_SIZE:]
    assert p4[7:] == bytes.fromhex("a3f0")
    p3 = enc(Applied(1, [5, 2, 7], 3))[HEADER_SIZE:]
    assert p3[7:] == bytes.fromhex("ab80")
    assert decode(enc(Applied(1, [5, 2, 7], 3))).message == Applied(1, [5, 2, 7], 3)


def test_apply_16384_one_bit_elements_fit():
    rng = np.random.default_rng(1)
    states = rng.integers(0, 2, 16384, dtype=np.uint8)
    data = enc(Apply(3, states), key=KEY)
    assert len(data) == HEADER_SIZE + 7 + 2048 + 32
    assert decode(data, key=KEY).message == Apply(3, states)


def test_oversized_encode_refused():
    with pytest.raises(ProtocolError):
        enc(Apply(1, np.zeros(20000, dtype=np.uint8), 4))  # 10 kB of states


def test_decode_refuses_more_than_max_datagram():
    with pytest.raises(ProtocolError):
        decode(b"RT" + bytes(MAX_DATAGRAM))


def test_message_equality_and_immutability():
    a = Apply(1, [0, 1, 1])
    assert a == Apply(1, np.array([0, 1, 1]))
    assert a != Apply(1, [0, 1, 0])
    assert a != Applied(1, [0, 1, 1])
    assert hash(a) == hash(Apply(1, [0, 1, 1]))
    with pytest.raises(ValueError):
        a.states[0] = 1
    with pytest.raises(AttributeError):
        a.config_id = 2  # type: ignore[misc]
    nan = Readings(1, 2, (-70.0,))
    assert nan == Readings(1, 2, (-70.0,), float("nan"))
    assert nan != Readings(1, 2, (-70.0,), -70.0)


def test_readings_survive_the_wire_bit_for_bit():
    # float64 on the wire: the UE decides on exactly the value the sounder produced
    r = Readings(1, 2, (0.1, -65.123456789012345), -64.98765432109876)
    back = decode(enc(r)).message
    assert back == r and back.readings_dbm == (0.1, -65.123456789012345) and back.truth_dbm == -64.98765432109876


@pytest.mark.parametrize(
    "factory",
    [
        lambda: Apply(1, []),
        lambda: Apply(1, [2]),  # not a 1-bit state
        lambda: Apply(1, [16], 4),
        lambda: Apply(1, [0], 5),
        lambda: Apply(1, [0.5]),
        lambda: Apply(1, [[0, 1]]),
        lambda: Apply(-1, [0]),
        lambda: Apply(2**32, [0]),
        lambda: Measure(1, 1, 0),
        lambda: Measure(1, 1, MAX_READINGS + 1),
        lambda: Readings(1, 1, ()),
        lambda: Readings(1, 1, (math.nan,)),
        lambda: Readings(1, 1, (-math.inf,)),
        lambda: Readings(1, 1, (1.0,), math.inf),
        lambda: Move(1, (0.0, math.inf, 0.0)),
        lambda: Move(1, (0.0, 0.0)),
        lambda: TrialReady(1, 0),
        lambda: TrialReady(1, 1, "x" * 33),
        lambda: TrialReady(1, 1, "é"),
        lambda: TrialReady(1, 1, "a\nb"),
        lambda: Feedback(1, 1, 1),  # type: ignore[arg-type]
        lambda: Finished(1, 1, 9),
        lambda: StatusReply({"x": math.nan}),
        lambda: StatusReply({1: 2}),  # type: ignore[dict-item]
        lambda: Nack(256),
        lambda: Trigger(True),  # type: ignore[arg-type]
    ],
)
def test_constructors_validate(factory):
    with pytest.raises((ValueError, TypeError)):
        factory()


def test_nack_text_cut_to_255_bytes_on_a_character_boundary():
    n = Nack(NackCode.BUSY, "é" * 200)  # 400 bytes of UTF-8
    assert len(n.text.encode()) == 254
    assert decode(enc(n)).message == n
    assert Nack(200).code == 200 and Nack(4).code is NackCode.BUSY


def test_status_reply_normalised_through_json():
    s = StatusReply({"counts": (1, 2), "nested": {"ok": True, "v": 1.5}, "s": "é"})
    assert s.json == {"counts": [1, 2], "nested": {"ok": True, "v": 1.5}, "s": "é"}
    assert decode(enc(s)).message == s


def body(msg_type: int, payload: bytes, *, flags=0, role=2, boot=BOOT, version=1, magic=b"RT"):
    head = struct.pack(
        ">2sBBBBQIIH", magic, version, msg_type, role, flags, boot, 1, 1, len(payload)
    )
    return head + payload


@pytest.mark.parametrize(
    "data",
    [
        b"",
        b"RT",
        body(0x40, struct.pack(">I", 1))[:-1],  # truncated payload
        body(0x40, struct.pack(">I", 1)) + b"\x00",  # trailing byte
        body(0x40, struct.pack(">I", 1), magic=b"RS"),
        body(0x40, struct.pack(">I", 1), version=2),
        body(0x40, struct.pack(">I", 1), flags=0x02),  # reserved flag
        body(0x40, struct.pack(">I", 1), role=0),
        body(0x40, struct.pack(">I", 1), role=6),
        body(0x40, struct.pack(">I", 1), boot=0),
        body(0x7E, b""),  # unknown type
        body(0x40, struct.pack(">H", 1)),  # Trigger payload too short
        body(0x41, struct.pack(">IHB", 1, 1, 0x04)),  # Feedback reserved bit
        body(0x41, struct.pack(">IHB", 1, 0, 0x01)),  # trial 0
        body(0xC1, struct.pack(">IHB", 1, 1, 0)),  # Finished reason 0
        body(0xC0, struct.pack(">IHB", 1, 1, 5) + b"abc"),  # label length lies
        body(0xC0, struct.pack(">IHB", 1, 1, 2) + b"\xff\xfe"),  # non-ASCII label
        body(0x10, struct.pack(">IHB", 1, 9, 1) + b"\xff\x40"),  # padding bit 9 set
        body(0x10, struct.pack(">IHB", 1, 9, 1) + b"\xff"),  # bitmap too short
        body(0x10, struct.pack(">IHB", 1, 0, 1)),  # zero elements
        body(0x10, struct.pack(">IHB", 1, 1, 0) + b"\x00"),  # 0 bits per element
        body(0x10, struct.pack(">IHB", 1, 1, 5) + b"\x00"),  # 5 bits per element
        body(0xA0, struct.pack(">IIfHf", 1, 1, 0.0, 1, math.nan)),  # NaN reading
        body(0xA0, struct.pack(">IIfHf", 1, 1, math.inf, 1, 1.0)),  # infinite truth
        body(0xA0, struct.pack(">IIfH", 1, 1, 0.0, 2) + struct.pack(">f", 1.0)),  # count lies
        body(0x30, struct.pack(">Iddd", 1, 0.0, math.nan, 0.0)),
        body(0x82, b"[1, 2]"),  # JSON not an object
        body(0x82, b'{"a": NaN}'),
        body(0x82, b'{"a": 1, "a": 2}'),
        body(0x82, b"\xef\xbb\xbf{}"),  # BOM
        body(0x82, b'{"a": "\xff"}'),  # bad UTF-8
        body(0x82, b"[" * 4000 + b"]" * 4000),  # deep nesting
        body(0x82, b'{"a": 1'),
        body(0xFF, struct.pack(">BB", 1, 3) + b"\xc3\x28\x41"),  # bad UTF-8 text
        body(0x01, b"\x00"),  # Hello with payload
    ],
)
def test_malformed_rejected_with_protocol_error_only(data):
    with pytest.raises(ProtocolError):
        decode(data)


def test_auth_rules():
    tagged = enc(Trigger(1), key=KEY)
    plain = enc(Trigger(1))
    assert decode(tagged, key=KEY).authenticated
    assert not decode(plain, key=KEY).authenticated  # accepted when auth is optional
    with pytest.raises(AuthenticationError):
        decode(plain, key=KEY, require_auth=True)
    with pytest.raises(AuthenticationError):
        decode(tagged, key=bytes(32))  # wrong key
    with pytest.raises(AuthenticationError):
        decode(tagged)  # tag present but we cannot check it
    flipped = bytearray(tagged)
    flipped[HEADER_SIZE] ^= 0x01  # change the payload, keep the tag
    with pytest.raises(AuthenticationError):
        decode(bytes(flipped), key=KEY)
    with pytest.raises(ProtocolError):
        decode(tagged[:-1], key=KEY)  # truncated tag is a length error


def test_auth_error_is_a_protocol_error():
    assert issubclass(AuthenticationError, ProtocolError)


@pytest.mark.parametrize(
    "kw", [dict(boot_id=0), dict(seq=-1), dict(txn_id=2**32), dict(role=9), dict(boot_id=2**64)]
)
def test_encode_header_validation(kw):
    with pytest.raises(ProtocolError):
        enc(Hello(), **kw)


def test_request_reply_bit():
    assert Trigger(1).is_request and Feedback(1, 1, False).is_request and StatusRequest().is_request
    assert not TrialReady(1, 1).is_request and not Finished(1, 1, FinishReason.BUDGET).is_request
    assert not Arrived(1, (0, 0, 0)).is_request and not Nack(1).is_request


def test_worked_examples_in_docs_decode_as_described():
    from pathlib import Path

    text = (Path(__file__).parent.parent / "docs" / "protocol.md").read_text()
    section = text.split("## 9. Worked example", 1)[1].split("## 10.", 1)[0]
    blocks = [b.strip().split("\n") for b in section.split("```")[1::2]]
    hexdigits = set("0123456789abcdef")
    one_line = ["".join(ls) for ls in blocks if all(set(ln) <= hexdigits for ln in ls)]
    assert len(one_line) == 8
    feedback, ack, reply, trigger, invite, joined, ask, grant = [decode(bytes.fromhex(h), key=KEY, require_auth=True)
                                                                 for h in one_line]
    assert feedback.message == Feedback(7, 3, True) and feedback.seq == 42 and feedback.instance == 2
    assert ack.message == Ack(6250) and ack.hold_us == 1000 and ack.seq == 902 and ack.instance == 0
    assert reply.message == TrialReady(7, 4, "G1_4") and reply.sender_role is Role.CONTROLLER
    assert reply.txn_id == ack.txn_id == feedback.txn_id == 0x1A2B3C4D and reply.seq == 903
    assert reply.boot_id == feedback.peer_boot_id == CTL_BOOT and reply.peer_boot_id == BOOT
    assert reply.hold_us == 6400  # the controller held the Feedback while the RIS switched
    assert trigger.message == Trigger(7) and trigger.boot_id == BOOT and trigger.peer_boot_id == CTL_BOOT
    assert trigger.instance == 2 and trigger.seq == 43
    assert one_line[0] == FEEDBACK_BODY_HEX + FEEDBACK_TAG_HEX and one_line[1] == ACK_BODY_HEX + ACK_TAG_HEX
    assert invite.message == Invite(12) and invite.sender_role is Role.CONTROLLER and invite.peer_boot_id == BOOT
    assert joined.message == InviteReply(8) and joined.txn_id == invite.txn_id and joined.instance == 2
    assert one_line[4:6] == [INVITE_BODY_HEX + INVITE_TAG_HEX, INVITE_REPLY_BODY_HEX + INVITE_REPLY_TAG_HEX]
    assert ask.message.turn == 17 and ask.message.sent == ((0, 1), (1, 1)) and ask.instance == 2
    assert grant.message.turn == 18 and grant.message.expect == 12 and grant.txn_id == ask.txn_id
    assert grant.hold_us == 1500 and grant.sender_role is Role.EMULATOR and grant.peer_boot_id == ask.boot_id
    assert one_line[6:] == [CLOCK_ASK_BODY_HEX + CLOCK_ASK_TAG_HEX, CLOCK_GRANT_BODY_HEX + CLOCK_GRANT_TAG_HEX]


def test_hold_us_is_a_replys_and_a_request_with_one_is_malformed():
    reply = encode(TrialReady(7, 4, "G1_4"), role=Role.CONTROLLER, boot_id=BOOT, seq=1, txn_id=5, hold_us=1850)
    assert decode(reply).hold_us == 1850
    request = bytearray(encode(Trigger(7), role=Role.UE, boot_id=BOOT, seq=1, txn_id=5))
    struct.pack_into(">I", request, 32, 1850)  # the header's hold_us
    with pytest.raises(ProtocolError, match="hold_us"):
        decode(bytes(request))
