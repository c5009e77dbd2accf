"""The protocol's messages as a table: each message is a frozen dataclass whose ``WIRE`` lists
its fields in wire order with their codec (:mod:`ris_core.net.wire.fields`). The codec validates a
field the same way whether a constructor or the decoder asks; encode and decode are the table's,
written once here, not once per message. ``SENDERS`` says which role may send which message and
``REPLY_TYPES`` which replies answer which request; the endpoint core enforces both.
"""

from __future__ import annotations

import dataclasses
import enum
import operator
from typing import Any, ClassVar, Self

import numpy as np

from ris_core.errors import LocalProtocolError
from ris_core.net.wire import fields as F
from ris_core.net.wire.codec import compile_codec

MAX_DATAGRAM = 8192  # whole datagram, header and tag included
HEADER_SIZE = 38
MAX_LABEL_BYTES = 32
MAX_NACK_TEXT_BYTES = 255
MAX_BITS_PER_ELEMENT = 4
# Readings payload = 26 fixed bytes + 8 per reading; must fit an authenticated datagram (tag 32 bytes).
MAX_READINGS = (MAX_DATAGRAM - HEADER_SIZE - 32 - 26) // 8  # 1012
REPLY_BIT = 0x80
FEEDBACK_WORSE = 0x01
FEEDBACK_ABOVE_THRESHOLD = 0x02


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
    INVITE = 0x42  # controller -> UE: join a joint adaptation (several UEs, controller.sharing joint)
    CLOCK_ASK = 0x43  # controller or UE -> emulator: my turn is done, the next one (the shared virtual clock)
    TELEMETRY = 0x50  # a notification: never answered, never retransmitted
    HELLO_REPLY = 0x81
    STATUS_REPLY = 0x82
    RUN_STARTED = 0x83
    APPLIED = 0x90
    READINGS = 0xA0
    ARRIVED = 0xB0
    TRIAL_READY = 0xC0
    FINISHED = 0xC1
    INVITE_REPLY = 0xC2
    CLOCK_GRANT = 0xC3
    ACK = 0x80  # work in progress: the final reply will follow (docs/protocol.md §7)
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


class ClockStep(enum.IntEnum):
    """What a :class:`ClockGrant` lets a daemon's node do at the granted instant (the steps of
    ``LocalNet.run``, ris_core/node/vclock.py)."""

    START = 1  # node.start(now): a UE's run begins
    TIMER = 2  # node.handle_timer(now): its timers due by now fire, then its events
    PROCESS = 3  # node.process(now): the events sent to it
    END = 4  # the run is over: the clock stops
    ABORT = 5  # a daemon of the run fell silent (``expect``: its participant index); the run stops
    LOST = 6  # UE ``peer`` left the run (dead): ``expect`` of its messages count here; requests to it fail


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
    WRONG_EXPERIMENT = 10  # StartRun: this daemon's config differs in a section the run depends on


# The field types of the protocol, each with its one validator.
U32, U64 = F.UInt("I"), F.UInt("Q")
TRIAL = F.UInt("H", 1)  # trials are 1-based
N_READINGS = F.UInt("H", 1, MAX_READINGS)
F64_NAN = F.F64(nan=True)  # NaN = unknown
POSITION = F.Position()
# The sections of a config whose digests StartRun carries, in wire order (ris_core.records.rundir
# makes them; the controller and the emulator each compare those that decide what they do).
EXPERIMENT_SECTIONS = ("scenario", "scan", "controller", "sounder", "emulator")
DIGESTS = F.Digests(len(EXPERIMENT_SECTIONS))
LABEL = F.Label(MAX_LABEL_BYTES)
STATES = F.States(MAX_BITS_PER_ELEMENT, optional=False)
OPTIONAL_STATES = F.States(MAX_BITS_PER_ELEMENT, optional=True)
_CONFIG = ("n_elements", "bits_per_element", "packed_states")

_new = object.__new__
_CHECK_ERRORS = (ValueError, TypeError, OverflowError)


