"""Typed field codecs: each field type of the protocol knows its bytes and has ONE validator,
used by the message constructors (on Python values) and by the decoder (on unpacked wire values).

A field fills one attribute (or a few that share bytes: the Feedback flag byte, a configuration's
count, width and bitmap). ``fmt`` is its part of the payload's fixed struct; a ``tail`` field also
owns the variable-length bytes that end the payload (after the fixed part, whose last items, such
as a length, are its own). Validators raise ``ValueError``/``TypeError``; the constructor turns
them into LocalProtocolError, the decoder into RemoteProtocolError.
"""

from __future__ import annotations

import enum
import json as _json
import math
import operator
import struct
from collections.abc import Mapping
from typing import Any

import numpy as np

NAN = math.nan  # the one NaN object every NaN field holds: messages compare and hash by their fields
_PRINTABLE_ASCII = bytes(range(0x20, 0x7F))  # " " .. "~"
_STATE_BYTES = {bits: bytes(range(1 << bits)) for bits in range(1, 9)}  # the byte values of a bits-bit state
_isfinite = math.isfinite
_FMT_MAX = {"B": 0xFF, "H": 0xFFFF, "I": 0xFFFF_FFFF, "Q": 0xFFFF_FFFF_FFFF_FFFF}


def uint(name: str, value: Any, maximum: int, minimum: int = 0) -> int:
    if type(value) is int and minimum <= value <= maximum:
        return value
    if isinstance(value, bool):
        raise TypeError(f"{name} must be an integer, not bool")
    v = operator.index(value)  # rejects floats, accepts numpy integers
    if not minimum <= v <= maximum:
        raise ValueError(f"{name}={v} out of range [{minimum}, {maximum}]")
    return v


class Field:
    fmt = ""
    tail = False
    trusted = False  # what ``fmt`` unpacks is a valid value as it is: the decoder checks nothing
    plain = False  # one attribute, one struct item, as it is (``to_wire`` is ``(value,)``)

    def check(self, name: str, value: Any) -> Any:
        """The value normalised (e.g. a list to a tuple), or ValueError/TypeError."""
        return value

    def to_wire(self, value: Any) -> tuple:
        """The ``fmt`` items (and for a tail field, the tail bytes as one last item)."""
        return (value,)

    def from_wire(self, name: str, items: tuple, rest: bytes) -> Any:
        """The value of the unpacked ``items`` (and ``rest``, the tail), validated like ``check``."""
        return self.check(name, items[0])


class UInt(Field):
    """An unsigned integer of ``fmt`` ("B", "H", "I", "Q"), within [minimum, maximum]."""

    plain = True

    def __init__(self, fmt: str, minimum: int = 0, maximum: int | None = None) -> None:
        self.fmt, self.minimum, self.maximum = fmt, minimum, _FMT_MAX[fmt] if maximum is None else maximum
        self.trusted = minimum == 0 and self.maximum == _FMT_MAX[fmt]

    def check(self, name: str, value: Any) -> int:
        return uint(name, value, self.maximum, self.minimum)

    def from_wire(self, name: str, items: tuple, rest: bytes) -> int:
        return uint(name, items[0], self.maximum, self.minimum)


class Code(Field):
    """A u8 naming a member of ``enum_cls``; ``strict``: only known members (else any u8, the known
    ones as members, so new codes do not break old peers)."""

    fmt, plain = "B", True

    def __init__(self, enum_cls: type[enum.IntEnum], *, strict: bool) -> None:
        self.members = {int(m): m for m in enum_cls}
        self.enum_cls, self.strict = enum_cls, strict

    def check(self, name: str, value: Any) -> int:
        member = self.members.get(uint(name, value, 0xFF))
        if member is None and self.strict:
            raise ValueError(f"{name}={value} is no {self.enum_cls.__name__}")
        return value if member is None else member


class F64(Field):
    """A float64: finite, or with ``nan`` also NaN ("unknown"), never infinite."""

    fmt, plain = "d", True

    def __init__(self, *, nan: bool) -> None:
        self.nan = nan

    def check(self, name: str, value: Any) -> float:
        v = float(value)
        if _isfinite(v):
            return v
        if v != v and self.nan:
            return NAN
        raise ValueError(f"{name} must be finite{' or NaN' if self.nan else ''}, got {v}")

    def from_wire(self, name: str, items: tuple, rest: bytes) -> float:
        v = items[0]
        return v if _isfinite(v) else self.check(name, v)


