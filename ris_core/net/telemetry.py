"""Telemetry for the live view: loop events batched into :class:`~ris_core.net.protocol.Telemetry`
datagrams (sans-IO: no socket, no clock; the sender passes ``now``).

A loop of a thousand trials per second cannot afford a datagram per trial, and polling ``status``
cannot show every trial's bit. So each daemon appends its loop events to a
:class:`TelemetryBatcher` (a list append per event) and, every ``network.telemetry_interval_s``
(and sooner when a batch is full), turns what has gathered into as few datagrams as fit
:data:`~ris_core.net.protocol.MAX_DATAGRAM`, the daemon's current state riding on the last one. The
datagrams are notifications: never answered, never retransmitted, so a slow or absent monitor costs
the loop nothing more. A lost batch loses its events (the monitor counts the gap in ``seq``); the
run directory, not the monitor, is the record.

A batch is one JSON object (docs/watch.md)::

    {"v": 1, "source": "ue_agent", "seq": 17, "t": 1766000000.25, "t_prev": 1766000000.2,
     "events": [["trial", 3, 12, "G1_4", 0, -61.2, -63.0], ...], "state": {...}, "dropped": 0}

``t`` and ``t_prev`` are the sender's wall clock at this batch and the one before: the events of a
batch happened between them, in order (they carry no time of their own: the loop reads no clock for
them). Element states travel as text, one hexadecimal digit per element (K <= 16 states, the
protocol's 4 bits per element at most): ``"0110..."``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from ris_core.net.auth import TAG_SIZE
from ris_core.net.protocol import HEADER_SIZE, MAX_DATAGRAM, Telemetry

__all__ = ["TELEMETRY_VERSION", "endpoint_summary", "MAX_PAYLOAD", "MAX_STATES_SENT", "TelemetryBatcher", "encode_states",
           "decode_states", "states_text", "num", "ENDPOINT_DROPS", "ENDPOINT_COUNTERS", "Decimator", "SAMPLES_PER_BATCH",
           "SOURCES",
           "MAX_TEXT", "MAX_PATH_TEXT", "TelemetryError", "validate_batch"]

TELEMETRY_VERSION = 1
MAX_PAYLOAD = MAX_DATAGRAM - HEADER_SIZE - TAG_SIZE  # what one authenticated datagram carries
_HEX = np.frombuffer(b"0123456789abcdef", dtype=np.uint8)

# A configuration travels as one character per element; the controller's state carries two (shown
# and kept) in one datagram. Larger boards send none: the view then shows counts, power and the
# map, not the element states (docs/watch.md).
MAX_STATES_SENT = 3500

# A continuous scan's timeline rows sent to the live view per batch, at most (Decimator).
SAMPLES_PER_BATCH = 64

# The daemons that send telemetry, by the name a batch's "source" gives.
SOURCES = ("ue_agent", "controller", "emulator")

# A name a batch carries (a step, a phase, a subgroup's label): short, printable text.
MAX_TEXT = 64
# A run's output directory, as the ue-agent was given it: longer printable text.
MAX_PATH_TEXT = 512

# The endpoint counters that are datagrams dropped on arrival (docs/protocol.md §6), summed as "drops"
# (bad_acks are drops too, but shown on their own: they say whether someone forges Acks).
ENDPOINT_DROPS = ("malformed", "unauthenticated", "replayed", "stale_boot", "dropped_unknown_peer", "wrong_role",
                  "wrong_version")
# The endpoint counters a daemon reports in its telemetry state and the live view and /metrics sum
# over the daemons: this list is the one place to add one (docs/protocol.md §7 for the Ack ones).
# retransmissions are resends after a timeout with no Ack: on a link without loss, 0;
# spurious_retransmissions are those the server's answer showed needless (a stalled host, §7).
ENDPOINT_COUNTERS = ("retransmissions", "drops", "timeouts", "silences", "send_errors",
                     "acks_sent", "acks_received", "ack_waits", "reasks", "bad_acks", "spurious_retransmissions")


def encode_states(states: Any) -> str:
    """An element-state vector (alphabet indices, 0..15) as text: one hex digit per element."""
    arr = np.asarray(states, dtype=np.uint8)
    if arr.size and int(arr.max()) > 15:
        raise ValueError("telemetry carries at most 16 states per element")
    return _HEX[arr].tobytes().decode("ascii")


def states_text(states: Any) -> str | None:
    """:func:`encode_states`, or None for a board too large to send (``MAX_STATES_SENT``)."""
    return None if np.size(states) > MAX_STATES_SENT else encode_states(states)


def decode_states(text: str) -> np.ndarray:
    """The inverse of :func:`encode_states`; ``ValueError`` for anything but hex digits."""
    if not isinstance(text, str):
        raise ValueError("states must be a string of hex digits")
    raw = np.frombuffer(text.encode("ascii", errors="strict"), dtype=np.uint8)
    digits = np.where(raw <= ord("9"), raw - ord("0"), raw - ord("a") + 10).astype(np.int16)
    if raw.size and (((raw < ord("0")) | ((raw > ord("9")) & (raw < ord("a"))) | (raw > ord("f"))).any()):
        raise ValueError("states must be a string of hex digits")
    return digits.astype(np.uint8)


def num(value: float) -> float | None:
    """A float for JSON: NaN (unknown, e.g. a hardware run's ground truth) becomes null."""
    return value if value == value and not math.isinf(value) else None


class TelemetryBatcher:
    """Loop events of one daemon, gathered and cut into :class:`Telemetry` messages.

    ``add(event)`` takes a JSON-able list whose first item names the kind; it returns True once
    ``max_events`` are waiting (the shell then flushes at once instead of waiting for its timer).
    More than ``max_pending`` waiting (the shell holds them until the monitor is there) drops the
    oldest, counted in ``dropped``: a monitor that comes late gets the latest events; so is an
    event too large for a datagram on its own.
    """

    def __init__(self, source: str, *, max_payload: int = MAX_PAYLOAD, max_events: int = 256,
                 max_pending: int = 20_000) -> None:
        self.source = source
        self.max_payload = max_payload
        self.max_events = max_events
        self.max_pending = max_pending
        self.seq = 0
        self.dropped = 0
        self.batches = 0
        self._events: list[list] = []
        self._t_prev: float | None = None

    def add(self, event: list) -> bool:
        events = self._events
        events.append(event)
        if len(events) > self.max_pending:
            cut = len(events) - self.max_pending // 2  # halve at once: amortised O(1) per event
            del events[:cut]
            self.dropped += cut
        return len(events) >= self.max_events

    @property
    def pending(self) -> int:
        return len(self._events)

    def flush(self, now: float, state: Mapping[str, Any] | None = None) -> list[Telemetry]:
        """The messages carrying every event gathered since the last flush, in order, ``state``
        on the last one (a batch with no events still carries the state: the monitor's view of
        the counters and of a daemon that waits)."""
        events, self._events = self._events, []
        t_prev = now if self._t_prev is None else self._t_prev
        self._t_prev = now
        out: list[Telemetry] = []
        self._emit(events, None if state is None else dict(state), now, t_prev, out)
        self.batches += len(out)
        return out

    def _try(self, events: list, state: dict | None, now: float, t_prev: float) -> Telemetry | None:
        """One message (serialised once, by the normalising constructor), or None when it does
        not fit a datagram or holds something JSON cannot carry."""
        try:
            msg = Telemetry({"v": TELEMETRY_VERSION, "source": self.source, "seq": self.seq + 1, "t": now,
                             "t_prev": t_prev, "dropped": self.dropped, "events": events, "state": state})
        except (TypeError, ValueError):
            return None
        if len(msg.encode_payload()) > self.max_payload:
            return None
        self.seq += 1
        return msg

    def _emit(self, events: list, state: dict | None, now: float, t_prev: float, out: list) -> None:
        """Usually one message; a batch too large for a datagram is cut in halves, in order, the
        state on the last part; an event that cannot travel even alone is dropped and counted."""
        msg = self._try(events, state, now, t_prev)
        if msg is not None:
            out.append(msg)
            return
        if not events:
            if state is not None:  # the state alone cannot travel (a daemon's bug): the batch still does
                self._emit([], None, now, t_prev, out)
            return
        if len(events) == 1:
            alone = self._try(events, None, now, t_prev) if state is not None else None
            if alone is None:
                self.dropped += 1  # cannot travel even alone: e.g. states of > ~8000 elements, or a NaN
            else:
                out.append(alone)
            if state is not None:
                self._emit([], state, now, t_prev, out)
            return
        half = len(events) // 2
        self._emit(events[:half], None, now, t_prev, out)
        self._emit(events[half:], state, now, t_prev, out)


class Decimator:
    """Which of a stream of frequent events go to the monitor: at most ``per_batch`` per batch.

    ``keep(batch)`` is asked once per event with the batcher's current ``seq`` (it changes when a
    batch goes out). At each new batch the stride k is set from how many events the previous
    batch was offered, so that about ``per_batch`` of them go; then every k-th event is kept, up
    to ``per_batch``. A few integer operations per event: a loop of a thousand timeline rows per
    second (100 per 100 ms batch) sends about every second one, and the shape of the power along
    the path survives (a cap alone would send the first 64 and leave a gap).
    """

    def __init__(self, per_batch: int = SAMPLES_PER_BATCH) -> None:
        if per_batch < 1:
            raise ValueError("per_batch must be at least 1")
        self.per_batch = per_batch
        self.stride = 1
        self.skipped = 0
        self._batch: int | None = None
        self._offered = 0
        self._kept = 0

    def keep(self, batch: int) -> bool:
        if batch != self._batch:  # a batch went out since the last event: a new stride
            if self._batch is not None:
                self.stride = max(1, -(-self._offered // self.per_batch))
            self._batch = batch
            self._offered = self._kept = 0
        self._offered += 1
        if (self._offered - 1) % self.stride or self._kept >= self.per_batch:
            self.skipped += 1
            return False
        self._kept += 1
        return True


# --- the schema: what the monitor accepts (docs/watch.md) --------------------------------------------
#
# A batch comes off the network: authenticated, but from a daemon whose bug (or a peer holding the
# key) may put anything in it. ``validate_batch`` is the one place that says what each value may be;
# the monitor keeps only what it returns, so nothing downstream converts a value that could fail.

_MAX_COUNT = 2**53  # integers JSON carries exactly (and a browser's Number holds)
_MAX_REAL = 2**1000  # an integer given as a number: one a float holds


class TelemetryError(ValueError):
    """A batch that does not follow the telemetry schema; the message names the value."""


# Each check takes one value and gives it as kept, or raises TelemetryError saying what was
# expected; the caller adds where (a batch of 256 events is checked in well under a millisecond).

def _count(v: Any) -> int:
    if v.__class__ is not int or not 0 <= v <= _MAX_COUNT:  # (bool is not int here)
        raise TelemetryError(f"expected a count (an integer >= 0), got {v!r:.40}")
    return v


def _opt_count(v: Any) -> int | None:
    return None if v is None else _count(v)


def _real(v: Any) -> float:
    if v.__class__ is int and -_MAX_REAL <= v <= _MAX_REAL:  # (a JSON integer can be too large for a float)
        return float(v)
    if v.__class__ is not float or not math.isfinite(v):
        raise TelemetryError(f"expected a finite number, got {v!r:.40}")
    return v


def _opt_real(v: Any) -> float | None:
    return None if v is None else _real(v)


def _text(v: Any) -> str:
    if v.__class__ is not str or len(v) > MAX_TEXT or not v.isprintable():
        raise TelemetryError(f"expected printable text of at most {MAX_TEXT} characters")
    return v


def _path_text(v: Any) -> str:
    if v.__class__ is not str or len(v) > MAX_PATH_TEXT or not v.isprintable():
        raise TelemetryError(f"expected printable text of at most {MAX_PATH_TEXT} characters")
    return v


def _hex(v: Any) -> str:
    if v.__class__ is not str or not 0 < len(v) <= MAX_TEXT or v.strip("0123456789abcdef"):
        raise TelemetryError(f"expected hex digits, at most {MAX_TEXT}")
    return v


def _flag(v: Any) -> int:
    if v.__class__ is not int and v.__class__ is not bool or v not in (0, 1):
        raise TelemetryError(f"expected 0 or 1, got {v!r:.40}")
    return int(v)


def _states(v: Any) -> str | None:
    if v is None:
        return None
    if v.__class__ is not str or len(v) > MAX_STATES_SENT or v.strip("0123456789abcdef"):
        raise TelemetryError(f"expected element states as hex digits, at most {MAX_STATES_SENT}")
    return v


def _point(v: Any) -> list[float] | None:
    if v is None:
        return None
    if v.__class__ is not list or len(v) != 3:
        raise TelemetryError("expected three coordinates")
    return [_real(c) for c in v]


def _known_fields(v: Any, checks: Mapping[str, Callable[[Any], Any]]) -> dict:
    """The keys of ``v`` that ``checks`` knows, each checked (others are left out, not passed on)."""
    if not isinstance(v, Mapping):
        raise TelemetryError("expected an object")
    out = {}
    for k, check in checks.items():
        if k in v:
            try:
                out[k] = check(v[k])
            except TelemetryError as exc:
                raise TelemetryError(f"{k}: {exc}") from None
    return out


def _counters(v: Any) -> dict[str, int]:
    return _known_fields(v, {k: _count for k in _COUNTERS})


_COUNTERS = ENDPOINT_COUNTERS  # endpoint_summary's

# Each event kind: the fields after the kind, then those a daemon may leave off (older senders).
# A field beyond those, or an event of a kind not listed (a newer daemon's), is not kept.
_EVENTS = {
    "trial": ((_count, _count, _text, _flag, _opt_real, _opt_real), (_opt_real,)),  # ..., scan time (moving)
    "position": ((_count, _opt_real), (_opt_real, _count)),  # index, measured, truth, trials
    "sample": ((_count, _real, _opt_real, _opt_real, _text, _count, _opt_real, _opt_real), ()),
    "kept": ((_count, _states), ()),
}
_FIELDS = {kind: (len(required), required + optional) for kind, (required, optional) in _EVENTS.items()}

# A daemon's state: each key the monitor reads; any other key is not kept.
_STATE = {
    "step": _text, "phase": _text, "scan_mode": _text,
    "position_index": _count, "positions_total": _count, "positions_recorded": _count,
    "trial": _count, "trials": _count, "adaptations": _count, "kept_flips": _count, "reverted": _count,
    "samples": _count, "controller_silent": _count, "config_id": _opt_count,
    "threshold_dbm": _opt_real, "scan_time_s": _opt_real, "path_duration_s": _opt_real,
    "ue_x_m": _opt_real, "ue_y_m": _opt_real, "position_m": _point,
    "shown": _states, "kept": _states, "counters": _counters,
    # the ue-agent's run: which one (a new hash, or a new ue-agent process, is a new run in the
    # view), where it records, and whether it has ended ("running", "complete", "interrupted")
    "run_hash": _hex, "out_dir": _path_text, "algorithm": _text, "run_status": _text, "resumed_at": _count,
    # several UEs (`ues:`): the UE's label; the wire header's instance tells the UEs apart
    "ue_id": _text,
}


def _event(ev: Any) -> list | None:
    if ev.__class__ is not list or not ev or ev[0].__class__ is not str:
        raise TelemetryError("expected a list, its kind first")
    fields = _FIELDS.get(ev[0])
    if fields is None:
        return None
    required, checks = fields
    if len(ev) - 1 < required:
        raise TelemetryError(f"a {ev[0]} event has {required} fields at least")
    return [ev[0], *(check(v) for check, v in zip(checks, ev[1:]))]


def _state(st: Any) -> dict | None:
    if st is None:
        return None
    return _known_fields(st, _STATE)


def _field(check, v: Any, where: str):
    try:
        return check(v)
    except TelemetryError as exc:
        raise TelemetryError(f"{where}: {exc}") from None


def validate_batch(batch: Any) -> dict[str, Any]:
    """A telemetry batch as the monitor keeps it: every value checked against the schema above
    (``TelemetryError`` naming the first one that is not as documented), keys and event kinds the
    monitor does not read left out. What it returns needs no further checking: counts are ints,
    numbers finite floats, names bounded printable text, element states hex digits."""
    if not isinstance(batch, Mapping):
        raise TelemetryError("a batch is a JSON object")
    source = batch.get("source")
    if source not in SOURCES:
        raise TelemetryError(f"source: expected one of {', '.join(SOURCES)}")
    events = batch.get("events")
    if events.__class__ is not list:
        raise TelemetryError("events: expected a list")
    kept = []
    for i, ev in enumerate(events):
        ev = _field(_event, ev, f"events[{i}]")
        if ev is not None:
            kept.append(ev)
    return {"v": _field(_count, batch.get("v"), "v"), "source": source,
            "seq": _field(_count, batch.get("seq"), "seq"), "t": _field(_real, batch.get("t"), "t"),
            "t_prev": _field(_real, batch.get("t_prev"), "t_prev"),
            "dropped": _field(_count, batch.get("dropped", 0), "dropped"), "events": kept,
            "state": _field(_state, batch.get("state"), "state")}


def endpoint_summary(counters: Mapping[str, int]) -> dict[str, int]:
    """The endpoint counters the live view shows (``ENDPOINT_COUNTERS``): retransmissions, drops
    (datagrams refused on arrival, summed), timeouts, silent peers, send errors and the Acks'."""
    return {k: sum(counters.get(d, 0) for d in ENDPOINT_DROPS) if k == "drops" else counters.get(k, 0)
            for k in ENDPOINT_COUNTERS}