class Message:
    """Base of every message: a frozen dataclass (see :func:`_message`) whose ``WIRE`` is its
    payload, field by field in wire order: ``(attribute or attributes, codec)``.

    From that table :func:`_message` writes, as :mod:`dataclasses` writes ``__init__``, the
    validating constructor (``_init``; ``__init__`` too unless a class writes its own), and
    ``encode_payload``/``decode_payload``: straight-line code, because they run for every datagram.
    """

    __slots__ = ()
    MSG_TYPE: ClassVar[MsgType]
    WIRE: ClassVar[tuple] = ()
    FIELDS: ClassVar[tuple[str, ...]] = ()
    _KEY: ClassVar[Any]

    @property
    def is_request(self) -> bool:
        return self.MSG_TYPE.is_request

    def _init(self, *values: Any) -> None:
        raise NotImplementedError  # written by _message

    def encode_payload(self) -> bytes:
        raise NotImplementedError  # written by _message

    @classmethod
    def decode_payload(cls, payload: bytes) -> Self:
        """The message of ``payload``; ValueError (or a struct error) for anything not well formed."""
        raise NotImplementedError  # written by _message

    def __reduce__(self) -> tuple:
        return _rebuild, (type(self), tuple(getattr(self, n) for n in self.FIELDS))

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return self._KEY(self) == other._KEY(other)  # NaN fields hold fields.NAN: equal to itself

    def __hash__(self) -> int:
        return hash((self.MSG_TYPE, self._KEY(self)))


def _frozen(self: Message, name: str, *value: Any) -> None:
    raise dataclasses.FrozenInstanceError(f"cannot assign to field {name!r} of {type(self).__name__}")


def _rebuild(cls: type[Message], values: tuple) -> Message:
    """Unpickling: the fields back, checked again (which also makes a NaN the one fields.NAN)."""
    obj = _new(cls)
    obj._init(*values)
    return obj


def _message(msg_type: MsgType):
    """Make a message class of ``msg_type``: a frozen dataclass and its codec from ``WIRE``."""

    def wrap(cls: type) -> type:
        cls.MSG_TYPE = msg_type
        # a base's hand-written __init__ (a message given as states or as a mapping) or __repr__ stays
        own = [c.__dict__ for c in cls.__mro__[:-1] if c is not Message]
        init = any("__init__" in d for d in own)
        cls = dataclasses.dataclass(frozen=True, slots=True, eq=False, init=False,
                                    repr=not any("__repr__" in d for d in own))(cls)
        # (3.11's frozen __setattr__ meets a TypeError in super() once slots=True rebuilt the class)
        cls.__setattr__, cls.__delattr__ = _frozen, _frozen
        cls.FIELDS = tuple(f.name for f in dataclasses.fields(cls))
        assert {n for names, _ in cls.WIRE for n in ((names,) if isinstance(names, str) else names)} == set(cls.FIELDS)
        if init:
            cls.__init__ = next(d["__init__"] for d in own if "__init__" in d)
        compile_codec(cls, _new, LocalProtocolError, _CHECK_ERRORS)
        cls._KEY = operator.attrgetter(*cls.FIELDS) if cls.FIELDS else staticmethod(lambda obj: ())
        return cls

    return wrap


def _configuration(cls: type, states: Any, bits: Any, packed: Any, n_elements: Any, codec: F.States) -> tuple:
    """(n_elements, bits_per_element, packed_states) from states (or from the bitmap as it goes on the wire)."""
    try:
        return (n_elements, bits, packed) if packed is not None else codec.of(states, bits)
    except _CHECK_ERRORS as exc:
        raise LocalProtocolError(f"{cls.__name__}: {exc}") from None


class _Configured(Message):
    """A message carrying a RIS configuration, kept as it goes on the wire (``packed_states``:
    ``bits_per_element`` bits per element, MSB first, element 0 first, zero padded). ``states``
    unpacks it: a read-only uint8 array of alphabet indices in layout order (None: none carried)."""

    __slots__ = ()

    @property
    def has_configuration(self) -> bool:
        return self.n_elements > 0  # type: ignore[attr-defined]

    @property
    def states(self) -> np.ndarray | None:
        n = self.n_elements  # type: ignore[attr-defined]
        return None if n == 0 else F.unpack_states(self.packed_states, n, self.bits_per_element)  # type: ignore

    def __repr__(self) -> str:
        shown = ", ".join(f"{n}={getattr(self, n)!r}" for n in self.FIELDS if n != "packed_states")
        return f"{type(self).__name__}({shown})"


class _StatesMessage(_Configured):
    """Shared body of :class:`Apply` and :class:`Applied`: configuration ``config_id``."""

    __slots__ = ()
    WIRE = (("config_id", U32), (_CONFIG, STATES))

    def __init__(self, config_id: int, states: Any = None, bits_per_element: int = 1, *,
                 packed: bytes | None = None, n_elements: int | None = None) -> None:
        self._init(config_id, *_configuration(type(self), states, bits_per_element, packed, n_elements, STATES))

    @classmethod
    def echo(cls, other: _StatesMessage) -> Self:
        """This message type with ``other``'s config_id and configuration (the Applied of an Apply)."""
        return cls(other.config_id, packed=other.packed_states, n_elements=other.n_elements,
                   bits_per_element=other.bits_per_element)


