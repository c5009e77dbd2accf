"""Wire protocol of the testbed, version 2: one strict binary format for every UDP datagram (sans-IO).

Layout (big-endian; full byte tables in ``docs/protocol.md``)::

    0  magic "RT"       2    14 peer_boot_id u64  8
    2  version u8 = 2   1    22 seq          u32  4
    3  msg_type u8      1    26 txn_id       u32  4
    4  sender_role u8   1    30 hold_us      u32  4
    5  flags u8         1    34 payload_len  u16  2
    6  boot_id u64      8    36 payload      payload_len bytes
                             .. tag          32 bytes HMAC-SHA256(header+payload) if flags bit0

``boot_id`` is the sender's boot; ``peer_boot_id`` is the *receiver's* boot as the sender knows it
(0: not known yet). A receiver refuses everything addressed to another of its lives, so datagrams
recorded before it restarted cannot act on it afterwards (docs/protocol.md §5, like DTLS epochs).
``hold_us`` is, in a reply, how long the server held the request before answering (QUIC's ack
delay): the requester takes it out of its round-trip samples, so a Feedback that waits for the
RIS to switch does not make every later retransmission wait as long.

Bit 7 of ``msg_type`` marks a reply. :func:`encode` turns a message into bytes; :func:`decode` turns
bytes into a :class:`Datagram` or raises :class:`~ris_core.errors.ProtocolError` (and nothing else)
for anything that is not a perfectly formed datagram: this is the boundary where untrusted bytes
enter every daemon.

Messages are immutable values (tuples underneath: cheap to build, compared by type and content).
Their constructors validate every field and raise ``ValueError``/``TypeError`` for bad arguments
(a programming error on the sending side). The decoder validates the bytes itself (raising
``ProtocolError``) and then builds the message with ``_parsed=True``, the constructor's trusted
path (h11's pattern), which skips checks the parser has just made.
"""

from __future__ import annotations

import enum
import json as _json
import math
import operator
import struct
from collections.abc import Mapping
from typing import Any, ClassVar, Self

import numpy as np

from ris_core.auth import TAG_SIZE, AuthenticationError, compute_tag, verify_tag
from ris_core.errors import ProtocolError

__all__ = [
    "MAGIC", "VERSION", "HEADER_SIZE", "TAG_SIZE", "MAX_DATAGRAM", "MAX_READINGS", "MAX_LABEL_BYTES",
    "MAX_NACK_TEXT_BYTES", "MAX_BITS_PER_ELEMENT", "FLAG_AUTH", "FEEDBACK_WORSE", "FEEDBACK_ABOVE_THRESHOLD",
    "REPLY_BIT", "UNKNOWN_BOOT", "Role", "EPHEMERAL_ROLES", "MsgType", "FinishReason", "NackCode",
    "Message", "Apply", "Applied", "Measure", "Readings", "Move", "Arrived", "Trigger", "TrialReady",
    "Feedback", "Finished", "StartRun", "RunStarted", "StatusRequest", "StatusReply", "Telemetry", "Nack",
    "Hello", "HelloReply", "Datagram", "REPLY_TYPES", "REQUEST_TYPES", "MESSAGE_CLASSES", "encode", "frame", "decode",
    "AuthenticationError",
]

MAGIC = b"RT"
VERSION = 2
_HEADER = struct.Struct(">2sBBBBQQIIIH")
HEADER_SIZE = _HEADER.size  # 36
MAX_DATAGRAM = 8192  # whole datagram, header and tag included
FLAG_AUTH = 0x01
_FLAGS_KNOWN = FLAG_AUTH
REPLY_BIT = 0x80
UNKNOWN_BOOT = 0  # peer_boot_id of a sender that has not heard from the receiver yet

MAX_LABEL_BYTES = 32
MAX_NACK_TEXT_BYTES = 255
MAX_BITS_PER_ELEMENT = 4
# Readings payload = 26 fixed bytes + 8 per reading; must fit an authenticated datagram.
MAX_READINGS = (MAX_DATAGRAM - HEADER_SIZE - TAG_SIZE - 26) // 8  # 1012

_U8, _U16, _U32, _U64 = 0xFF, 0xFFFF, 0xFFFF_FFFF, 0xFFFF_FFFF_FFFF_FFFF


class Role(enum.IntEnum):
    """Who sent a datagram (header byte 4)."""

    CONTROLLER = 1
    UE = 2
    EMULATOR = 3  # one port serving the RIS, the power sounder and the positioner
    DEVICE = 4  # any other hardware bridge
    TOOL = 5  # short-lived command-line tools such as `ris-testbed status`
    MONITOR = 6  # a long-running observer (`ris-testbed watch`), fed by Telemetry


# Roles whose every run is a new process: a new boot of theirs is no peer restart.
# A restarted monitor is no event for the loop either (it only observes).
EPHEMERAL_ROLES = frozenset({Role.TOOL, Role.MONITOR})


class MsgType(enum.IntEnum):
    """Header byte 3. Requests have bit 7 clear; replies have it set."""

    HELLO = 0x01
    STATUS_REQUEST = 0x02
    START_RUN = 0x03
    APPLY = 0x10
    MEASURE = 0x20
    MOVE = 0x30
    TRIGGER = 0x40
    FEEDBACK = 0x41
    TELEMETRY = 0x50  # a notification: never answered, never retransmitted
    HELLO_REPLY = 0x81
    STATUS_REPLY = 0x82
    RUN_STARTED = 0x83
    APPLIED = 0x90
    READINGS = 0xA0
    ARRIVED = 0xB0
    TRIAL_READY = 0xC0
    FINISHED = 0xC1
    NACK = 0xFF

    @property
    def is_request(self) -> bool:
        """A request expects a reply (a notification does not)."""
        return not self & REPLY_BIT and self is not MsgType.TELEMETRY

    @property
    def is_notification(self) -> bool:
        return self is MsgType.TELEMETRY


REQUEST_TYPES = frozenset(t for t in MsgType if t.is_request)  # a set lookup per datagram, not a property