class Position(Field):
    """x, y, z in metres, three finite float64."""

    fmt = "ddd"

    def check(self, name: str, value: Any) -> tuple[float, float, float]:
        xyz = tuple(map(float, value))
        if len(xyz) != 3:
            raise ValueError(f"{name} must have 3 coordinates, got {len(xyz)}")
        if not all(map(_isfinite, xyz)):
            raise ValueError(f"{name} must be finite, got {xyz}")
        return xyz  # type: ignore[return-value]

    def to_wire(self, value: tuple) -> tuple:
        return value

    def from_wire(self, name: str, items: tuple, rest: bytes) -> tuple[float, float, float]:
        return self.check(name, items)


class Digests(Field):
    """``count`` u64 digests, one per section of the experiment (0: not given, not compared)."""

    def __init__(self, count: int) -> None:
        self.count, self.fmt = count, "Q" * count

    def check(self, name: str, value: Any) -> tuple[int, ...]:
        digests = tuple(value)
        if len(digests) != self.count:
            raise ValueError(f"{name} must have {self.count} digests, got {len(digests)}")
        return tuple(uint(name, d, _FMT_MAX["Q"]) for d in digests)

    def to_wire(self, value: tuple) -> tuple:
        return value

    def from_wire(self, name: str, items: tuple, rest: bytes) -> tuple[int, ...]:
        return items  # u64 as unpacked: every value is valid


class Flags(Field):
    """Booleans sharing one byte, one bit each; the other bits are reserved (zero)."""

    fmt = "B"

    def __init__(self, *bits: int) -> None:
        combos = [tuple(bool(i >> j & 1) for j in range(len(bits))) for i in range(1 << len(bits))]
        self.byte_of = {c: sum(b for b, v in zip(bits, c) if v) for c in combos}
        self.value_of = {byte: c for c, byte in self.byte_of.items()}

    def check(self, name: str, value: tuple) -> tuple[bool, ...]:
        for v in value:
            if type(v) is not bool:
                break
        else:
            if value in self.byte_of:
                return value
        for v in value:
            if not isinstance(v, (bool, np.bool_)):
                raise TypeError(f"{name} must be bool, got {type(v).__name__}")
        return tuple(map(bool, value))

    def to_wire(self, value: tuple) -> tuple:
        return (self.byte_of[value],)

    def from_wire(self, name: str, items: tuple, rest: bytes) -> tuple[bool, ...]:
        value = self.value_of.get(items[0])
        if value is None:
            raise ValueError(f"reserved flag bits set (0x{items[0]:02x})")
        return value


class Label(Field):
    """Printable ASCII of at most ``max_bytes`` bytes, after a u8 length."""

    fmt, tail = "B", True

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max_bytes

    def check(self, name: str, value: Any) -> str:
        if not isinstance(value, str):
            raise TypeError(f"{name} must be str")
        # isascii and isprintable together are exactly " " <= c <= "~" for every character
        if len(value) > self.max_bytes or not (value.isascii() and value.isprintable()):
            raise ValueError(f"{name} must be printable ASCII of at most {self.max_bytes} bytes")
        return value

    def to_wire(self, value: str) -> tuple:
        return len(value), value.encode("ascii")

    def from_wire(self, name: str, items: tuple, rest: bytes) -> str:
        if len(rest) != items[0] or len(rest) > self.max_bytes or rest.translate(None, _PRINTABLE_ASCII):
            raise ValueError(f"{name} must be printable ASCII of at most {self.max_bytes} bytes, as long as its "
                             f"length byte says")
        return rest.decode("ascii")