@_message(MsgType.APPLY)
class Apply(_StatesMessage):
    """Controller -> RIS: show configuration ``config_id``. Reply: :class:`Applied`."""

    config_id: int
    n_elements: int
    bits_per_element: int
    packed_states: bytes


@_message(MsgType.APPLIED)
class Applied(_StatesMessage):
    """RIS -> controller: the configuration now shown (echo of what the RIS displays)."""

    config_id: int
    n_elements: int
    bits_per_element: int
    packed_states: bytes


# --- the sounder and the positioner ---------------------------------------------------------------


@_message(MsgType.MEASURE)
class Measure(Message):
    """UE -> sounder: take ``n_readings`` power readings now. Reply: :class:`Readings`."""

    position_index: int
    measurement_index: int
    n_readings: int = 1
    WIRE = (("position_index", U32), ("measurement_index", U32), ("n_readings", N_READINGS))


@_message(MsgType.READINGS)
class Readings(Message):
    """Sounder -> UE: received power readings in dBm (float64 on the wire, finite).

    float64 rather than float32: a reading is what the UE's single-bit decision compares, so the
    UE must decide on exactly the number the sounder produced.

    ``truth_dbm`` is the emulator's noise-free model power (NaN = unknown, e.g. real hardware): it
    is recorded for evaluation and must never drive a decision. ``time_s`` is the instant the
    readings were taken on the sounder's clock (the emulator's emulated time; NaN = unknown).
    """

    position_index: int
    measurement_index: int
    readings_dbm: tuple[float, ...]
    truth_dbm: float = F.NAN
    time_s: float = F.NAN
    WIRE = (("position_index", U32), ("measurement_index", U32), ("truth_dbm", F64_NAN), ("time_s", F64_NAN),
            ("readings_dbm", F.F64List(MAX_READINGS)))


@_message(MsgType.MOVE)
class Move(Message):
    """UE -> positioner: go to ``position_m`` (x, y, z in metres, float64). Reply: :class:`Arrived`."""

    position_index: int
    position_m: tuple[float, float, float]
    WIRE = (("position_index", U32), ("position_m", POSITION))


@_message(MsgType.ARRIVED)
class Arrived(Message):
    """Positioner -> UE: now at ``position_m`` (the position actually reached), at ``time_s`` on
    the positioner's clock (NaN = unknown)."""

    position_index: int
    position_m: tuple[float, float, float]
    time_s: float = F.NAN
    WIRE = (("position_index", U32), ("position_m", POSITION), ("time_s", F64_NAN))


# --- the feedback loop ----------------------------------------------------------------------------


@_message(MsgType.TRIGGER)
class Trigger(Message):
    """UE -> controller: "my power is below threshold, adapt". Carries no power and no position.

    Reply: :class:`TrialReady` for trial 1 (or :class:`Finished` / :class:`Nack`).
    """

    adaptation_id: int
    WIRE = (("adaptation_id", U32),)


@_message(MsgType.TRIAL_READY)
class TrialReady(Message):
    """Controller -> UE: trial ``trial`` (1-based) is applied on the RIS; measure now.

    ``label`` names the changed subgroup for logs (printable ASCII, at most 32 bytes, e.g. "G1_3").
    """

    adaptation_id: int
    trial: int
    label: str = ""
    WIRE = (("adaptation_id", U32), ("trial", TRIAL), ("label", LABEL))


@_message(MsgType.FEEDBACK)
class Feedback(Message):
    """UE -> controller: the single bit for trial ``trial``.

    ``worse`` is True when the power measured for this trial is below the power of the
    configuration kept so far (so the controller reverts). ``above_threshold`` is only read when
    the optional early stop is enabled. Reply: next :class:`TrialReady` or :class:`Finished`.
    """

    adaptation_id: int
    trial: int
    worse: bool
    above_threshold: bool = False
    WIRE = (("adaptation_id", U32), ("trial", TRIAL),
            (("worse", "above_threshold"), F.Flags(FEEDBACK_WORSE, FEEDBACK_ABOVE_THRESHOLD)))