class FinishReason(enum.IntEnum):
    """Why an adaptation ended (:class:`Finished`)."""

    BUDGET = 1  # the maximum number of trials was used
    EARLY_STOP = 2  # the UE reported above-threshold power (optional early stop)
    ABORTED = 3  # superseded, peer restart, device failure...
    EXHAUSTED = 4  # the algorithm had nothing left to propose before the budget


class NackCode(enum.IntEnum):
    """Known :class:`Nack` codes. The wire carries any u8 so new codes do not break old peers."""

    BAD_REQUEST = 1  # well-formed but semantically invalid (e.g. wrong element count)
    UNKNOWN_ADAPTATION = 2  # feedback/trial for an adaptation the controller does not run
    STALE = 3  # feedback for a trial that is not the current one
    BUSY = 4  # cannot serve now (e.g. the RIS is not configured yet); retry later
    DEVICE_ERROR = 5  # the hardware behind the daemon failed
    UNSUPPORTED = 6  # this daemon does not serve this message type
    OUT_OF_RANGE = 7  # position outside the table, index out of range...
    INTERNAL = 8  # the handler raised
    WRONG_BOOT = 9  # addressed to another boot of this daemon: the Nack's header names the current one


# ---------------------------------------------------------------------------------------------
# field validation helpers (raise ValueError/TypeError; decode maps them to ProtocolError)

_ROLE_BY_VALUE: dict[int, Role] = {int(r): r for r in Role}
_FINISH_BY_VALUE: dict[int, FinishReason] = {int(r): r for r in FinishReason}
_NACK_BY_VALUE: dict[int, NackCode] = {int(c): c for c in NackCode}
_PRINTABLE_ASCII = bytes(range(0x20, 0x7F))  # " " .. "~"
_isfinite = math.isfinite


def _uint(name: str, value: Any, maximum: int, minimum: int = 0) -> int:
    if type(value) is int and minimum <= value <= maximum:
        return value
    if isinstance(value, bool):
        raise TypeError(f"{name} must be an integer, not bool")
    v = operator.index(value)  # rejects floats, accepts numpy integers
    if not minimum <= v <= maximum:
        raise ValueError(f"{name}={v} out of range [{minimum}, {maximum}]")
    return v


def _finite(name: str, value: Any) -> float:
    v = float(value)
    if not _isfinite(v):
        raise ValueError(f"{name} must be finite, got {v}")
    return v


def _finite_or_nan(name: str, value: Any) -> float:
    v = float(value)
    if math.isinf(v):
        raise ValueError(f"{name} must be finite or NaN, got {v}")
    return v


def _need(payload: bytes, size: int, what: str) -> None:
    if len(payload) != size:
        raise ProtocolError(f"{what}: payload is {len(payload)} bytes, expected {size}")


def _same_float(a: float, b: float) -> bool:
    return a == b or (a != a and b != b)  # NaN ("unknown") equals NaN


# ---------------------------------------------------------------------------------------------
# messages


class _Record(tuple):
    """An immutable value with named fields (``FIELDS``), compared by type and content."""

    __slots__ = ()
    FIELDS: ClassVar[tuple[str, ...]] = ()

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        for i, name in enumerate(cls.__dict__.get("FIELDS", ())):
            if name not in cls.__dict__:  # a class may define its own accessor
                setattr(cls, name, property(operator.itemgetter(i)))

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return tuple.__eq__(self, other)

    def __ne__(self, other: object) -> bool:
        eq = self.__eq__(other)
        return eq if eq is NotImplemented else not eq

    def __hash__(self) -> int:
        return hash((type(self).__name__, tuple.__hash__(self)))

    def __repr__(self) -> str:
        inner = ", ".join(f"{name}={getattr(self, name)!r}" for name in self.FIELDS)
        return f"{type(self).__name__}({inner})"

    def __reduce__(self) -> tuple:
        return _rebuild, (type(self), tuple(self))


def _rebuild(cls: type, values: tuple) -> Any:
    return tuple.__new__(cls, values)


class Message(_Record):
    """Base of every message. Subclasses set ``MSG_TYPE`` and implement the payload codec."""

    __slots__ = ()
    MSG_TYPE: ClassVar[MsgType]

    @property
    def is_request(self) -> bool:
        return self.MSG_TYPE.is_request

    def encode_payload(self) -> bytes:
        raise NotImplementedError

    @classmethod
    def decode_payload(cls, payload: bytes) -> Self:
        raise NotImplementedError


class _Empty(Message):
    __slots__ = ()

    def __new__(cls) -> Self:
        return tuple.__new__(cls, ())

    def encode_payload(self) -> bytes:
        return b""

    @classmethod
    def decode_payload(cls, payload: bytes) -> Self:
        _need(payload, 0, cls.__name__)
        return cls()


# --- RIS configurations --------------------------------------------------------------------------


def pack_states(states: np.ndarray, bits: int) -> bytes:
    """``bits`` bits per element, MSB first, element 0 first, zero padded to whole bytes."""
    if bits == 1:
        return np.packbits(states).tobytes()  # MSB first is packbits' default bit order
    shifts = np.arange(bits - 1, -1, -1, dtype=np.uint8)
    expanded = ((states[:, None] >> shifts) & 1).astype(np.uint8).ravel()
    return np.packbits(expanded, bitorder="big").tobytes()


def unpack_states(packed: bytes, n: int, bits: int) -> np.ndarray:
    """Read-only uint8 states from a bitmap of exactly ceil(n * bits / 8) bytes."""
    used = np.unpackbits(np.frombuffer(packed, dtype=np.uint8), count=n * bits, bitorder="big")
    if bits == 1:
        states = used
    else:
        # Each row of `bits` bits packs into the top of one byte; shift it down to the value.
        states = (np.packbits(used.reshape(n, bits), axis=1, bitorder="big") >> (8 - bits)).ravel()
    states.setflags(write=False)
    return states


