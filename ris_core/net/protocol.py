"""Wire protocol of the testbed, version 3: one strict binary format for every UDP datagram (sans-IO).

Layout (big-endian; full byte tables in ``docs/protocol.md``)::

    0  magic "RT"       2    16 peer_boot_id u64  8
    2  version u8 = 3   1    24 seq          u32  4
    3  msg_type u8      1    28 txn_id       u32  4
    4  sender_role u8   1    32 hold_us      u32  4
    5  flags u8         1    36 payload_len  u16  2
    6  instance u16     2    38 payload      payload_len bytes
    8  boot_id u64      8    .. tag          32 bytes HMAC-SHA256(header+payload) if flags bit0

``instance`` tells processes of one role apart (which UE of several; 0 for a single one): replay
and boot state are kept per (role, instance). ``boot_id`` is the sender's boot; ``peer_boot_id`` is the *receiver's* boot as the sender knows it
(0: not known yet). A receiver refuses everything addressed to another of its lives, so datagrams
recorded before it restarted cannot act on it afterwards (docs/protocol.md §5, like DTLS epochs).
``hold_us`` is, in a reply, how long the server held the request before answering (QUIC's ack
delay): the requester takes it out of its round-trip samples, so a Feedback that waits for the
RIS to switch does not make every later retransmission wait as long.

A datagram of another version raises :class:`WrongVersion` (a RemoteProtocolError naming both
versions), so a daemon can say in one line that its peer speaks another protocol.

Bit 7 of ``msg_type`` marks a reply. The messages, their payloads and who may send them are a
table (:mod:`ris_core.net.wire.messages`, built from the field codecs of :mod:`ris_core.net.wire.fields`);
this module adds the header. :func:`encode` turns a message into bytes and raises
:class:`~ris_core.errors.LocalProtocolError` for what we may not send; :func:`decode` turns bytes
into a :class:`Datagram` or raises :class:`~ris_core.errors.RemoteProtocolError` (and nothing
else) for anything that is not a perfectly formed datagram: this is the boundary where untrusted
bytes enter every daemon. Message constructors raise LocalProtocolError for bad arguments.
"""

from __future__ import annotations

import struct
from typing import NamedTuple

from ris_core.net.auth import TAG_SIZE, AuthenticationError, compute_tag, verify_tag
from ris_core.errors import LocalProtocolError, ProtocolError, RemoteProtocolError
from ris_core.net.wire.fields import pack_states, unpack_states
from ris_core.net.wire.messages import (
    EPHEMERAL_ROLES, EXPERIMENT_SECTIONS, FEEDBACK_ABOVE_THRESHOLD, FEEDBACK_WORSE, MAX_BITS_PER_ELEMENT, MAX_DATAGRAM,
    MAX_LABEL_BYTES, MAX_NACK_TEXT_BYTES, MAX_READINGS, MAX_SERVICE_S, MESSAGE_CLASSES, REPLY_BIT, REPLY_TYPES,
    REQUEST_TYPES, SENDERS, Ack, Applied, Apply, Arrived, ClockAsk, ClockGrant, ClockStep, Feedback, Finished, FinishReason, Hello, HelloReply,
    Invite, InviteReply, Measure, Message, Move, MsgType, Nack, NackCode,
    Readings, Role, RunStarted, StartRun, StatusReply, StatusRequest, Telemetry, TrialReady, Trigger,
)
from ris_core.net.wire.messages import HEADER_SIZE as _HEADER_SIZE
from ris_core.net.wire.fields import uint as _uint

__all__ = [
    "MAGIC", "VERSION", "HEADER_SIZE", "TAG_SIZE", "MAX_DATAGRAM", "MAX_READINGS", "MAX_LABEL_BYTES",
    "MAX_NACK_TEXT_BYTES", "MAX_BITS_PER_ELEMENT", "FLAG_AUTH", "FEEDBACK_WORSE", "FEEDBACK_ABOVE_THRESHOLD",
    "REPLY_BIT", "UNKNOWN_BOOT", "EXPERIMENT_SECTIONS", "Role", "EPHEMERAL_ROLES", "MsgType", "FinishReason", "NackCode",
    "Message", "Apply", "Applied", "Measure", "Readings", "Move", "Arrived", "Trigger", "TrialReady",
    "Feedback", "Finished", "StartRun", "RunStarted", "StatusRequest", "StatusReply", "Telemetry", "Nack",
    "Hello", "HelloReply", "Invite", "InviteReply", "ClockAsk", "ClockGrant", "ClockStep", "Ack", "Datagram", "REPLY_TYPES", "REQUEST_TYPES", "SENDERS",
    "MESSAGE_CLASSES",
    "MAX_SERVICE_S", "MAX_INSTANCE", "encode", "frame", "decode", "pack_states",
    "unpack_states", "AuthenticationError", "ProtocolError", "LocalProtocolError", "RemoteProtocolError",
    "WrongVersion",
]