@_message(MsgType.FINISHED)
class Finished(_Configured):
    """Controller -> UE: the adaptation is over after ``trials`` trials; the kept configuration
    ``config_id`` is shown on the RIS, and carried here (``states``) so the UE can record it."""

    adaptation_id: int
    trials: int
    reason: FinishReason
    config_id: int
    n_elements: int
    bits_per_element: int
    packed_states: bytes
    WIRE = (("adaptation_id", U32), ("trials", F.UInt("H")), ("reason", F.Code(FinishReason, strict=True)),
            ("config_id", U32), (_CONFIG, OPTIONAL_STATES))

    def __init__(self, adaptation_id: int, trials: int, reason: FinishReason, config_id: int = 0,
                 states: Any = None, bits_per_element: int = 1, *, packed: bytes | None = None,
                 n_elements: int = 0) -> None:
        self._init(adaptation_id, trials, reason, config_id,
                   *_configuration(Finished, states, bits_per_element, packed, n_elements, OPTIONAL_STATES))


@_message(MsgType.INVITE)
class Invite(Message):
    """Controller -> UE (``controller.sharing: joint``): join joint adaptation ``adaptation`` (the
    controller's number, for logs) another UE asked for. The UE joins at its next hold measurement
    with a :class:`Trigger` of its own, then answers; or answers once its scan is over. Reply:
    :class:`InviteReply`. Not a ``Hello``, which the endpoint answers itself (docs/protocol.md
    §4.7a, §4.11): an invitation is the node's, answered late and exactly once."""

    adaptation: int
    WIRE = (("adaptation", U32),)


@_message(MsgType.INVITE_REPLY)
class InviteReply(Message):
    """UE -> controller: the answer to :class:`Invite`. ``adaptation_id`` is the UE's own id of the
    adaptation it asked for with its ``Trigger`` (so the controller waits for that Trigger, which
    may arrive after this reply over UDP); 0: it will not join (its scan is over)."""

    adaptation_id: int
    WIRE = (("adaptation_id", U32),)

    @property
    def joined(self) -> bool:
        return self.adaptation_id != 0


@_message(MsgType.CLOCK_ASK)
class ClockAsk(Message):
    """Controller or UE -> emulator, under the shared virtual clock (several UEs on the emulated
    clock, docs/protocol.md §4.7b): turn ``turn`` is done (0: joining), the node's next timer is at
    ``timer_s`` (NaN: none), whether it ``stopped`` (1; 2: with an error, which stops the run), and it sent ``sent``: per participant index (0 the
    emulator, 1 the controller, 2 + i UE i), in the order it first sent to each, how many requests
    and replies of the run. Held until the daemon's next turn: the reply is its :class:`ClockGrant`."""

    turn: int
    timer_s: float
    stopped: int
    sent: tuple
    WIRE = (("turn", U32), ("timer_s", F64_NAN), ("stopped", F.UInt("B", 0, 2)), ("sent", F.Counts(255)))


@_message(MsgType.CLOCK_GRANT)
class ClockGrant(Message):
    """Emulator -> controller or UE: turn ``turn``: do ``step`` at virtual instant ``now_s``, once
    ``expect`` requests and replies of the run (in all, since it joined) have reached the node.
    ``order``: who sent the messages this turn hands it, in the order they were sent, as runs of
    (participant index, count) (their arrival order, from several senders, is the host's). A LOST
    turn names the UE that left in ``peer`` (NO_PEER otherwise), ``expect`` being then the
    messages of that UE, in all, that count at the node (one it sent as it died is not counted)."""

    turn: int
    step: int
    now_s: float
    expect: int
    peer: int = 255
    order: tuple = ()
    WIRE = (("turn", U32), ("step", F.Code(ClockStep, strict=True)), ("now_s", F.F64(nan=False)), ("expect", U32),
            ("peer", F.UInt("B", 0, 255)), ("order", F.Counts(255, runs=True)))