def _check_states(states: Any, bits: int) -> tuple[int, bytes]:
    """(n, packed) of a configuration given as an array of alphabet indices."""
    arr = np.asarray(states)
    if arr.ndim != 1:
        raise ValueError(f"states must be one-dimensional, got shape {arr.shape}")
    if arr.dtype.kind == "b":
        arr = arr.astype(np.uint8)
    elif arr.size and arr.dtype.kind not in "iu":
        raise TypeError(f"states must be integers, got dtype {arr.dtype}")
    if not 1 <= arr.size <= _U16:
        raise ValueError(f"n_elements={arr.size} out of range [1, {_U16}]")
    if arr.min() < 0 or arr.max() >= (1 << bits):
        raise ValueError(f"states must be in [0, {(1 << bits) - 1}] for {bits} bit(s)")
    return int(arr.size), pack_states(arr.astype(np.uint8, copy=False), bits)


_STATES_HEAD = struct.Struct(">HB")  # n_elements, bits_per_element


def _decode_states(payload: bytes, offset: int, what: str, *, optional: bool = False) -> tuple[int, int, bytes]:
    """(n, bits, packed) of the configuration at ``payload[offset:]``, which it must fill exactly.
    With ``optional`` n = 0 means "no configuration" (bits 0, nothing after)."""
    if len(payload) < offset + _STATES_HEAD.size:
        raise ProtocolError(f"{what}: payload too short")
    n, bits = _STATES_HEAD.unpack_from(payload, offset)
    packed = payload[offset + _STATES_HEAD.size:]
    if n == 0 and optional:
        if bits or packed:
            raise ProtocolError(f"{what}: an absent configuration has bits or states")
        return 0, 0, b""
    if n == 0:
        raise ProtocolError(f"{what}: n_elements=0")
    if not 1 <= bits <= MAX_BITS_PER_ELEMENT:
        raise ProtocolError(f"{what}: bits_per_element={bits}")
    if len(packed) != (n * bits + 7) // 8:
        raise ProtocolError(f"{what} states: {len(packed)} bytes, expected {(n * bits + 7) // 8}")
    pad = 8 * len(packed) - n * bits
    if pad and packed[-1] & ((1 << pad) - 1):
        raise ProtocolError(f"{what}: non-zero padding bits after the last element state")
    return n, bits, packed


def _states_payload(n: int, bits: int, packed: bytes) -> bytes:
    return _STATES_HEAD.pack(n, bits) + packed


class _StatesMessage(Message):
    """Shared body of :class:`Apply` and :class:`Applied`: configuration ``config_id``.

    The configuration is kept as it goes on the wire (``packed_states``: ``bits_per_element``
    bits per element, MSB first, element 0 first, zero padded); ``states`` unpacks it (a
    read-only uint8 array of alphabet indices in layout order).
    """

    __slots__ = ()
    FIELDS = ("config_id", "n_elements", "bits_per_element", "packed_states")
    _HEAD = struct.Struct(">I")

    def __new__(cls, config_id: int, states: Any = None, bits_per_element: int = 1, *,
                packed: bytes | None = None, n_elements: int | None = None, _parsed: bool = False) -> Self:
        if _parsed:
            return tuple.__new__(cls, (config_id, n_elements, bits_per_element, packed))
        config_id = _uint("config_id", config_id, _U32)
        bits = _uint("bits_per_element", bits_per_element, MAX_BITS_PER_ELEMENT, 1)
        if packed is not None:
            n = _uint("n_elements", n_elements, _U16, 1)
            payload = _states_payload(n, bits, bytes(packed))
            try:
                _decode_states(payload, 0, cls.__name__)
            except ProtocolError as exc:
                raise ValueError(str(exc)) from None
            return tuple.__new__(cls, (config_id, n, bits, bytes(packed)))
        n, packed = _check_states(states, bits)
        return tuple.__new__(cls, (config_id, n, bits, packed))

    @property
    def states(self) -> np.ndarray:
        return unpack_states(self[3], self[1], self[2])

    @classmethod
    def echo(cls, other: "_StatesMessage") -> Self:
        """This message type with ``other``'s config_id and configuration (the Applied of an Apply)."""
        return tuple.__new__(cls, tuple(other))

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(config_id={self.config_id}, n_elements={self.n_elements}, "
                f"bits_per_element={self.bits_per_element})")

    def encode_payload(self) -> bytes:
        return self._HEAD.pack(self[0]) + _states_payload(self[1], self[2], self[3])

    @classmethod
    def decode_payload(cls, payload: bytes) -> Self:
        if len(payload) < cls._HEAD.size:
            raise ProtocolError(f"{cls.__name__}: payload too short")
        (config_id,) = cls._HEAD.unpack_from(payload)
        n, bits, packed = _decode_states(payload, cls._HEAD.size, cls.__name__)
        return cls(config_id, bits_per_element=bits, packed=packed, n_elements=n, _parsed=True)


class Apply(_StatesMessage):
    """Controller -> RIS: show configuration ``config_id``. Reply: :class:`Applied`."""

    __slots__ = ()
    MSG_TYPE: ClassVar[MsgType] = MsgType.APPLY


class Applied(_StatesMessage):
    """RIS -> controller: the configuration now shown (echo of what the RIS displays)."""

    __slots__ = ()
    MSG_TYPE: ClassVar[MsgType] = MsgType.APPLIED


# --- the sounder and the positioner ---------------------------------------------------------------

_MEASURE = struct.Struct(">IIH")


class Measure(Message):
    """UE -> sounder: take ``n_readings`` power readings now. Reply: :class:`Readings`."""

    __slots__ = ()
    MSG_TYPE: ClassVar[MsgType] = MsgType.MEASURE
    FIELDS = ("position_index", "measurement_index", "n_readings")

    def __new__(cls, position_index: int, measurement_index: int, n_readings: int = 1, *,
                _parsed: bool = False) -> Self:
        if not _parsed:
            position_index = _uint("position_index", position_index, _U32)
            measurement_index = _uint("measurement_index", measurement_index, _U32)
            n_readings = _uint("n_readings", n_readings, MAX_READINGS, 1)
        return tuple.__new__(cls, (position_index, measurement_index, n_readings))

    def encode_payload(self) -> bytes:
        return _MEASURE.pack(*self)

    @classmethod
    def decode_payload(cls, payload: bytes) -> Self:
        _need(payload, _MEASURE.size, "Measure")
        pos, meas, n = _MEASURE.unpack(payload)
        if not 1 <= n <= MAX_READINGS:
            raise ProtocolError(f"Measure: n_readings={n} out of range [1, {MAX_READINGS}]")
        return cls(pos, meas, n, _parsed=True)


