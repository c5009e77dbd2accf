"""Wire protocol of the testbed: one strict binary format for every UDP datagram (sans-IO).

Layout (big-endian; full byte tables in ``docs/protocol.md``)::

    0  magic "RT"      2    14 seq          u32
    2  version u8 = 1  1    18 txn_id       u32
    3  msg_type u8     1    22 payload_len  u16
    4  sender_role u8  1    24 payload      payload_len bytes
    5  flags u8        1    .. tag          32 bytes HMAC-SHA256(header+payload) if flags bit0
    6  boot_id u64     8

Bit 7 of ``msg_type`` marks a reply. :func:`encode` turns a message into bytes;
:func:`decode` turns bytes into a :class:`Datagram` or raises
:class:`~ris_core.errors.ProtocolError` (and nothing else) for anything that is not a perfectly
formed datagram: this is the boundary where untrusted bytes enter every daemon.

Message classes are frozen dataclasses with value equality. Constructors validate their fields and
raise ``ValueError``/``TypeError`` for bad arguments (a programming error on the sending side).
The decoder validates every field itself (raising ``ProtocolError``) and then builds the message
through a trusted path that skips the constructor: this codec sits on the hot path of every
daemon (six datagrams per trial), and re-checking what the parser has just checked was most of
its cost. Common argument types (Python ints and bools, uint8 arrays, tuples of floats) take
fast paths in the constructors too; anything else goes through the general checks.
"""

from __future__ import annotations

import enum
import json as _json
import math
import operator
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Self

import numpy as np

from ris_core.auth import TAG_SIZE, AuthenticationError, compute_tag, verify_tag
from ris_core.errors import ProtocolError

__all__ = [
    "MAGIC",
    "VERSION",
    "HEADER_SIZE",
    "TAG_SIZE",
    "MAX_DATAGRAM",
    "MAX_READINGS",
    "MAX_LABEL_BYTES",
    "MAX_NACK_TEXT_BYTES",
    "MAX_BITS_PER_ELEMENT",
    "FLAG_AUTH",
    "FEEDBACK_WORSE",
    "FEEDBACK_ABOVE_THRESHOLD",
    "REPLY_BIT",
    "Role",
    "MsgType",
    "FinishReason",
    "NackCode",
    "Message",
    "Apply",
    "Applied",
    "Measure",
    "Readings",
    "Move",
    "Arrived",
    "Trigger",
    "TrialReady",
    "Feedback",
    "Finished",
    "StatusRequest",
    "StatusReply",
    "Nack",
    "Hello",
    "HelloReply",
    "Datagram",
    "REPLY_TYPES",
    "MESSAGE_CLASSES",
    "encode",
    "encode_trusted",
    "decode",
    "peek_plain",
    "is_request",
    "AuthenticationError",
]

MAGIC = b"RT"
VERSION = 1
_HEADER = struct.Struct(">2sBBBBQIIH")
HEADER_SIZE = _HEADER.size  # 24
MAX_DATAGRAM = 8192  # whole datagram, header and tag included
FLAG_AUTH = 0x01
_FLAGS_KNOWN = FLAG_AUTH
REPLY_BIT = 0x80

MAX_LABEL_BYTES = 32
MAX_NACK_TEXT_BYTES = 255
MAX_BITS_PER_ELEMENT = 4
# Readings payload = 14 fixed bytes + 4 per reading; must fit an authenticated datagram.
MAX_READINGS = (MAX_DATAGRAM - HEADER_SIZE - TAG_SIZE - 18) // 8  # 1014

_U8, _U16, _U32, _U64 = 0xFF, 0xFFFF, 0xFFFF_FFFF, 0xFFFF_FFFF_FFFF_FFFF


class Role(enum.IntEnum):
    """Who sent a datagram (header byte 4)."""

    CONTROLLER = 1
    UE = 2
    EMULATOR = 3  # one port serving the RIS, the power sounder and the positioner
    DEVICE = 4  # any other hardware bridge
    TOOL = 5  # command-line tools such as `ris-testbed status`


class MsgType(enum.IntEnum):
    """Header byte 3. Requests have bit 7 clear; replies have it set."""

    HELLO = 0x01
    STATUS_REQUEST = 0x02
    APPLY = 0x10
    MEASURE = 0x20
    MOVE = 0x30
    TRIGGER = 0x40
    FEEDBACK = 0x41
    HELLO_REPLY = 0x81
    STATUS_REPLY = 0x82
    APPLIED = 0x90
    READINGS = 0xA0
    ARRIVED = 0xB0
    TRIAL_READY = 0xC0
    FINISHED = 0xC1
    NACK = 0xFF

    @property
    def is_request(self) -> bool:
        return not self & REPLY_BIT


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
    BUSY = 4  # cannot serve now (e.g. a move in progress); retry later
    DEVICE_ERROR = 5  # the hardware behind the daemon failed
    UNSUPPORTED = 6  # this daemon does not serve this message type
    OUT_OF_RANGE = 7  # position outside the table, index out of range...
    INTERNAL = 8  # the handler raised


# ---------------------------------------------------------------------------------------------
# field validation helpers (raise ValueError/TypeError; decode maps them to ProtocolError)