@_message(MsgType.START_RUN)
class StartRun(_Configured):
    """UE -> controller and emulator: run ``run_id`` (the run directory's hash) begins. Without a
    configuration the controller starts from its seeded initial configuration, so the same run
    twice gives the same rows; with one (a resumed run) it starts from that kept configuration.
    ``experiment`` holds the UE's digest of each of ``EXPERIMENT_SECTIONS`` (0: not compared); a
    peer whose own differ in a section it depends on refuses the run (``Nack(WRONG_EXPERIMENT)``).
    Reply: :class:`RunStarted` (from the controller once the RIS shows it)."""

    run_id: int
    experiment: tuple
    n_elements: int
    bits_per_element: int
    packed_states: bytes
    WIRE = (("run_id", U64), ("experiment", DIGESTS), (_CONFIG, OPTIONAL_STATES))

    def __init__(self, run_id: int, states: Any = None, bits_per_element: int = 1, *, packed: bytes | None = None,
                 n_elements: int = 0, experiment: Any = (0,) * len(EXPERIMENT_SECTIONS)) -> None:
        self._init(run_id, experiment,
                   *_configuration(StartRun, states, bits_per_element, packed, n_elements, OPTIONAL_STATES))

    @property
    def digests(self) -> dict[str, int]:
        return dict(zip(EXPERIMENT_SECTIONS, self.experiment))


@_message(MsgType.RUN_STARTED)
class RunStarted(_Configured):
    """Controller -> UE: run ``run_id`` starts from configuration ``config_id`` (``states``).
    Emulator -> UE: its experiment is the run's (``config_id`` 0, no configuration)."""

    run_id: int
    config_id: int
    n_elements: int
    bits_per_element: int
    packed_states: bytes
    WIRE = (("run_id", U64), ("config_id", U32), (_CONFIG, OPTIONAL_STATES))

    def __init__(self, run_id: int, config_id: int, states: Any = None, bits_per_element: int = 1, *,
                 packed: bytes | None = None, n_elements: int = 0) -> None:
        self._init(run_id, config_id,
                   *_configuration(RunStarted, states, bits_per_element, packed, n_elements, OPTIONAL_STATES))


# --- status, telemetry, refusals, liveness --------------------------------------------------------


class _JsonMessage(Message):
    """A JSON object (UTF-8), normalised through JSON at construction (tuples become lists, keys
    must be strings, no NaN/inf), so it compares equal to what the peer decodes."""

    __slots__ = ()
    WIRE = (("text", F.Json()),)

    def __init__(self, json: Any = None) -> None:
        self._init(json)  # the codec turns the mapping into its normalised text

    @property
    def json(self) -> dict[str, Any]:
        return F.json_loads(self.text)  # type: ignore[attr-defined]

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.json!r})"


@_message(MsgType.STATUS_REPLY)
class StatusReply(_JsonMessage):
    """Daemon -> requester: a JSON object of counters and state."""

    text: bytes


@_message(MsgType.TELEMETRY)
class Telemetry(_JsonMessage):
    """Daemon -> MONITOR: a batch of loop events as a JSON object. A notification: never answered
    and never retransmitted, so a slow or absent monitor costs the loop one datagram per batch."""

    text: bytes


@_message(MsgType.NACK)
class Nack(Message):
    """Reply when a request cannot be served.

    ``code`` is any u8 (known ones become :class:`NackCode`); ``text`` is UTF-8, cut to 255 bytes
    at construction.
    """

    code: int
    text: str = ""
    WIRE = (("code", F.Code(NackCode, strict=False)), ("text", F.Text()))


@_message(MsgType.ACK)
class Ack(Message):
    """Server -> requester: the request of this ``txn_id`` is being served; stop retransmitting it.

    ``expected_us`` is the server's expected service time, counted from when it received the
    request (0: unknown); the header's ``hold_us`` is how long it held the request before this Ack.
    The final reply follows; the requester asks again (same txn_id) if it does not arrive about
    one RTO after the announced time (docs/protocol.md §7)."""

    expected_us: int = 0
    WIRE = (("expected_us", U32),)


@_message(MsgType.STATUS_REQUEST)
class StatusRequest(Message):
    """Any -> any daemon: report counters and state. Reply: :class:`StatusReply`."""


@_message(MsgType.HELLO)
class Hello(Message):
    """Liveness ping; the reply's header tells the peer's boot_id. Answered by the endpoint."""


@_message(MsgType.HELLO_REPLY)
class HelloReply(Message):
    """Reply to :class:`Hello`."""


MESSAGE_CLASSES: dict[MsgType, type[Message]] = {
    cls.MSG_TYPE: cls
    for cls in (Apply, Applied, Measure, Readings, Move, Arrived, Trigger, TrialReady, Feedback, Finished, Invite,
                InviteReply, ClockAsk, ClockGrant, StartRun, RunStarted, StatusRequest, StatusReply, Telemetry, Nack, Hello, HelloReply, Ack)
}