_READINGS_HEAD = struct.Struct(">IIddH")  # position, measurement, truth_dbm, time_s, n
_F64_STRUCTS: dict[int, struct.Struct] = {}  # n -> ">nd"; n is bounded by the datagram size


def _f64s(n: int) -> struct.Struct:
    st = _F64_STRUCTS.get(n)
    if st is None:
        st = _F64_STRUCTS[n] = struct.Struct(f">{n}d")
    return st


class Readings(Message):
    """Sounder -> UE: received power readings in dBm (float64 on the wire, finite).

    float64 rather than float32: a reading is what the UE's single-bit decision compares, so the
    UE must decide on exactly the number the sounder produced.

    ``truth_dbm`` is the emulator's noise-free model power (NaN = unknown, e.g. real hardware): it
    is recorded for evaluation and must never drive a decision. ``time_s`` is the instant the
    readings were taken on the sounder's clock (the emulator's emulated time; NaN = unknown).
    """

    __slots__ = ()
    MSG_TYPE: ClassVar[MsgType] = MsgType.READINGS
    FIELDS = ("position_index", "measurement_index", "readings_dbm", "truth_dbm", "time_s")

    def __new__(cls, position_index: int, measurement_index: int, readings_dbm: Any,
                truth_dbm: float = math.nan, time_s: float = math.nan, *, _parsed: bool = False) -> Self:
        if not _parsed:
            position_index = _uint("position_index", position_index, _U32)
            measurement_index = _uint("measurement_index", measurement_index, _U32)
            values = tuple(float(v) for v in np.asarray(readings_dbm, dtype=np.float64).ravel()) \
                if not isinstance(readings_dbm, (tuple, list)) else tuple(map(float, readings_dbm))
            if not 1 <= len(values) <= MAX_READINGS:
                raise ValueError(f"readings_dbm must hold 1..{MAX_READINGS} values")
            if not all(map(_isfinite, values)):
                raise ValueError("readings_dbm must be finite")
            readings_dbm = values
            truth_dbm = _finite_or_nan("truth_dbm", truth_dbm)
            time_s = _finite_or_nan("time_s", time_s)
        return tuple.__new__(cls, (position_index, measurement_index, readings_dbm, truth_dbm, time_s))

    def __eq__(self, other: object) -> bool:
        if type(other) is not Readings:
            return NotImplemented
        return (self[:3] == other[:3] and _same_float(self[3], other[3]) and _same_float(self[4], other[4]))

    def __hash__(self) -> int:
        def key(x: float) -> float | None:
            return None if x != x else x
        return hash(("Readings", self[:3], key(self[3]), key(self[4])))

    def encode_payload(self) -> bytes:
        pos, meas, values, truth, time_s = self
        return _READINGS_HEAD.pack(pos, meas, truth, time_s, len(values)) + _f64s(len(values)).pack(*values)

    @classmethod
    def decode_payload(cls, payload: bytes) -> Self:
        head = _READINGS_HEAD.size
        if len(payload) < head:
            raise ProtocolError("Readings: payload too short")
        pos, meas, truth, time_s, n = _READINGS_HEAD.unpack_from(payload)
        if len(payload) != head + 8 * n:
            raise ProtocolError(f"Readings values: payload is {len(payload) - head} bytes, expected {8 * n}")
        if math.isinf(truth) or math.isinf(time_s):
            raise ProtocolError("Readings: truth_dbm or time_s is infinite")
        if not 1 <= n <= MAX_READINGS:
            raise ProtocolError(f"Readings: {n} readings, expected 1..{MAX_READINGS}")
        values = _f64s(n).unpack_from(payload, head)
        if not all(map(_isfinite, values)):
            raise ProtocolError("Readings: non-finite reading")
        return cls(pos, meas, values, truth, time_s, _parsed=True)


_MOVE = struct.Struct(">Iddd")
_ARRIVED = struct.Struct(">Idddd")


def _position(value: Any) -> tuple[float, float, float]:
    xyz = tuple(value)
    if len(xyz) != 3:
        raise ValueError(f"position_m must have 3 coordinates, got {len(xyz)}")
    return tuple(_finite("position_m", c) for c in xyz)  # type: ignore[return-value]


class Move(Message):
    """UE -> positioner: go to ``position_m`` (x, y, z in metres, float64). Reply: :class:`Arrived`."""

    __slots__ = ()
    MSG_TYPE: ClassVar[MsgType] = MsgType.MOVE
    FIELDS = ("position_index", "position_m")

    def __new__(cls, position_index: int, position_m: Any, *, _parsed: bool = False) -> Self:
        if not _parsed:
            position_index = _uint("position_index", position_index, _U32)
            position_m = _position(position_m)
        return tuple.__new__(cls, (position_index, position_m))

    def encode_payload(self) -> bytes:
        return _MOVE.pack(self[0], *self[1])

    @classmethod
    def decode_payload(cls, payload: bytes) -> Self:
        _need(payload, _MOVE.size, "Move")
        index, x, y, z = _MOVE.unpack(payload)
        if not (_isfinite(x) and _isfinite(y) and _isfinite(z)):
            raise ProtocolError("Move: non-finite coordinate")
        return cls(index, (x, y, z), _parsed=True)


class Arrived(Message):
    """Positioner -> UE: now at ``position_m`` (the position actually reached), at ``time_s`` on
    the positioner's clock (NaN = unknown)."""

    __slots__ = ()
    MSG_TYPE: ClassVar[MsgType] = MsgType.ARRIVED
    FIELDS = ("position_index", "position_m", "time_s")

    def __new__(cls, position_index: int, position_m: Any, time_s: float = math.nan, *,
                _parsed: bool = False) -> Self:
        if not _parsed:
            position_index = _uint("position_index", position_index, _U32)
            position_m = _position(position_m)
            time_s = _finite_or_nan("time_s", time_s)
        return tuple.__new__(cls, (position_index, position_m, time_s))

    def __eq__(self, other: object) -> bool:
        if type(other) is not Arrived:
            return NotImplemented
        return self[:2] == other[:2] and _same_float(self[2], other[2])

    def __hash__(self) -> int:
        return hash(("Arrived", self[:2]))

    def encode_payload(self) -> bytes:
        return _ARRIVED.pack(self[0], *self[1], self[2])

    @classmethod
    def decode_payload(cls, payload: bytes) -> Self:
        _need(payload, _ARRIVED.size, "Arrived")
        index, x, y, z, time_s = _ARRIVED.unpack(payload)
        if not (_isfinite(x) and _isfinite(y) and _isfinite(z)) or math.isinf(time_s):
            raise ProtocolError("Arrived: non-finite coordinate or infinite time")
        return cls(index, (x, y, z), time_s, _parsed=True)