_ROLE_BY_VALUE: dict[int, Role] = {int(r): r for r in Role}
_FINISH_BY_VALUE: dict[int, FinishReason] = {int(r): r for r in FinishReason}
_NACK_BY_VALUE: dict[int, NackCode] = {int(c): c for c in NackCode}
_PRINTABLE_ASCII = bytes(range(0x20, 0x7F))  # " " .. "~"
_UINT8 = np.dtype(np.uint8)
# States bytes allowed for each bits_per_element: deleting them with bytes.translate leaves
# nothing iff every state is in range (much cheaper than a numpy reduction on ~100 elements).
_STATE_BYTES = {bits: bytes(range(1 << bits)) for bits in range(1, MAX_BITS_PER_ELEMENT + 1)}

_new = object.__new__
_osa = object.__setattr__


def _trusted(cls: type, fields: dict[str, Any]) -> Any:
    """Build a message (or datagram) from fields the decoder has already validated and normalised.

    Skips ``__init__``/``__post_init__``: the instance gets exactly the attribute dict a validated
    construction would have given it, so equality, hashing and repr are unchanged.
    """
    obj = _new(cls)
    _osa(obj, "__dict__", fields)
    return obj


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
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {v}")
    return v


def _set(obj: object, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)  # normalising fields of a frozen dataclass


def _need(payload: bytes, size: int, what: str) -> None:
    if len(payload) != size:
        raise ProtocolError(f"{what}: payload is {len(payload)} bytes, expected {size}")


# ---------------------------------------------------------------------------------------------
# messages


class Message:
    """Base of every message. Subclasses set ``MSG_TYPE`` and implement the payload codec."""

    MSG_TYPE: ClassVar[MsgType]
    __slots__ = ()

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

    def encode_payload(self) -> bytes:
        return b""

    @classmethod
    def decode_payload(cls, payload: bytes) -> Self:
        _need(payload, 0, cls.__name__)
        return _trusted(cls, {})


def _pack_states(states: np.ndarray, bits: int) -> bytes:
    if bits == 1:
        return np.packbits(states).tobytes()  # MSB first is packbits' default bit order
    # Each element contributes `bits` bits, MSB first, elements in layout order.
    shifts = np.arange(bits - 1, -1, -1, dtype=np.uint8)
    expanded = ((states[:, None] >> shifts) & 1).astype(np.uint8).ravel()
    return np.packbits(expanded, bitorder="big").tobytes()


def _unpack_states(data: bytes, n: int, bits: int, offset: int = 0) -> np.ndarray:
    """Read-only uint8 states from ``data[offset:]``, a bitmap of exactly ceil(n * bits / 8) bytes."""
    # The padding (0..7 bits) is all in the last byte: check it there, not on the unpacked array.
    pad = 8 * (len(data) - offset) - n * bits
    if pad and data[-1] & ((1 << pad) - 1):
        raise ProtocolError("non-zero padding bits after the last element state")
    raw = np.frombuffer(data, dtype=np.uint8, offset=offset)
    used = np.unpackbits(raw, count=n * bits, bitorder="big")
    if bits == 1:
        states = used  # a fresh array of 0/1: no copy needed
    else:
        # Each row of `bits` bits packs into the top of one byte; shift it down to the value.
        states = (np.packbits(used.reshape(n, bits), axis=1, bitorder="big") >> (8 - bits)).ravel()
    states.setflags(write=False)
    return states


_STATES_HEAD = struct.Struct(">IHB")  # config_id, n_elements, bits_per_element