class Text(Field):
    """UTF-8 after a u8 length; the constructor cuts a longer text to 255 bytes on a character
    boundary rather than refuse the message (a refusal's text is for logs)."""

    fmt, tail = "B", True

    def check(self, name: str, value: Any) -> str:
        if not isinstance(value, str):
            raise TypeError(f"{name} must be str")
        return value.encode("utf-8", errors="replace")[:0xFF].decode("utf-8", errors="ignore")

    def to_wire(self, value: str) -> tuple:
        raw = value.encode("utf-8")
        return len(raw), raw

    def from_wire(self, name: str, items: tuple, rest: bytes) -> str:
        if len(rest) != items[0]:
            raise ValueError(f"{name}: {len(rest)} bytes, its length byte says {items[0]}")
        return rest.decode("utf-8")


_F64_STRUCTS: dict[int, struct.Struct] = {}  # n -> ">nd"; n is bounded by the datagram size


def _f64s(n: int) -> struct.Struct:
    st = _F64_STRUCTS.get(n)
    if st is None:
        st = _F64_STRUCTS[n] = struct.Struct(f">{n}d")
    return st


class F64List(Field):
    """1 to ``max_count`` finite float64 after a u16 count."""

    fmt, tail = "H", True

    def __init__(self, max_count: int) -> None:
        self.max_count = max_count

    def check(self, name: str, value: Any) -> tuple[float, ...]:
        values = tuple(map(float, value)) if isinstance(value, (tuple, list)) else \
            tuple(np.asarray(value, dtype=np.float64).ravel().tolist())
        if not 1 <= len(values) <= self.max_count:
            raise ValueError(f"{name} must hold 1..{self.max_count} values, got {len(values)}")
        if not all(map(_isfinite, values)):
            raise ValueError(f"{name} must be finite")
        return values

    def to_wire(self, value: tuple) -> tuple:
        return len(value), _f64s(len(value)).pack(*value)

    def from_wire(self, name: str, items: tuple, rest: bytes) -> tuple[float, ...]:
        n = items[0]
        if len(rest) != 8 * n or not 1 <= n <= self.max_count:
            raise ValueError(f"{name}: {len(rest)} bytes for {n} values, expected 8 each and 1..{self.max_count}")
        values = _f64s(n).unpack(rest)
        if not all(map(_isfinite, values)):
            raise ValueError(f"{name} must be finite")
        return values


class Counts(Field):
    """0 to ``max_count`` (index u8, count u32) pairs after a u8 count: a tuple of pairs, in order,
    each index once (the shared virtual clock's messages sent per participant); with ``runs``, an
    index may come again, but not twice in a row, and no count is 0 (the senders of a node's
    messages in the order they were sent)."""

    fmt, tail = "B", True
    _PAIR = struct.Struct(">BI")

    def __init__(self, max_count: int, *, runs: bool = False) -> None:
        self.max_count, self.runs = max_count, runs

    def check(self, name: str, value: Any) -> tuple:
        pairs = tuple((uint(name, i, 0xFF), uint(name, n, 0xFFFF_FFFF)) for i, n in value)
        if len(pairs) > self.max_count:
            raise ValueError(f"{name} must hold at most {self.max_count} pairs")
        if self.runs:
            if any(n == 0 for _, n in pairs) or any(a[0] == b[0] for a, b in zip(pairs, pairs[1:])):
                raise ValueError(f"{name}: runs of one index, none empty, none twice in a row")
        elif len({i for i, _ in pairs}) != len(pairs):
            raise ValueError(f"{name} must hold at most {self.max_count} pairs, each index once")
        return pairs

    def to_wire(self, value: tuple) -> tuple:
        return len(value), b"".join(self._PAIR.pack(i, n) for i, n in value)

    def from_wire(self, name: str, items: tuple, rest: bytes) -> tuple:
        n = items[0]
        if len(rest) != 5 * n:
            raise ValueError(f"{name}: {len(rest)} bytes for {n} pairs, expected 5 each")
        return self.check(name, [self._PAIR.unpack_from(rest, 5 * k) for k in range(n)])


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