# --- the feedback loop ----------------------------------------------------------------------------

_TRIGGER = struct.Struct(">I")


class Trigger(Message):
    """UE -> controller: "my power is below threshold, adapt". Carries no power and no position.

    Reply: :class:`TrialReady` for trial 1 (or :class:`Finished` / :class:`Nack`).
    """

    __slots__ = ()
    MSG_TYPE: ClassVar[MsgType] = MsgType.TRIGGER
    FIELDS = ("adaptation_id",)

    def __new__(cls, adaptation_id: int, *, _parsed: bool = False) -> Self:
        if not _parsed:
            adaptation_id = _uint("adaptation_id", adaptation_id, _U32)
        return tuple.__new__(cls, (adaptation_id,))

    def encode_payload(self) -> bytes:
        return _TRIGGER.pack(self[0])

    @classmethod
    def decode_payload(cls, payload: bytes) -> Self:
        _need(payload, _TRIGGER.size, "Trigger")
        return cls(_TRIGGER.unpack(payload)[0], _parsed=True)


_TRIAL_READY = struct.Struct(">IHB")


class TrialReady(Message):
    """Controller -> UE: trial ``trial`` (1-based) is applied on the RIS; measure now.

    ``label`` names the changed subgroup for logs (printable ASCII, at most 32 bytes, e.g. "G1_3").
    """

    __slots__ = ()
    MSG_TYPE: ClassVar[MsgType] = MsgType.TRIAL_READY
    FIELDS = ("adaptation_id", "trial", "label")

    def __new__(cls, adaptation_id: int, trial: int, label: str = "", *, _parsed: bool = False) -> Self:
        if not _parsed:
            adaptation_id = _uint("adaptation_id", adaptation_id, _U32)
            trial = _uint("trial", trial, _U16, 1)
            if not isinstance(label, str):
                raise TypeError("label must be str")
            # isascii and isprintable together are exactly " " <= c <= "~" for every character
            if len(label) > MAX_LABEL_BYTES or not (label.isascii() and label.isprintable()):
                raise ValueError(f"label must be printable ASCII of at most {MAX_LABEL_BYTES} bytes")
        return tuple.__new__(cls, (adaptation_id, trial, label))

    def encode_payload(self) -> bytes:
        label = self[2].encode("ascii")
        return _TRIAL_READY.pack(self[0], self[1], len(label)) + label

    @classmethod
    def decode_payload(cls, payload: bytes) -> Self:
        if len(payload) < _TRIAL_READY.size:
            raise ProtocolError("TrialReady: payload too short")
        adaptation_id, trial, n = _TRIAL_READY.unpack_from(payload)
        raw = payload[_TRIAL_READY.size:]
        _need(raw, n, "TrialReady label")
        if trial == 0:
            raise ProtocolError("TrialReady: trial=0 (trials are 1-based)")
        if n > MAX_LABEL_BYTES or raw.translate(None, _PRINTABLE_ASCII):
            raise ProtocolError(f"TrialReady: label must be printable ASCII of at most {MAX_LABEL_BYTES} bytes")
        return cls(adaptation_id, trial, raw.decode("ascii"), _parsed=True)


_FEEDBACK = struct.Struct(">IHB")
FEEDBACK_WORSE = 0x01
FEEDBACK_ABOVE_THRESHOLD = 0x02


class Feedback(Message):
    """UE -> controller: the single bit for trial ``trial``.

    ``worse`` is True when the power measured for this trial is below the power of the
    configuration kept so far (so the controller reverts). ``above_threshold`` is only read when
    the optional early stop is enabled. Reply: next :class:`TrialReady` or :class:`Finished`.
    """

    __slots__ = ()
    MSG_TYPE: ClassVar[MsgType] = MsgType.FEEDBACK
    FIELDS = ("adaptation_id", "trial", "worse", "above_threshold")

    def __new__(cls, adaptation_id: int, trial: int, worse: bool, above_threshold: bool = False, *,
                _parsed: bool = False) -> Self:
        if not _parsed:
            adaptation_id = _uint("adaptation_id", adaptation_id, _U32)
            trial = _uint("trial", trial, _U16, 1)
            for name, value in (("worse", worse), ("above_threshold", above_threshold)):
                if not isinstance(value, (bool, np.bool_)):
                    raise TypeError(f"{name} must be bool")
            worse, above_threshold = bool(worse), bool(above_threshold)
        return tuple.__new__(cls, (adaptation_id, trial, worse, above_threshold))

    def encode_payload(self) -> bytes:
        flags = (FEEDBACK_WORSE if self[2] else 0) | (FEEDBACK_ABOVE_THRESHOLD if self[3] else 0)
        return _FEEDBACK.pack(self[0], self[1], flags)

    @classmethod
    def decode_payload(cls, payload: bytes) -> Self:
        _need(payload, _FEEDBACK.size, "Feedback")
        adaptation_id, trial, flags = _FEEDBACK.unpack(payload)
        if flags & ~(FEEDBACK_WORSE | FEEDBACK_ABOVE_THRESHOLD):
            raise ProtocolError(f"Feedback: reserved flag bits set (0x{flags:02x})")
        if trial == 0:
            raise ProtocolError("Feedback: trial=0 (trials are 1-based)")
        return cls(adaptation_id, trial, bool(flags & FEEDBACK_WORSE), bool(flags & FEEDBACK_ABOVE_THRESHOLD),
                   _parsed=True)