@dataclass(frozen=True, eq=False)
class _StatesMessage(Message):
    """Shared body of :class:`Apply` and :class:`Applied`.

    ``states`` holds the alphabet index of every element in layout order (read-only uint8 array);
    it is packed ``bits_per_element`` bits per element, MSB first, element 0 first, zero padded.
    """

    config_id: int
    states: np.ndarray
    bits_per_element: int = 1

    def __post_init__(self) -> None:
        cid, bits = self.config_id, self.bits_per_element
        if not (type(cid) is int and 0 <= cid <= _U32):
            _set(self, "config_id", _uint("config_id", cid, _U32))
        if not (type(bits) is int and 1 <= bits <= MAX_BITS_PER_ELEMENT):
            bits = _uint("bits_per_element", bits, MAX_BITS_PER_ELEMENT, 1)
            _set(self, "bits_per_element", bits)
        arr = self.states
        if (
            type(arr) is np.ndarray
            and arr.dtype == _UINT8
            and arr.ndim == 1
            and 1 <= arr.size <= _U16
            and arr.flags.c_contiguous
        ):
            # Fast path for the usual argument: states checked on their bytes, one copy at most.
            if arr.tobytes().translate(None, _STATE_BYTES[bits]):
                raise ValueError(f"states must be in [0, {(1 << bits) - 1}] for {bits} bit(s)")
            if arr.flags.writeable or arr.base is not None:
                # the caller (or the owner of the base) may still change it: keep our own copy
                arr = arr.copy()
                arr.setflags(write=False)
            _set(self, "states", arr)  # else an owned read-only array, e.g. a decoded message's
            return
        arr = np.asarray(arr)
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
        frozen = np.array(arr, dtype=np.uint8, copy=True)
        frozen.setflags(write=False)
        _set(self, "states", frozen)

    # A decoded message keeps its states packed ("_packed", "_n" in the instance dict) and
    # unpacks them on first use: the controller only compares the Applied echo's packed bytes
    # with what it sent, and the emulator echoes an Apply's bytes without packing them again.
    def __getattr__(self, name: str) -> Any:  # called only for attributes the instance lacks
        if name == "states":
            d = self.__dict__
            packed = d.get("_packed")
            if packed is not None:
                states = d["states"] = _unpack_states(packed, d["_n"], d["bits_per_element"])
                return states
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    @property
    def n_elements(self) -> int:
        n = self.__dict__.get("_n")
        return int(self.states.size) if n is None else n

    @property
    def packed_states(self) -> bytes:
        """The states as they go on the wire (``bits_per_element`` bits each, MSB first)."""
        d = self.__dict__
        packed = d.get("_packed")
        if packed is None:
            packed = d["_packed"] = _pack_states(self.states, self.bits_per_element)
        return packed

    @classmethod
    def echo(cls, other: "_StatesMessage") -> Self:
        """This message type with ``other``'s config_id and states (e.g. the Applied of an Apply),
        sharing its packed bytes and unpacked array: nothing is packed or checked again."""
        d = other.__dict__
        fields = {"config_id": d["config_id"], "bits_per_element": d["bits_per_element"],
                  "_packed": other.packed_states, "_n": other.n_elements}
        if "states" in d:
            fields["states"] = d["states"]
        return _trusted(cls, fields)

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return (
            self.config_id == other.config_id
            and self.bits_per_element == other.bits_per_element
            and np.array_equal(self.states, other.states)
        )

    def __hash__(self) -> int:
        return hash((type(self), self.config_id, self.bits_per_element, self.states.tobytes()))

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(config_id={self.config_id}, n_elements={self.n_elements}, "
            f"bits_per_element={self.bits_per_element})"
        )

    def encode_payload(self) -> bytes:
        head = _STATES_HEAD.pack(self.config_id, self.n_elements, self.bits_per_element)
        return head + self.packed_states

    @classmethod
    def decode_payload(cls, payload: bytes) -> Self:
        if len(payload) < _STATES_HEAD.size:
            raise ProtocolError(f"{cls.__name__}: payload too short")
        config_id, n, bits = _STATES_HEAD.unpack_from(payload)
        if not 1 <= bits <= MAX_BITS_PER_ELEMENT:
            raise ProtocolError(f"{cls.__name__}: bits_per_element={bits}")
        if n == 0:
            raise ProtocolError(f"{cls.__name__}: n_elements=0")
        head = _STATES_HEAD.size
        if len(payload) != head + (n * bits + 7) // 8:
            raise ProtocolError(
                f"{cls.__name__} states: payload is {len(payload) - head} bytes, "
                f"expected {(n * bits + 7) // 8}"
            )
        # config_id is a u32 and n a non-zero u16 by construction of the header; the states of
        # `bits` bits are in range by construction of the bitmap, whose padding is checked here
        # (the states are unpacked when first used, see __getattr__).
        pad = 8 * (len(payload) - head) - n * bits
        if pad and payload[-1] & ((1 << pad) - 1):
            raise ProtocolError("non-zero padding bits after the last element state")
        return _trusted(cls, {"config_id": config_id, "bits_per_element": bits,
                              "_packed": payload[head:], "_n": n})


@dataclass(frozen=True, eq=False, repr=False)
class Apply(_StatesMessage):
    """Controller -> RIS: show configuration ``config_id``. Reply: :class:`Applied`."""

    MSG_TYPE: ClassVar[MsgType] = MsgType.APPLY


@dataclass(frozen=True, eq=False, repr=False)
class Applied(_StatesMessage):
    """RIS -> controller: the configuration now shown (echo of what the RIS displays)."""

    MSG_TYPE: ClassVar[MsgType] = MsgType.APPLIED


_MEASURE = struct.Struct(">IIH")


@dataclass(frozen=True)
class Measure(Message):
    """UE -> sounder: take ``n_readings`` power readings now. Reply: :class:`Readings`."""

    MSG_TYPE: ClassVar[MsgType] = MsgType.MEASURE
    position_index: int
    measurement_index: int
    n_readings: int = 1

    def __post_init__(self) -> None:
        p, m, n = self.position_index, self.measurement_index, self.n_readings
        if (type(p) is int and type(m) is int and type(n) is int
                and 0 <= p <= _U32 and 0 <= m <= _U32 and 1 <= n <= MAX_READINGS):
            return  # already normal (the usual case): skip the per-field normalisation
        _set(self, "position_index", _uint("position_index", self.position_index, _U32))
        _set(self, "measurement_index", _uint("measurement_index", self.measurement_index, _U32))
        _set(self, "n_readings", _uint("n_readings", self.n_readings, MAX_READINGS, 1))

    def encode_payload(self) -> bytes:
        return _MEASURE.pack(self.position_index, self.measurement_index, self.n_readings)

    @classmethod
    def decode_payload(cls, payload: bytes) -> Self:
        _need(payload, _MEASURE.size, "Measure")
        pos, meas, n = _MEASURE.unpack(payload)
        if not 1 <= n <= MAX_READINGS:
            raise ProtocolError(f"Measure: n_readings={n} out of range [1, {MAX_READINGS}]")
        return _trusted(cls, {"position_index": pos, "measurement_index": meas, "n_readings": n})