MAGIC = b"RT"
VERSION = 3
_HEADER = struct.Struct(">2sBBBBHQQIIIH")
HEADER_SIZE = _HEADER.size  # 38
assert HEADER_SIZE == _HEADER_SIZE and TAG_SIZE == 32  # MAX_READINGS is computed with these
FLAG_AUTH = 0x01
_FLAGS_KNOWN = FLAG_AUTH
UNKNOWN_BOOT = 0  # peer_boot_id of a sender that has not heard from the receiver yet
MAX_INSTANCE = 0xFFFF


class WrongVersion(RemoteProtocolError):
    """A datagram of another protocol version: ``version`` is the peer's."""

    def __init__(self, version: int) -> None:
        super().__init__(f"peer speaks protocol v{version}, this is v{VERSION}")
        self.version = version

_U32, _U64 = 0xFFFF_FFFF, 0xFFFF_FFFF_FFFF_FFFF
_ROLE_BY_VALUE: dict[int, Role] = {int(r): r for r in Role}


class Datagram(NamedTuple):
    """A decoded datagram: the header fields and the message.

    ``authenticated`` is True when the datagram carried a tag that verified under the key.
    """

    version: int
    msg_type: MsgType
    sender_role: Role
    flags: int
    boot_id: int
    peer_boot_id: int
    seq: int
    txn_id: int
    hold_us: int
    message: Message
    authenticated: bool = False
    instance: int = 0  # last, so positional construction of a v2-shaped record still works

    @property
    def is_request(self) -> bool:
        return self.msg_type.is_request


_MESSAGE_CLASS_SET: frozenset[type[Message]] = frozenset(MESSAGE_CLASSES.values())
_DECODERS = {int(t): (t, cls.decode_payload) for t, cls in MESSAGE_CLASSES.items()}


def encode(msg: Message, *, role: Role | int, boot_id: int, seq: int, txn_id: int, peer_boot_id: int = UNKNOWN_BOOT,
           hold_us: int = 0, key: bytes | None = None, instance: int = 0) -> bytes:
    """Encode ``msg`` as one datagram; with ``key`` the AUTH flag is set and a tag appended.

    Raises :class:`LocalProtocolError` if a header field is out of range or the datagram would
    exceed :data:`MAX_DATAGRAM` bytes.
    """
    # The message was validated when it was constructed (or decoded); only the header is checked.
    if type(msg) not in _MESSAGE_CLASS_SET:
        raise LocalProtocolError(f"not a protocol message: {type(msg).__name__}")
    try:
        sender = _ROLE_BY_VALUE.get(role)
    except TypeError:  # unhashable
        sender = None
    if sender is None:
        raise LocalProtocolError(f"cannot encode header: {role!r} is not a valid Role")
    try:
        boot_id = _uint("boot_id", boot_id, _U64, 1)
        peer_boot_id = _uint("peer_boot_id", peer_boot_id, _U64)
        seq = _uint("seq", seq, _U32)
        txn_id = _uint("txn_id", txn_id, _U32)
        hold_us = _uint("hold_us", hold_us, _U32)
        instance = _uint("instance", instance, MAX_INSTANCE)
    except (ValueError, TypeError) as exc:
        raise LocalProtocolError(f"cannot encode header: {exc}") from None
    if key is not None and not key:
        raise LocalProtocolError("empty key")
    return frame(msg, sender, boot_id, peer_boot_id, seq, txn_id, hold_us, key, instance)