class _WithConfiguration(Message):
    """A message that may carry a RIS configuration (``config_id`` and packed states; n = 0: none)."""

    __slots__ = ()

    @property
    def has_configuration(self) -> bool:
        return self[-2] > 0

    @property
    def states(self) -> np.ndarray | None:
        n, bits, packed = self[-2], self[-3], self[-1]
        return None if n == 0 else unpack_states(packed, n, bits)

    @staticmethod
    def _configuration(states: Any, bits: int) -> tuple[int, int, bytes]:
        if states is None:
            return 0, 0, b""
        bits = _uint("bits_per_element", bits, MAX_BITS_PER_ELEMENT, 1)
        n, packed = _check_states(states, bits)
        return bits, n, packed


_FINISHED = struct.Struct(">IHBI")


class Finished(_WithConfiguration):
    """Controller -> UE: the adaptation is over after ``trials`` trials; the kept configuration
    ``config_id`` is shown on the RIS, and carried here (``states``) so the UE can record it."""

    __slots__ = ()
    MSG_TYPE: ClassVar[MsgType] = MsgType.FINISHED
    FIELDS = ("adaptation_id", "trials", "reason", "config_id", "bits_per_element", "n_elements", "packed_states")

    def __new__(cls, adaptation_id: int, trials: int, reason: FinishReason, config_id: int = 0,
                states: Any = None, bits_per_element: int = 1, *, packed: bytes = b"", n_elements: int = 0,
                _parsed: bool = False) -> Self:
        if _parsed:
            return tuple.__new__(cls, (adaptation_id, trials, reason, config_id, bits_per_element, n_elements, packed))
        adaptation_id = _uint("adaptation_id", adaptation_id, _U32)
        trials = _uint("trials", trials, _U16)
        if type(reason) is not FinishReason:
            reason = FinishReason(_uint("reason", reason, _U8))
        config_id = _uint("config_id", config_id, _U32)
        bits, n, packed = cls._configuration(states, bits_per_element)
        return tuple.__new__(cls, (adaptation_id, trials, reason, config_id, bits, n, packed))

    def encode_payload(self) -> bytes:
        return _FINISHED.pack(*self[:4]) + _states_payload(self[5], self[4], self[6])

    @classmethod
    def decode_payload(cls, payload: bytes) -> Self:
        if len(payload) < _FINISHED.size:
            raise ProtocolError("Finished: payload too short")
        adaptation_id, trials, reason, config_id = _FINISHED.unpack_from(payload)
        member = _FINISH_BY_VALUE.get(reason)
        if member is None:
            raise ProtocolError(f"Finished: unknown reason {reason}")
        n, bits, packed = _decode_states(payload, _FINISHED.size, "Finished", optional=True)
        return cls(adaptation_id, trials, member, config_id, bits_per_element=bits, packed=packed, n_elements=n,
                   _parsed=True)


_RUN_ID = struct.Struct(">Q")


class StartRun(_WithConfiguration):
    """UE -> controller: run ``run_id`` (the run directory's hash) begins. Without a configuration
    the controller starts from its seeded initial configuration, so the same run twice gives the
    same rows; with one (a resumed run) it starts from that kept configuration.
    Reply: :class:`RunStarted` once the RIS shows it."""

    __slots__ = ()
    MSG_TYPE: ClassVar[MsgType] = MsgType.START_RUN
    FIELDS = ("run_id", "bits_per_element", "n_elements", "packed_states")

    def __new__(cls, run_id: int, states: Any = None, bits_per_element: int = 1, *, packed: bytes = b"",
                n_elements: int = 0, _parsed: bool = False) -> Self:
        if _parsed:
            return tuple.__new__(cls, (run_id, bits_per_element, n_elements, packed))
        run_id = _uint("run_id", run_id, _U64)
        bits, n, packed = cls._configuration(states, bits_per_element)
        return tuple.__new__(cls, (run_id, bits, n, packed))

    def encode_payload(self) -> bytes:
        return _RUN_ID.pack(self[0]) + _states_payload(self[2], self[1], self[3])

    @classmethod
    def decode_payload(cls, payload: bytes) -> Self:
        if len(payload) < _RUN_ID.size:
            raise ProtocolError("StartRun: payload too short")
        (run_id,) = _RUN_ID.unpack_from(payload)
        n, bits, packed = _decode_states(payload, _RUN_ID.size, "StartRun", optional=True)
        return cls(run_id, bits_per_element=bits, packed=packed, n_elements=n, _parsed=True)


_RUN_STARTED = struct.Struct(">QI")


class RunStarted(_WithConfiguration):
    """Controller -> UE: run ``run_id`` starts from configuration ``config_id`` (``states``)."""

    __slots__ = ()
    MSG_TYPE: ClassVar[MsgType] = MsgType.RUN_STARTED
    FIELDS = ("run_id", "config_id", "bits_per_element", "n_elements", "packed_states")

    def __new__(cls, run_id: int, config_id: int, states: Any = None, bits_per_element: int = 1, *,
                packed: bytes = b"", n_elements: int = 0, _parsed: bool = False) -> Self:
        if _parsed:
            return tuple.__new__(cls, (run_id, config_id, bits_per_element, n_elements, packed))
        run_id = _uint("run_id", run_id, _U64)
        config_id = _uint("config_id", config_id, _U32)
        bits, n, packed = cls._configuration(states, bits_per_element)
        return tuple.__new__(cls, (run_id, config_id, bits, n, packed))

    def encode_payload(self) -> bytes:
        return _RUN_STARTED.pack(self[0], self[1]) + _states_payload(self[3], self[2], self[4])

    @classmethod
    def decode_payload(cls, payload: bytes) -> Self:
        if len(payload) < _RUN_STARTED.size:
            raise ProtocolError("RunStarted: payload too short")
        run_id, config_id = _RUN_STARTED.unpack_from(payload)
        n, bits, packed = _decode_states(payload, _RUN_STARTED.size, "RunStarted", optional=True)
        return cls(run_id, config_id, bits_per_element=bits, packed=packed, n_elements=n, _parsed=True)


# --- status, telemetry, refusals, liveness --------------------------------------------------------


class StatusRequest(_Empty):
    """Any -> any daemon: report counters and state. Reply: :class:`StatusReply`."""

    __slots__ = ()
    MSG_TYPE: ClassVar[MsgType] = MsgType.STATUS_REQUEST