_READINGS_HEAD = struct.Struct(">IIdH")  # position, measurement, truth_dbm, n
_F64_STRUCTS: dict[int, struct.Struct] = {}  # n -> ">nd"; n is bounded by the datagram size
_isfinite = math.isfinite
_FAST_FLOAT_TYPES = frozenset({float, np.float64})
_FLOAT_ONLY = {float}


def _f64s(n: int) -> struct.Struct:
    st = _F64_STRUCTS.get(n)
    if st is None:
        st = _F64_STRUCTS[n] = struct.Struct(f">{n}d")
    return st


@dataclass(frozen=True, eq=False)
class Readings(Message):
    """Sounder -> UE: received power readings in dBm (float64 on the wire, finite).

    float64 rather than float32: a reading is what the UE's single-bit decision compares, so the
    UE must decide on exactly the number the sounder produced; with float32 a daemon run and the
    in-process simulator would disagree in the last digits (and, rarely, in a bit).

    ``truth_dbm`` is the emulator's noise-free model power (NaN = unknown, e.g. real hardware). It
    is recorded for evaluation and must never drive a decision.
    """

    MSG_TYPE: ClassVar[MsgType] = MsgType.READINGS
    position_index: int
    measurement_index: int
    readings_dbm: tuple[float, ...]
    truth_dbm: float = math.nan

    def __post_init__(self) -> None:
        pos, meas, values, truth = self.position_index, self.measurement_index, self.readings_dbm, self.truth_dbm
        if (type(pos) is int and type(meas) is int and type(values) is tuple and type(truth) is float
                and 0 <= pos <= _U32 and 0 <= meas <= _U32 and 1 <= len(values) <= MAX_READINGS
                and set(map(type, values)) == _FLOAT_ONLY and all(map(_isfinite, values))
                and (truth != truth or _isfinite(truth))):
            return  # already normal: exact ints, a tuple of finite floats, a finite or NaN truth
        _set(self, "position_index", _uint("position_index", self.position_index, _U32))
        _set(self, "measurement_index", _uint("measurement_index", self.measurement_index, _U32))
        values = self.readings_dbm
        if (
            type(values) in (tuple, list)
            and 1 <= len(values) <= MAX_READINGS
            and set(map(type, values)) <= _FAST_FLOAT_TYPES
        ):
            # Fast path: plain floats (or numpy float64 scalars), no array round trip.
            values = tuple(map(float, values))
            if not all(map(_isfinite, values)):
                raise ValueError("readings_dbm must be finite")
        else:
            arr = np.asarray(values, dtype=np.float64)
            if arr.ndim != 1 or not 1 <= arr.size <= MAX_READINGS:
                raise ValueError(f"readings_dbm must hold 1..{MAX_READINGS} values")
            if not np.isfinite(arr).all():
                raise ValueError("readings_dbm must be finite")
            values = tuple(arr.tolist())
        _set(self, "readings_dbm", values)
        truth = float(self.truth_dbm)
        if math.isinf(truth):
            raise ValueError("truth_dbm must be finite or NaN")
        _set(self, "truth_dbm", truth)

    def __eq__(self, other: object) -> bool:
        if type(other) is not Readings:
            return NotImplemented
        same_truth = self.truth_dbm == other.truth_dbm or (
            math.isnan(self.truth_dbm) and math.isnan(other.truth_dbm)
        )
        return (
            same_truth
            and self.position_index == other.position_index
            and self.measurement_index == other.measurement_index
            and self.readings_dbm == other.readings_dbm
        )

    def __hash__(self) -> int:
        truth = None if math.isnan(self.truth_dbm) else self.truth_dbm
        return hash((self.position_index, self.measurement_index, self.readings_dbm, truth))

    def encode_payload(self) -> bytes:
        return self.pack_payload(self.position_index, self.measurement_index, self.readings_dbm, self.truth_dbm)

    @staticmethod
    def pack_payload(position_index: int, measurement_index: int, readings_dbm: tuple[float, ...],
                     truth_dbm: float) -> bytes:
        """The payload of ``Readings(...)`` with these fields, packed without building it: the
        caller guarantees what the constructor checks (u32 indices, 1..MAX_READINGS finite floats,
        a truth that is finite or NaN)."""
        head = _READINGS_HEAD.pack(position_index, measurement_index, truth_dbm, len(readings_dbm))
        return head + _f64s(len(readings_dbm)).pack(*readings_dbm)

    @classmethod
    def decode_payload(cls, payload: bytes) -> Self:
        head = _READINGS_HEAD.size
        if len(payload) < head:
            raise ProtocolError("Readings: payload too short")
        pos, meas, truth, n = _READINGS_HEAD.unpack_from(payload)
        if len(payload) != head + 8 * n:
            raise ProtocolError(
                f"Readings values: payload is {len(payload) - head} bytes, expected {8 * n}"
            )
        if math.isinf(truth):
            raise ProtocolError("Readings: truth_dbm is infinite")
        if not 1 <= n <= MAX_READINGS:
            raise ProtocolError(f"Readings: {n} readings, expected 1..{MAX_READINGS}")
        # struct + math.isfinite beat numpy by far for the few values a Readings carries
        values = _f64s(n).unpack_from(payload, head)
        if not all(map(_isfinite, values)):
            raise ProtocolError("Readings: non-finite reading")
        return _trusted(
            cls,
            {
                "position_index": pos,
                "measurement_index": meas,
                "readings_dbm": values,
                "truth_dbm": truth,
            },
        )