# Which replies answer which request (Nack answers any).
REPLY_TYPES: dict[MsgType, frozenset[MsgType]] = {
    MsgType.APPLY: frozenset({MsgType.APPLIED, MsgType.NACK}),
    MsgType.MEASURE: frozenset({MsgType.READINGS, MsgType.NACK}),
    MsgType.MOVE: frozenset({MsgType.ARRIVED, MsgType.NACK}),
    MsgType.TRIGGER: frozenset({MsgType.TRIAL_READY, MsgType.FINISHED, MsgType.NACK}),
    MsgType.FEEDBACK: frozenset({MsgType.TRIAL_READY, MsgType.FINISHED, MsgType.NACK}),
    MsgType.INVITE: frozenset({MsgType.INVITE_REPLY, MsgType.NACK}),
    MsgType.CLOCK_ASK: frozenset({MsgType.CLOCK_GRANT, MsgType.NACK}),
    MsgType.START_RUN: frozenset({MsgType.RUN_STARTED, MsgType.NACK}),
    MsgType.STATUS_REQUEST: frozenset({MsgType.STATUS_REPLY, MsgType.NACK}),
    MsgType.HELLO: frozenset({MsgType.HELLO_REPLY, MsgType.NACK}),
}

_ANY = frozenset(Role)
_DAEMONS = frozenset({Role.CONTROLLER, Role.UE, Role.EMULATOR, Role.DEVICE})
_RIS = _SOUNDER = _POSITIONER = frozenset({Role.EMULATOR, Role.DEVICE})  # the emulator, or a hardware bridge

# Which roles may send which message (docs/protocol.md §3): only the controller drives the RIS, only
# the UE measures, moves and drives the loop. The endpoint core drops (and counts, ``wrong_role``)
# a datagram whose header role is not listed for its type, before it acts on anything.
SENDERS: dict[MsgType, frozenset[Role]] = {
    MsgType.HELLO: _ANY, MsgType.HELLO_REPLY: _ANY, MsgType.NACK: _ANY, MsgType.ACK: _DAEMONS,
    MsgType.STATUS_REQUEST: _ANY, MsgType.STATUS_REPLY: _DAEMONS,
    MsgType.START_RUN: frozenset({Role.UE}), MsgType.RUN_STARTED: frozenset({Role.CONTROLLER, Role.EMULATOR}),
    MsgType.APPLY: frozenset({Role.CONTROLLER}), MsgType.APPLIED: _RIS,
    MsgType.MEASURE: frozenset({Role.UE}), MsgType.READINGS: _SOUNDER,
    MsgType.MOVE: frozenset({Role.UE}), MsgType.ARRIVED: _POSITIONER,
    MsgType.TRIGGER: frozenset({Role.UE}), MsgType.FEEDBACK: frozenset({Role.UE}),
    MsgType.TRIAL_READY: frozenset({Role.CONTROLLER}), MsgType.FINISHED: frozenset({Role.CONTROLLER}),
    # the one request a UE serves for the loop: only the controller invites, only the UE answers
    MsgType.INVITE: frozenset({Role.CONTROLLER}), MsgType.INVITE_REPLY: frozenset({Role.UE}),
    # the shared virtual clock: the emulator keeps it, the others ask it for their turns
    MsgType.CLOCK_ASK: frozenset({Role.CONTROLLER, Role.UE}), MsgType.CLOCK_GRANT: frozenset({Role.EMULATOR}),
    MsgType.TELEMETRY: frozenset({Role.CONTROLLER, Role.UE, Role.EMULATOR}),
}
assert set(SENDERS) == set(MsgType) == set(MESSAGE_CLASSES)

# The longest service a requester waits for once the server acknowledged a request (docs/protocol.md
# §7): an Ack announcing more is refused, and no Ack stretches a wait beyond it. Hello is never
# acknowledged (the endpoint answers it at once). A table moving metres, a board switching and
# a sounder averaging take seconds; beyond these, something is wrong and the request times out.
MAX_SERVICE_S: dict[MsgType, float] = {
    MsgType.HELLO: 0.0, MsgType.STATUS_REQUEST: 2.0, MsgType.START_RUN: 30.0, MsgType.APPLY: 10.0,
    MsgType.MEASURE: 30.0, MsgType.MOVE: 120.0, MsgType.TRIGGER: 10.0, MsgType.FEEDBACK: 10.0,
    MsgType.INVITE: 30.0,  # until the UE's next hold tick: a hold period, bounded as a Measure
    MsgType.CLOCK_ASK: 0.0,  # never acknowledged: held until the daemon's turn, on one host
}
assert set(MAX_SERVICE_S) == set(REQUEST_TYPES)