class States(Field):
    """A RIS configuration as it goes on the wire: (n_elements u16, bits_per_element u8, bitmap of
    ``bits_per_element`` bits per element, MSB first, element 0 first, zero padded). With
    ``optional``, (0, 0, b"") is "no configuration"."""

    fmt, tail = "HB", True

    def __init__(self, max_bits: int, *, optional: bool) -> None:
        self.max_bits, self.optional = max_bits, optional

    def of(self, states: Any, bits: Any) -> tuple[int, int, bytes]:
        """(n, bits, packed) of a configuration given as alphabet indices (None: absent)."""
        if states is None and self.optional:
            return 0, 0, b""
        bits = uint("bits_per_element", bits, self.max_bits, 1)
        arr = np.asarray(states)
        if arr.ndim != 1:
            raise ValueError(f"states must be one-dimensional, got shape {arr.shape}")
        if arr.dtype.kind == "b":
            arr = arr.astype(np.uint8)
        elif arr.size and arr.dtype.kind not in "iu":
            raise TypeError(f"states must be integers, got dtype {arr.dtype}")
        if not 1 <= arr.size <= 0xFFFF:
            raise ValueError(f"n_elements={arr.size} out of range [1, 65535]")
        # (u)int8, as a controller keeps them: every byte one of the alphabet's, checked as bytes
        # (two numpy reductions cost more than the packing; with the endpoint's peer lookups: 7 % of
        # the loop's CPU per trial, one Apply a trial)
        if arr.dtype.itemsize == 1:
            bad = arr.tobytes().translate(None, _STATE_BYTES[bits])
        else:
            bad = arr.min() < 0 or arr.max() >= (1 << bits)
        if bad:
            raise ValueError(f"states must be in [0, {(1 << bits) - 1}] for {bits} bit(s)")
        return int(arr.size), bits, pack_states(arr.astype(np.uint8, copy=False), bits)

    def check(self, name: str, value: tuple) -> tuple[int, int, bytes]:
        n, bits, packed = value
        n, bits, packed = uint("n_elements", n, 0xFFFF), uint("bits_per_element", bits, 0xFF), bytes(packed)
        if n == 0 and self.optional:
            if bits or packed:
                raise ValueError("an absent configuration has bits or states")
            return 0, 0, b""
        if n == 0:
            raise ValueError("n_elements=0")
        if not 1 <= bits <= self.max_bits:
            raise ValueError(f"bits_per_element={bits}")
        if len(packed) != (n * bits + 7) // 8:
            raise ValueError(f"states: {len(packed)} bytes, expected {(n * bits + 7) // 8}")
        pad = 8 * len(packed) - n * bits
        if pad and packed[-1] & ((1 << pad) - 1):
            raise ValueError("non-zero padding bits after the last element state")
        return n, bits, packed

    def to_wire(self, value: tuple) -> tuple:
        return value

    def from_wire(self, name: str, items: tuple, rest: bytes) -> tuple[int, int, bytes]:
        return self.check(name, (items[0], items[1], rest))


# --- JSON ------------------------------------------------------------------------------------------


def _reject_constant(name: str) -> None:
    raise ValueError(f"JSON constant {name} not allowed")


def _unique_object(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    obj = dict(pairs)
    if len(obj) != len(pairs):
        raise ValueError("duplicate key in JSON object")
    return obj


def json_loads(data: bytes) -> Any:
    return _json.loads(data.decode("utf-8"), parse_constant=_reject_constant, object_pairs_hook=_unique_object)


class Json(Field):
    """A JSON object in UTF-8, the whole tail, kept as its normalised text (sorted keys, no NaN or
    infinity, tuples become lists), so a message compares equal to what the peer decodes. What the
    object holds is its users' business (Telemetry's schema: :mod:`ris_core.net.telemetry`)."""

    tail = True

    def check(self, name: str, value: Any) -> bytes:
        if isinstance(value, bytes):  # a text (an unpickled message's): read like the wire's
            return self.from_wire(name, (), value)
        obj = {} if value is None else value
        if not isinstance(obj, Mapping):
            raise TypeError(f"the JSON object must be a mapping, got {type(obj).__name__}")
        if not all(isinstance(k, str) for k in obj):
            raise TypeError("the JSON object's keys must be str")
        return _json.dumps(dict(obj), allow_nan=False, ensure_ascii=False, separators=(",", ":"),
                           sort_keys=True).encode()

    def to_wire(self, value: bytes) -> tuple:
        return (value,)

    def from_wire(self, name: str, items: tuple, rest: bytes) -> bytes:
        obj = json_loads(rest)
        if not isinstance(obj, dict):
            raise ValueError("payload is not a JSON object")
        return self.check(name, obj)