_POSITION = struct.Struct(">Iddd")


@dataclass(frozen=True)
class _PositionMessage(Message):
    position_index: int
    position_m: tuple[float, float, float]

    def __post_init__(self) -> None:
        _set(self, "position_index", _uint("position_index", self.position_index, _U32))
        xyz = tuple(self.position_m)
        if len(xyz) != 3:
            raise ValueError(f"position_m must have 3 coordinates, got {len(xyz)}")
        _set(self, "position_m", tuple(_finite("position_m", c) for c in xyz))

    def encode_payload(self) -> bytes:
        return _POSITION.pack(self.position_index, *self.position_m)

    @classmethod
    def decode_payload(cls, payload: bytes) -> Self:
        _need(payload, _POSITION.size, cls.__name__)
        index, x, y, z = _POSITION.unpack(payload)
        if not (_isfinite(x) and _isfinite(y) and _isfinite(z)):
            raise ProtocolError(f"{cls.__name__}: non-finite coordinate")
        return _trusted(cls, {"position_index": index, "position_m": (x, y, z)})


@dataclass(frozen=True)
class Move(_PositionMessage):
    """UE -> positioner: go to ``position_m`` (x, y, z in metres, float64).

    Reply: :class:`Arrived`.
    """

    MSG_TYPE: ClassVar[MsgType] = MsgType.MOVE


@dataclass(frozen=True)
class Arrived(_PositionMessage):
    """Positioner -> UE: now at ``position_m`` (the position actually reached)."""

    MSG_TYPE: ClassVar[MsgType] = MsgType.ARRIVED


_TRIGGER = struct.Struct(">I")


@dataclass(frozen=True)
class Trigger(Message):
    """UE -> controller: "my power is below threshold, adapt". Carries no power and no position.

    Reply: :class:`TrialReady` for trial 1 (or :class:`Finished` / :class:`Nack`).
    """

    MSG_TYPE: ClassVar[MsgType] = MsgType.TRIGGER
    adaptation_id: int

    def __post_init__(self) -> None:
        _set(self, "adaptation_id", _uint("adaptation_id", self.adaptation_id, _U32))

    def encode_payload(self) -> bytes:
        return _TRIGGER.pack(self.adaptation_id)

    @classmethod
    def decode_payload(cls, payload: bytes) -> Self:
        _need(payload, _TRIGGER.size, "Trigger")
        (adaptation_id,) = _TRIGGER.unpack(payload)
        return _trusted(cls, {"adaptation_id": adaptation_id})


_TRIAL_READY = struct.Struct(">IHB")


@dataclass(frozen=True)
class TrialReady(Message):
    """Controller -> UE: trial ``trial`` (1-based) is applied on the RIS; measure now.

    ``label`` names the flipped subgroup for logs (printable ASCII, at most 32 bytes, e.g. "G1_3").
    """

    MSG_TYPE: ClassVar[MsgType] = MsgType.TRIAL_READY
    adaptation_id: int
    trial: int
    label: str = ""

    def __post_init__(self) -> None:
        a, t = self.adaptation_id, self.trial
        if not (type(a) is int and type(t) is int and 0 <= a <= _U32 and 1 <= t <= _U16):
            _set(self, "adaptation_id", _uint("adaptation_id", self.adaptation_id, _U32))
            _set(self, "trial", _uint("trial", self.trial, _U16, 1))
        label = self.label
        if not isinstance(label, str):
            raise TypeError("label must be str")
        # isascii and isprintable together are exactly " " <= c <= "~" for every character
        if len(label) > MAX_LABEL_BYTES or not (label.isascii() and label.isprintable()):
            raise ValueError(f"label must be printable ASCII of at most {MAX_LABEL_BYTES} bytes")

    def encode_payload(self) -> bytes:
        label = self.label.encode("ascii")
        return _TRIAL_READY.pack(self.adaptation_id, self.trial, len(label)) + label

    @classmethod
    def decode_payload(cls, payload: bytes) -> Self:
        if len(payload) < _TRIAL_READY.size:
            raise ProtocolError("TrialReady: payload too short")
        adaptation_id, trial, n = _TRIAL_READY.unpack_from(payload)
        raw = payload[_TRIAL_READY.size :]
        _need(raw, n, "TrialReady label")
        if trial == 0:
            raise ProtocolError("TrialReady: trial=0 (trials are 1-based)")
        if n > MAX_LABEL_BYTES or raw.translate(None, _PRINTABLE_ASCII):
            raise ProtocolError(
                f"TrialReady: label must be printable ASCII of at most {MAX_LABEL_BYTES} bytes"
            )
        return _trusted(
            cls, {"adaptation_id": adaptation_id, "trial": trial, "label": raw.decode("ascii")}
        )


_FEEDBACK = struct.Struct(">IHB")
FEEDBACK_WORSE = 0x01
FEEDBACK_ABOVE_THRESHOLD = 0x02