def _reject_constant(name: str) -> None:
    raise ValueError(f"JSON constant {name} not allowed")


def _unique_object(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    obj = dict(pairs)
    if len(obj) != len(pairs):
        raise ValueError("duplicate key in JSON object")
    return obj


def _json_dumps(obj: Any) -> bytes:
    return _json.dumps(obj, allow_nan=False, ensure_ascii=False, separators=(",", ":"), sort_keys=True).encode()


def _json_loads(data: bytes) -> Any:
    return _json.loads(data.decode("utf-8"), parse_constant=_reject_constant, object_pairs_hook=_unique_object)


class _JsonMessage(Message):
    """A JSON object (UTF-8), normalised through JSON at construction (tuples become lists, keys
    must be strings, no NaN/inf), so it compares equal to what the peer decodes."""

    __slots__ = ()
    FIELDS = ("_text",)

    def __new__(cls, json: Mapping[str, Any] | None = None, *, _text: bytes | None = None,
                _parsed: bool = False) -> Self:
        if not _parsed:
            obj = {} if json is None else json
            if not isinstance(obj, Mapping):
                raise TypeError(f"{cls.__name__}.json must be a mapping")
            if not all(isinstance(k, str) for k in obj):
                raise TypeError(f"{cls.__name__}.json keys must be str")
            _text = _json_dumps(dict(obj))
        return tuple.__new__(cls, (_text,))

    @property
    def json(self) -> dict[str, Any]:
        return _json_loads(self[0])

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.json!r})"

    def encode_payload(self) -> bytes:
        return self[0]

    @classmethod
    def decode_payload(cls, payload: bytes) -> Self:
        obj = _json_loads(payload)
        if not isinstance(obj, dict):
            raise ProtocolError(f"{cls.__name__}: payload is not a JSON object")
        return cls(_text=_json_dumps(obj), _parsed=True)


class StatusReply(_JsonMessage):
    """Daemon -> requester: a JSON object of counters and state."""

    __slots__ = ()
    MSG_TYPE: ClassVar[MsgType] = MsgType.STATUS_REPLY


class Telemetry(_JsonMessage):
    """Daemon -> MONITOR: a batch of loop events as a JSON object. A notification: never answered
    and never retransmitted, so a slow or absent monitor costs the loop one datagram per batch."""

    __slots__ = ()
    MSG_TYPE: ClassVar[MsgType] = MsgType.TELEMETRY


_NACK = struct.Struct(">BB")


class Nack(Message):
    """Reply when a request cannot be served.

    ``code`` is any u8 (known ones become :class:`NackCode`); ``text`` is UTF-8, cut to 255 bytes
    at construction.
    """

    __slots__ = ()
    MSG_TYPE: ClassVar[MsgType] = MsgType.NACK
    FIELDS = ("code", "text")

    def __new__(cls, code: int, text: str = "", *, _parsed: bool = False) -> Self:
        if not _parsed:
            code = _uint("code", code, _U8)
            if not isinstance(text, str):
                raise TypeError("text must be str")
            raw = text.encode("utf-8", errors="replace")[:MAX_NACK_TEXT_BYTES]
            # Cutting may split a character: drop the partial one rather than refuse the message.
            text = raw.decode("utf-8", errors="ignore")
        return tuple.__new__(cls, (_NACK_BY_VALUE.get(code, code), text))

    def encode_payload(self) -> bytes:
        text = self[1].encode("utf-8")
        return _NACK.pack(self[0], len(text)) + text

    @classmethod
    def decode_payload(cls, payload: bytes) -> Self:
        if len(payload) < _NACK.size:
            raise ProtocolError("Nack: payload too short")
        code, n = _NACK.unpack_from(payload)
        text = payload[_NACK.size:]
        _need(text, n, "Nack text")
        return cls(code, text.decode("utf-8"), _parsed=True)


class Hello(_Empty):
    """Liveness ping; the reply's header tells the peer's boot_id. Answered by the endpoint."""

    __slots__ = ()
    MSG_TYPE: ClassVar[MsgType] = MsgType.HELLO


class HelloReply(_Empty):
    """Reply to :class:`Hello`."""

    __slots__ = ()
    MSG_TYPE: ClassVar[MsgType] = MsgType.HELLO_REPLY


MESSAGE_CLASSES: dict[MsgType, type[Message]] = {
    cls.MSG_TYPE: cls
    for cls in (Apply, Applied, Measure, Readings, Move, Arrived, Trigger, TrialReady, Feedback, Finished,
                StartRun, RunStarted, StatusRequest, StatusReply, Telemetry, Nack, Hello, HelloReply)
}

# Which replies answer which request (Nack answers any).
REPLY_TYPES: dict[MsgType, frozenset[MsgType]] = {
    MsgType.APPLY: frozenset({MsgType.APPLIED, MsgType.NACK}),
    MsgType.MEASURE: frozenset({MsgType.READINGS, MsgType.NACK}),
    MsgType.MOVE: frozenset({MsgType.ARRIVED, MsgType.NACK}),
    MsgType.TRIGGER: frozenset({MsgType.TRIAL_READY, MsgType.FINISHED, MsgType.NACK}),
    MsgType.FEEDBACK: frozenset({MsgType.TRIAL_READY, MsgType.FINISHED, MsgType.NACK}),
    MsgType.START_RUN: frozenset({MsgType.RUN_STARTED, MsgType.NACK}),
    MsgType.STATUS_REQUEST: frozenset({MsgType.STATUS_REPLY, MsgType.NACK}),
    MsgType.HELLO: frozenset({MsgType.HELLO_REPLY, MsgType.NACK}),
}

_MESSAGE_CLASS_SET: frozenset[type[Message]] = frozenset(MESSAGE_CLASSES.values())
_DECODERS: dict[int, tuple[MsgType, Any]] = {int(t): (t, cls.decode_payload) for t, cls in MESSAGE_CLASSES.items()}


# ---------------------------------------------------------------------------------------------
# datagram codec