def frame(msg: Message, role: Role, boot_id: int, peer_boot_id: int, seq: int, txn_id: int, hold_us: int,
          key: bytes | None, instance: int = 0) -> bytes:
    """:func:`encode` for a caller whose header fields are its own and in range (an endpoint's
    counters, a txn_id it read from a datagram): only the size limit is checked. It exists for the
    endpoint core, which frames every datagram of the loop."""
    payload = msg.encode_payload()
    flags = 0 if key is None else FLAG_AUTH
    total = HEADER_SIZE + len(payload) + (0 if key is None else TAG_SIZE)
    if total > MAX_DATAGRAM:
        raise LocalProtocolError(f"{msg.MSG_TYPE.name} needs {total} bytes, more than the {MAX_DATAGRAM}-byte limit")
    data = _HEADER.pack(MAGIC, VERSION, msg.MSG_TYPE, role, flags, instance, boot_id, peer_boot_id, seq, txn_id,
                        hold_us, len(payload)) + payload
    if key is not None:
        data += compute_tag(key, data)
    return data


# What a malformed payload can make a parser raise; everything listed becomes RemoteProtocolError.
_PARSE_ERRORS = (struct.error, ValueError, TypeError, OverflowError, IndexError, KeyError, RecursionError)
_new_datagram = tuple.__new__


def decode(data: bytes, *, key: bytes | None = None, require_auth: bool = False) -> Datagram:
    """Decode one datagram; raise :class:`RemoteProtocolError` for anything malformed.

    With ``key``, a tagged datagram is verified (wrong tag -> :class:`AuthenticationError`); an
    untagged one is accepted only if not ``require_auth``. Without ``key``, a tagged datagram
    cannot be verified and is rejected. The payload is parsed only after the tag verified.
    """
    if require_auth and key is None:
        raise ValueError("require_auth needs a key")
    if type(data) is not bytes:
        data = bytes(data)
    if len(data) > MAX_DATAGRAM:
        raise RemoteProtocolError(f"datagram of {len(data)} bytes exceeds {MAX_DATAGRAM}")
    # magic and version first: a v2 datagram (36-byte header) is refused as another version, not as short
    if data[:2] != MAGIC:
        raise RemoteProtocolError("bad magic")
    if len(data) > 2 and data[2] != VERSION:
        raise WrongVersion(data[2])
    if len(data) < HEADER_SIZE:
        raise RemoteProtocolError(f"datagram of {len(data)} bytes is shorter than the header")
    (_, _, msg_type, role, flags, instance, boot_id, peer_boot_id, seq, txn_id, hold_us,
     plen) = _HEADER.unpack_from(data)
    if flags & ~_FLAGS_KNOWN:
        raise RemoteProtocolError(f"reserved flag bits set (0x{flags:02x})")
    tagged = bool(flags & FLAG_AUTH)
    body_end = HEADER_SIZE + plen
    if len(data) != body_end + (TAG_SIZE if tagged else 0):
        raise RemoteProtocolError(
            f"length mismatch: {len(data)} bytes, header says {body_end + (TAG_SIZE if tagged else 0)}")
    if tagged:
        if key is None:
            raise AuthenticationError("tagged datagram but no key configured")
        if not verify_tag(key, data[:body_end], data[body_end:]):
            raise AuthenticationError("bad authentication tag")
    elif require_auth:
        raise AuthenticationError("datagram is not authenticated")
    entry = _DECODERS.get(msg_type)
    if entry is None:
        raise RemoteProtocolError(f"unknown message type 0x{msg_type:02x}")
    if hold_us and not msg_type & REPLY_BIT:
        raise RemoteProtocolError("hold_us is set in a request")  # one encoding per message value
    sender = _ROLE_BY_VALUE.get(role)
    if sender is None:
        raise RemoteProtocolError(f"unknown sender role {role}")
    if boot_id == 0:
        raise RemoteProtocolError("boot_id must be non-zero")
    mtype, decode_payload = entry
    try:
        message = decode_payload(data[HEADER_SIZE:body_end])
    except _PARSE_ERRORS as exc:
        raise RemoteProtocolError(f"{mtype.name}: malformed payload ({exc})") from None
    return _new_datagram(Datagram, (VERSION, mtype, sender, flags, boot_id, peer_boot_id, seq, txn_id, hold_us,
                                    message, tagged, instance))