@dataclass(frozen=True)
class Feedback(Message):
    """UE -> controller: the single bit for trial ``trial``.

    ``worse`` is True when the power measured for this trial is below the power of the
    configuration kept so far (so the controller reverts). ``above_threshold`` is only read when
    the optional early stop is enabled. Reply: next :class:`TrialReady` or :class:`Finished`.
    """

    MSG_TYPE: ClassVar[MsgType] = MsgType.FEEDBACK
    adaptation_id: int
    trial: int
    worse: bool
    above_threshold: bool = False

    def __post_init__(self) -> None:
        a, t = self.adaptation_id, self.trial
        if (type(a) is int and type(t) is int and 0 <= a <= _U32 and 1 <= t <= _U16
                and type(self.worse) is bool and type(self.above_threshold) is bool):
            return  # already normal (the usual case)
        _set(self, "adaptation_id", _uint("adaptation_id", self.adaptation_id, _U32))
        _set(self, "trial", _uint("trial", self.trial, _U16, 1))
        if type(self.worse) is bool and type(self.above_threshold) is bool:
            return
        for name in ("worse", "above_threshold"):
            value = getattr(self, name)
            if not isinstance(value, (bool, np.bool_)):
                raise TypeError(f"{name} must be bool")
            _set(self, name, bool(value))

    def encode_payload(self) -> bytes:
        flags = (FEEDBACK_WORSE if self.worse else 0) | (
            FEEDBACK_ABOVE_THRESHOLD if self.above_threshold else 0
        )
        return _FEEDBACK.pack(self.adaptation_id, self.trial, flags)

    @classmethod
    def decode_payload(cls, payload: bytes) -> Self:
        _need(payload, _FEEDBACK.size, "Feedback")
        adaptation_id, trial, flags = _FEEDBACK.unpack(payload)
        if flags & ~(FEEDBACK_WORSE | FEEDBACK_ABOVE_THRESHOLD):
            raise ProtocolError(f"Feedback: reserved flag bits set (0x{flags:02x})")
        if trial == 0:
            raise ProtocolError("Feedback: trial=0 (trials are 1-based)")
        return _trusted(
            cls,
            {
                "adaptation_id": adaptation_id,
                "trial": trial,
                "worse": bool(flags & FEEDBACK_WORSE),
                "above_threshold": bool(flags & FEEDBACK_ABOVE_THRESHOLD),
            },
        )


_FINISHED = struct.Struct(">IHB")


@dataclass(frozen=True)
class Finished(Message):
    """Controller -> UE: the adaptation is over after ``trials`` trials; the kept configuration
    is applied on the RIS."""

    MSG_TYPE: ClassVar[MsgType] = MsgType.FINISHED
    adaptation_id: int
    trials: int
    reason: FinishReason

    def __post_init__(self) -> None:
        _set(self, "adaptation_id", _uint("adaptation_id", self.adaptation_id, _U32))
        _set(self, "trials", _uint("trials", self.trials, _U16))
        if type(self.reason) is not FinishReason:
            _set(self, "reason", FinishReason(_uint("reason", self.reason, _U8)))

    def encode_payload(self) -> bytes:
        return _FINISHED.pack(self.adaptation_id, self.trials, self.reason)

    @classmethod
    def decode_payload(cls, payload: bytes) -> Self:
        _need(payload, _FINISHED.size, "Finished")
        adaptation_id, trials, reason = _FINISHED.unpack(payload)
        member = _FINISH_BY_VALUE.get(reason)
        if member is None:
            raise ProtocolError(f"Finished: unknown reason {reason}")
        return _trusted(cls, {"adaptation_id": adaptation_id, "trials": trials, "reason": member})


@dataclass(frozen=True)
class StatusRequest(_Empty):
    """Any -> any daemon: report counters and state. Reply: :class:`StatusReply`."""

    MSG_TYPE: ClassVar[MsgType] = MsgType.STATUS_REQUEST


def _reject_constant(name: str) -> None:
    raise ValueError(f"JSON constant {name} not allowed")


def _unique_object(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    obj = dict(pairs)
    if len(obj) != len(pairs):
        raise ValueError("duplicate key in JSON object")
    return obj


def _json_dumps(obj: Any) -> bytes:
    return _json.dumps(
        obj, allow_nan=False, ensure_ascii=False, separators=(",", ":"), sort_keys=True
    ).encode("utf-8")


def _json_loads(data: bytes) -> Any:
    return _json.loads(
        data.decode("utf-8"),
        parse_constant=_reject_constant,
        object_pairs_hook=_unique_object,
    )


@dataclass(frozen=True)
class StatusReply(Message):
    """Daemon -> requester: a JSON object (UTF-8) of counters and state.

    The dict is normalised through JSON at construction (tuples become lists, keys must be
    strings, no NaN/inf), so it compares equal to what the peer decodes.
    """

    MSG_TYPE: ClassVar[MsgType] = MsgType.STATUS_REPLY
    json: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.json, Mapping):
            raise TypeError("StatusReply.json must be a mapping")
        if not all(isinstance(k, str) for k in self.json):
            raise TypeError("StatusReply.json keys must be str")
        _set(self, "json", _json_loads(_json_dumps(dict(self.json))))

    def encode_payload(self) -> bytes:
        return _json_dumps(self.json)

    @classmethod
    def decode_payload(cls, payload: bytes) -> Self:
        obj = _json_loads(payload)
        if not isinstance(obj, dict):
            raise ProtocolError("StatusReply: payload is not a JSON object")
        return cls(obj)