class Datagram(_Record):
    """A decoded datagram: the header fields and the message.

    ``authenticated`` is True when the datagram carried a tag that verified under the key.
    """

    __slots__ = ()
    FIELDS = ("version", "msg_type", "sender_role", "flags", "boot_id", "peer_boot_id", "seq", "txn_id",
              "hold_us", "message", "authenticated")

    def __new__(cls, version: int, msg_type: MsgType, sender_role: Role, flags: int, boot_id: int,
                peer_boot_id: int, seq: int, txn_id: int, hold_us: int, message: Message,
                authenticated: bool = False) -> Self:
        return tuple.__new__(cls, (version, msg_type, sender_role, flags, boot_id, peer_boot_id, seq, txn_id,
                                   hold_us, message, authenticated))

    @property
    def is_request(self) -> bool:
        return self[1].is_request


def encode(msg: Message, *, role: Role | int, boot_id: int, seq: int, txn_id: int, peer_boot_id: int = UNKNOWN_BOOT,
           hold_us: int = 0, key: bytes | None = None) -> bytes:
    """Encode ``msg`` as one datagram; with ``key`` the AUTH flag is set and a tag appended.

    Raises :class:`ProtocolError` if a header field is out of range or the datagram would exceed
    :data:`MAX_DATAGRAM` bytes.
    """
    # The message was validated when it was constructed (or decoded); only the header is checked.
    if type(msg) not in _MESSAGE_CLASS_SET:
        raise ProtocolError(f"not a protocol message: {type(msg).__name__}")
    try:
        sender = _ROLE_BY_VALUE.get(role)
    except TypeError:  # unhashable
        sender = None
    if sender is None:
        raise ProtocolError(f"cannot encode header: {role!r} is not a valid Role")
    try:
        boot_id = _uint("boot_id", boot_id, _U64, 1)
        peer_boot_id = _uint("peer_boot_id", peer_boot_id, _U64)
        seq = _uint("seq", seq, _U32)
        txn_id = _uint("txn_id", txn_id, _U32)
        hold_us = _uint("hold_us", hold_us, _U32)
    except (ValueError, TypeError) as exc:
        raise ProtocolError(f"cannot encode header: {exc}") from None
    if key is not None and not key:
        raise ProtocolError("empty key")
    return frame(msg, sender, boot_id, peer_boot_id, seq, txn_id, hold_us, key)


def frame(msg: Message, role: Role, boot_id: int, peer_boot_id: int, seq: int, txn_id: int, hold_us: int,
          key: bytes | None) -> bytes:
    """:func:`encode` for a caller whose header fields are its own and in range (an endpoint's
    counters, a txn_id it read from a datagram): only the size limit is checked. It exists for the
    endpoint core, which frames every datagram of the loop."""
    payload = msg.encode_payload()
    flags = 0 if key is None else FLAG_AUTH
    total = HEADER_SIZE + len(payload) + (0 if key is None else TAG_SIZE)
    if total > MAX_DATAGRAM:
        raise ProtocolError(f"{msg.MSG_TYPE.name} needs {total} bytes, more than the {MAX_DATAGRAM}-byte limit")
    data = _HEADER.pack(MAGIC, VERSION, msg.MSG_TYPE, role, flags, boot_id, peer_boot_id, seq, txn_id, hold_us,
                        len(payload)) + payload
    if key is not None:
        data += compute_tag(key, data)
    return data


# What a malformed payload can make a parser raise; everything listed becomes ProtocolError.
_PARSE_ERRORS = (struct.error, ValueError, TypeError, OverflowError, IndexError, KeyError, RecursionError)


def decode(data: bytes, *, key: bytes | None = None, require_auth: bool = False) -> Datagram:
    """Decode one datagram; raise :class:`ProtocolError` for anything malformed.

    With ``key``, a tagged datagram is verified (wrong tag -> :class:`AuthenticationError`); an
    untagged one is accepted only if not ``require_auth``. Without ``key``, a tagged datagram
    cannot be verified and is rejected. The payload is parsed only after the tag verified.
    """
    if require_auth and key is None:
        raise ValueError("require_auth needs a key")
    if type(data) is not bytes:
        data = bytes(data)
    if len(data) > MAX_DATAGRAM:
        raise ProtocolError(f"datagram of {len(data)} bytes exceeds {MAX_DATAGRAM}")
    if len(data) < HEADER_SIZE:
        raise ProtocolError(f"datagram of {len(data)} bytes is shorter than the header")
    magic, version, msg_type, role, flags, boot_id, peer_boot_id, seq, txn_id, hold_us, plen = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise ProtocolError("bad magic")
    if version != VERSION:
        raise ProtocolError(f"unsupported protocol version {version}")
    if flags & ~_FLAGS_KNOWN:
        raise ProtocolError(f"reserved flag bits set (0x{flags:02x})")
    tagged = bool(flags & FLAG_AUTH)
    body_end = HEADER_SIZE + plen
    if len(data) != body_end + (TAG_SIZE if tagged else 0):
        raise ProtocolError(f"length mismatch: {len(data)} bytes, header says {body_end + (TAG_SIZE if tagged else 0)}")
    if tagged:
        if key is None:
            raise AuthenticationError("tagged datagram but no key configured")
        if not verify_tag(key, data[:body_end], data[body_end:]):
            raise AuthenticationError("bad authentication tag")
    elif require_auth:
        raise AuthenticationError("datagram is not authenticated")
    entry = _DECODERS.get(msg_type)
    if entry is None:
        raise ProtocolError(f"unknown message type 0x{msg_type:02x}")
    if hold_us and not msg_type & REPLY_BIT:
        raise ProtocolError("hold_us is set in a request")  # one encoding per message value
    sender = _ROLE_BY_VALUE.get(role)
    if sender is None:
        raise ProtocolError(f"unknown sender role {role}")
    if boot_id == 0:
        raise ProtocolError("boot_id must be non-zero")
    mtype, decode_payload = entry
    try:
        message = decode_payload(data[HEADER_SIZE:body_end])
    except ProtocolError:
        raise
    except _PARSE_ERRORS as exc:
        raise ProtocolError(f"{mtype.name}: malformed payload ({exc})") from None
    return Datagram(VERSION, mtype, sender, flags, boot_id, peer_boot_id, seq, txn_id, hold_us, message, tagged)