_NACK = struct.Struct(">BB")


@dataclass(frozen=True)
class Nack(Message):
    """Reply when a request cannot be served.

    ``code`` is any u8 (known ones become :class:`NackCode`); ``text`` is UTF-8, cut to 255 bytes
    at construction.
    """

    MSG_TYPE: ClassVar[MsgType] = MsgType.NACK
    code: int
    text: str = ""

    def __post_init__(self) -> None:
        code = _uint("code", self.code, _U8)
        _set(self, "code", _NACK_BY_VALUE.get(code, code))
        if not isinstance(self.text, str):
            raise TypeError("text must be str")
        raw = self.text.encode("utf-8", errors="replace")[:MAX_NACK_TEXT_BYTES]
        # Cutting may split a character: drop the partial one rather than refuse the message.
        _set(self, "text", raw.decode("utf-8", errors="ignore"))

    def encode_payload(self) -> bytes:
        text = self.text.encode("utf-8")
        return _NACK.pack(self.code, len(text)) + text

    @classmethod
    def decode_payload(cls, payload: bytes) -> Self:
        if len(payload) < _NACK.size:
            raise ProtocolError("Nack: payload too short")
        code, n = _NACK.unpack_from(payload)
        text = payload[_NACK.size :]
        _need(text, n, "Nack text")
        return cls(code, text.decode("utf-8"))


@dataclass(frozen=True)
class Hello(_Empty):
    """Liveness ping; the reply's header tells the peer's boot_id. Answered by the endpoint."""

    MSG_TYPE: ClassVar[MsgType] = MsgType.HELLO


@dataclass(frozen=True)
class HelloReply(_Empty):
    """Reply to :class:`Hello`."""

    MSG_TYPE: ClassVar[MsgType] = MsgType.HELLO_REPLY


MESSAGE_CLASSES: dict[MsgType, type[Message]] = {
    cls.MSG_TYPE: cls
    for cls in (
        Apply,
        Applied,
        Measure,
        Readings,
        Move,
        Arrived,
        Trigger,
        TrialReady,
        Feedback,
        Finished,
        StatusRequest,
        StatusReply,
        Nack,
        Hello,
        HelloReply,
    )
}

# Which replies answer which request (Nack answers any).
REPLY_TYPES: dict[MsgType, frozenset[MsgType]] = {
    MsgType.APPLY: frozenset({MsgType.APPLIED, MsgType.NACK}),
    MsgType.MEASURE: frozenset({MsgType.READINGS, MsgType.NACK}),
    MsgType.MOVE: frozenset({MsgType.ARRIVED, MsgType.NACK}),
    MsgType.TRIGGER: frozenset({MsgType.TRIAL_READY, MsgType.FINISHED, MsgType.NACK}),
    MsgType.FEEDBACK: frozenset({MsgType.TRIAL_READY, MsgType.FINISHED, MsgType.NACK}),
    MsgType.STATUS_REQUEST: frozenset({MsgType.STATUS_REPLY, MsgType.NACK}),
    MsgType.HELLO: frozenset({MsgType.HELLO_REPLY, MsgType.NACK}),
}


def is_request(msg_type: int) -> bool:
    """Requests have bit 7 of the type byte clear."""
    return not msg_type & REPLY_BIT


# Hot-path tables: a dict lookup instead of an enum call per datagram.
_MESSAGE_CLASS_SET: frozenset[type[Message]] = frozenset(MESSAGE_CLASSES.values())
_DECODERS: dict[int, tuple[MsgType, Any]] = {
    int(t): (t, cls.decode_payload) for t, cls in MESSAGE_CLASSES.items()
}


# ---------------------------------------------------------------------------------------------
# datagram codec


@dataclass(frozen=True)
class Datagram:
    """A decoded datagram: the header fields and the message.

    ``authenticated`` is True when the datagram carried a tag that verified under the key.
    """

    version: int
    msg_type: MsgType
    sender_role: Role
    flags: int
    boot_id: int
    seq: int
    txn_id: int
    message: Message
    authenticated: bool = False

    @property
    def role(self) -> Role:
        """Alias of ``sender_role``."""
        return self.sender_role

    @property
    def is_request(self) -> bool:
        return self.msg_type.is_request


def encode(
    msg: Message,
    *,
    role: Role | int,
    boot_id: int,
    seq: int,
    txn_id: int,
    key: bytes | None = None,
) -> bytes:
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
    if not (type(boot_id) is int and 0 < boot_id <= _U64):
        boot_id = _header_uint("boot_id", boot_id, _U64, 1)
    if not (type(seq) is int and 0 <= seq <= _U32):
        seq = _header_uint("seq", seq, _U32)
    if not (type(txn_id) is int and 0 <= txn_id <= _U32):
        txn_id = _header_uint("txn_id", txn_id, _U32)
    return _frame(msg, sender, boot_id, seq, txn_id, key)


def encode_trusted(msg: Message, *, role: Role, boot_id: int, seq: int, txn_id: int,
                   key: bytes | None = None) -> bytes:
    """:func:`encode` without checking what its caller guarantees: ``msg`` is one of the
    protocol's messages, ``role`` a :class:`Role`, and ``boot_id``, ``seq`` and ``txn_id`` are
    integers in range (an endpoint's own counters, a txn_id read from a datagram). The size limit
    is still checked (:class:`ProtocolError`). Anything with a ``MSG_TYPE`` and an
    ``encode_payload()`` will do as ``msg`` (an endpoint's reply given as its payload bytes)."""
    return _frame(msg, role, boot_id, seq, txn_id, key)


def _frame(msg: Any, sender: int, boot_id: int, seq: int, txn_id: int, key: bytes | None) -> bytes:
    payload = msg.encode_payload()
    if key is None:
        flags, total = 0, HEADER_SIZE + len(payload)
    elif not key:
        raise ProtocolError("empty key")
    else:
        flags, total = FLAG_AUTH, HEADER_SIZE + len(payload) + TAG_SIZE
    if total > MAX_DATAGRAM:
        raise ProtocolError(f"{MsgType(msg.MSG_TYPE).name} needs {total} bytes, more than the "
                            f"{MAX_DATAGRAM}-byte limit")
    data = _HEADER.pack(MAGIC, VERSION, msg.MSG_TYPE, sender, flags, boot_id, seq, txn_id, len(payload)) + payload
    if key is not None:
        data += compute_tag(key, data)
    return data


def _header_uint(name: str, value: Any, maximum: int, minimum: int = 0) -> int:
    try:
        return _uint(name, value, maximum, minimum)
    except (ValueError, TypeError) as exc:
        raise ProtocolError(f"cannot encode header: {exc}") from None


# What a malformed payload can make a parser raise; everything listed becomes ProtocolError.
_PARSE_ERRORS = (
    struct.error,
    ValueError,  # includes UnicodeDecodeError and json.JSONDecodeError
    TypeError,
    OverflowError,
    IndexError,
    KeyError,
    RecursionError,  # deeply nested JSON
)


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
    msg_type, role, flags, boot_id, seq, txn_id, body_end = _check_frame(data)
    tagged = bool(flags & FLAG_AUTH)
    if tagged:
        if key is None:
            raise AuthenticationError("tagged datagram but no key configured")
        if not verify_tag(key, data[:body_end], data[body_end:]):
            raise AuthenticationError("bad authentication tag")
    elif require_auth:
        raise AuthenticationError("datagram is not authenticated")
    (mtype, decode_payload), sender = _identify(msg_type, role, boot_id)
    try:
        message = decode_payload(data[HEADER_SIZE:body_end])
    except ProtocolError:
        raise
    except _PARSE_ERRORS as exc:
        raise ProtocolError(f"{mtype.name}: malformed payload ({exc})") from None
    # every header field was checked above: build the frozen dataclass without re-running __init__
    return _trusted(
        Datagram,
        {
            "version": VERSION,
            "msg_type": mtype,
            "sender_role": sender,
            "flags": flags,
            "boot_id": boot_id,
            "seq": seq,
            "txn_id": txn_id,
            "message": message,
            "authenticated": tagged,
        },
    )


def peek_plain(data: bytes) -> tuple[int, Role, int, int, bytes] | None:
    """``(msg_type, sender_role, boot_id, txn_id, payload)`` of a datagram without a tag whose
    header :func:`decode` would accept, else None (decode it to learn why). The payload is not
    parsed: the caller decodes it with its message class's ``decode_payload``."""
    if type(data) is not bytes:
        return None
    try:
        msg_type, role, flags, boot_id, seq, txn_id, body_end = _check_frame(data)
        if flags:
            return None
        _, sender = _identify(msg_type, role, boot_id)
    except ProtocolError:
        return None
    return msg_type, sender, boot_id, txn_id, data[HEADER_SIZE:body_end]


def _check_frame(data: bytes) -> tuple[int, int, int, int, int, int, int]:
    """The header's structure and the datagram's length; the fields as read."""
    if len(data) > MAX_DATAGRAM:
        raise ProtocolError(f"datagram of {len(data)} bytes exceeds {MAX_DATAGRAM}")
    if len(data) < HEADER_SIZE:
        raise ProtocolError(f"datagram of {len(data)} bytes is shorter than the header")
    magic, version, msg_type, role, flags, boot_id, seq, txn_id, plen = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise ProtocolError("bad magic")
    if version != VERSION:
        raise ProtocolError(f"unsupported protocol version {version}")
    if flags & ~_FLAGS_KNOWN:
        raise ProtocolError(f"reserved flag bits set (0x{flags:02x})")
    expected = HEADER_SIZE + plen + (TAG_SIZE if flags & FLAG_AUTH else 0)
    if len(data) != expected:
        raise ProtocolError(f"length mismatch: {len(data)} bytes, header says {expected}")
    return msg_type, role, flags, boot_id, seq, txn_id, HEADER_SIZE + plen


def _identify(msg_type: int, role: int, boot_id: int) -> tuple[tuple[MsgType, Any], Role]:
    entry = _DECODERS.get(msg_type)
    if entry is None:
        raise ProtocolError(f"unknown message type 0x{msg_type:02x}")
    sender = _ROLE_BY_VALUE.get(role)
    if sender is None:
        raise ProtocolError(f"unknown sender role {role}")
    if boot_id == 0:
        raise ProtocolError("boot_id must be non-zero")
    return entry, sender
