"""The testbed's datagram endpoint as a sans-IO state machine: no sockets, no clock, no asyncio.

One :class:`EndpointCore` per daemon socket holds the client transactions, the reply cache, the
replay window, what it knows of its peers' boots, one RTT estimate per peer and request type, and
the counters. It is driven the way aioquic drives a QUIC connection:

- ``receive_datagram(data, addr, now)`` for every datagram read;
- ``send_request(addr, message, now) -> txn_id``, ``send_reply(request, message)``,
  ``send_notification(addr, message)``, ``cancel_request(txn_id)``;
- ``datagrams_to_send(now)``: the ``(bytes, addr)`` pairs to transmit now;
- ``get_timer()`` / ``handle_timer(now)``: when to call back, and the retransmission timers;
- ``next_event()``: what happened (:class:`RequestReceived`, :class:`ReplyReceived`,
  :class:`RequestFailed`, :class:`PeerSilent`, :class:`PeerRestarted`,
  :class:`NotificationReceived`), in order.

Nothing a peer sends can raise out of :meth:`EndpointCore.receive_datagram`: every datagram that
is malformed, unauthenticated, replayed, addressed to another boot of ours, from a role with no
configured address, or of a type its role may not send (``SENDERS``) is dropped and counted.

Rules it enforces (docs/protocol.md §5-§7):

- Replies go to the address configured for the requester's role, never to the source address, so
  a spoofed source cannot turn a daemon into a reflector.
- Every datagram but ``Hello`` names the receiver's boot (``peer_boot_id``). A request addressed
  to another boot (0 before the sender has heard from us, or a previous life's) is answered
  ``Nack(WRONG_BOOT)``, whose header tells our boot; the client core then sends the request again
  at once under the same txn_id. So datagrams recorded before a daemon restarted are refused after
  it restarts, whichever daemon it is. Those answers are rate-limited per source address
  (:mod:`ris_core.net.ratelimit`): a recorded first contact stays valid for every boot, and beyond the
  bound a flood of its replays is dropped unanswered (counted in ``wrong_boot_limited`` too).
- A retransmitted request is answered from the reply cache, never executed twice.
- Retransmission timeouts follow RFC 6298 per peer and request type, with Karn's rule and a
  capped backoff (:mod:`ris_core.net.transaction`).
"""

from __future__ import annotations

import secrets
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

from ris_core.net.auth import AuthenticationError, ReplayWindow
from ris_core.errors import LocalProtocolError, RemoteProtocolError
from ris_core.net.ratelimit import SourceLimiter
from ris_core.net.protocol import (
    EPHEMERAL_ROLES, REPLY_TYPES, REQUEST_TYPES, SENDERS, UNKNOWN_BOOT, HelloReply, Message, MsgType, Nack, NackCode, Role,
    decode, frame,
)
from ris_core.net.transaction import CacheStatus, ReplyCache, RetransmissionPolicy, RttEstimator

__all__ = [
    "Addr", "EndpointCore", "RequestReceived", "ReplyReceived", "RequestFailed", "PeerSilent", "PeerRestarted",
    "NotificationReceived", "DatagramDropped", "FailureReason", "COUNTER_NAMES", "new_boot_id",
]

Addr = tuple[str, int]
_U32 = 0xFFFF_FFFF

COUNTER_NAMES = (
    "datagrams_in", "datagrams_out", "malformed", "unauthenticated", "replayed", "stale_boot", "unknown_boot",
    "boot_syncs",
    "retransmissions", "duplicates", "timeouts", "silences", "dropped_unknown_peer", "late_replies",
    "unmatched_replies", "handler_errors", "notifications", "peer_restarts", "wrong_boot_limited", "wrong_role",
)


def new_boot_id() -> int:
    """Microseconds since the epoch: non-zero and larger after every restart."""
    return max(time.time_ns() // 1000, 1)


# --- events ----------------------------------------------------------------------------------------


@dataclass(slots=True, eq=False)
class RequestReceived:
    """A new request (not a retransmission) to serve: answer it with
    :meth:`EndpointCore.send_reply` (now or later), or :meth:`EndpointCore.decline` it."""

    peer_role: Role
    boot_id: int
    txn_id: int
    message: Message
    authenticated: bool
    addr: Addr  # the source address: for logs only, never for replies
    received_at: float  # when it arrived: a reply tells the requester how long it was held

    @property
    def key(self) -> tuple[int, int, int]:
        return (int(self.peer_role), self.boot_id, self.txn_id)


@dataclass(slots=True)
class ReplyReceived:
    txn_id: int
    peer_role: Role
    boot_id: int
    message: Message
    rtt_s: float  # from the first transmission to this reply
    hold_s: float = 0.0  # how long the peer says it held the request (within rtt_s)


class FailureReason:
    """Why a request failed (:class:`RequestFailed`)."""

    TRIES = "tries"  # every try went unanswered
    TIMEOUT = "timeout"  # the request's overall timeout passed
    CLOSED = "closed"  # the endpoint was closed


@dataclass(slots=True)
class RequestFailed:
    txn_id: int
    request_type: MsgType
    reason: str
    detail: str


@dataclass(slots=True)
class PeerSilent:
    """A persistent request went unanswered for a whole ladder of tries; it goes on."""

    txn_id: int
    request_type: MsgType
    waited_s: float


@dataclass(slots=True)
class PeerRestarted:
    peer_role: Role
    boot_id: int


@dataclass(slots=True)
class DatagramDropped:
    """A datagram acted on nothing; ``reason`` is the counter it went to (for debug logs)."""

    reason: str
    addr: Addr
    detail: str = ""


@dataclass(slots=True)
class NotificationReceived:
    peer_role: Role
    boot_id: int
    message: Message


# --- the client side of one request ----------------------------------------------------------------


class _Transaction:
    __slots__ = ("txn_id", "addr", "message", "request_type", "allowed", "peer_role", "started_at", "tries",
                 "next_at", "deadline", "persist", "max_tries", "silences", "timeout_s", "karn_ok", "syncs")

    def __init__(self, txn_id: int, addr: Addr, message: Message, now: float, peer_role: Role | None,
                 max_tries: int, timeout_s: float | None, persist: bool) -> None:
        self.txn_id = txn_id
        self.addr = addr
        self.message = message
        self.request_type = message.MSG_TYPE
        self.allowed = REPLY_TYPES.get(message.MSG_TYPE, frozenset())
        self.peer_role = peer_role
        self.started_at = now
        self.tries = 0
        self.next_at = now
        self.deadline = None if timeout_s is None else now + timeout_s
        self.timeout_s = timeout_s
        self.persist = persist
        self.max_tries = max_tries
        self.silences = 0
        self.karn_ok = True  # False once sent twice: its reply is no RTT sample
        self.syncs = 0  # WRONG_BOOT answers, each followed by an immediate retransmission

    def due_at(self) -> float:
        return self.next_at if self.deadline is None or self.next_at < self.deadline else self.deadline


# --- the core ----------------------------------------------------------------------------------------


class EndpointCore:
    """See the module docstring. ``reply_address`` maps each requester role this endpoint serves
    to the address its replies go to; requests from any other role are dropped unserved."""

    def __init__(self, role: Role, *, boot_id: int | None = None, key: bytes | None = None,
                 require_auth: bool = False, reply_address: dict[Role, Addr] | None = None,
                 policy: RetransmissionPolicy | None = None, reply_cache_size: int = 1024,
                 replay_window: int = 2048, first_txn_id: int | None = None, recent_txns: int = 1024,
                 wrong_boot_limiter: SourceLimiter | None = None) -> None:
        if require_auth and key is None:
            raise ValueError("require_auth needs a key")
        self.role = Role(role)
        self.boot_id = new_boot_id() if boot_id is None else boot_id
        self.policy = policy or RetransmissionPolicy()
        self.reply_address: dict[Role, Addr] = {r: a for r, a in (reply_address or {}).items() if a is not None}
        self.counters: dict[str, int] = dict.fromkeys(COUNTER_NAMES, 0)
        self.peer_boot_ids: dict[Role, int] = {}
        self.last_heard: dict[Role, float] = {}
        self._key = key
        self._require_auth = require_auth
        self._seq = 0
        self._previous_boots: set[int] = set()  # boots this process left when its seq ran out
        self._addr_boot: dict[Addr, int] = {}  # the boot each peer address answered from last
        self._pending: dict[int, _Transaction] = {}
        self._next_id = secrets.randbelow(_U32) + 1 if first_txn_id is None else first_txn_id
        self._recent: deque[int] = deque(maxlen=recent_txns)
        self._recent_set: set[int] = set()
        self._rtt: dict[tuple[Addr, MsgType], RttEstimator] = {}
        self._cache = ReplyCache(reply_cache_size)
        self._replay = ReplayWindow(replay_window)
        self._wrong_boot_limiter = SourceLimiter() if wrong_boot_limiter is None else wrong_boot_limiter
        self._outbox: list[tuple[bytes, Addr]] = []
        self._events: deque[Any] = deque()

    # --- the aioquic-shaped API --------------------------------------------------------------------

    def datagrams_to_send(self, now: float | None = None) -> list[tuple[bytes, Addr]]:
        out, self._outbox = self._outbox, []
        self.counters["datagrams_out"] += len(out)
        return out

    def next_event(self) -> Any | None:
        return self._events.popleft() if self._events else None

    def get_timer(self) -> float | None:
        """When :meth:`handle_timer` must next be called (None: nothing pending)."""
        return min((t.due_at() for t in self._pending.values()), default=None)

    def handle_timer(self, now: float) -> None:
        for tx in [t for t in self._pending.values() if t.due_at() <= now]:
            if tx.deadline is not None and now >= tx.deadline:
                what = f"no reply for {tx.timeout_s:g} s"
                self._fail(tx, FailureReason.TIMEOUT, what)
            elif tx.tries >= tx.max_tries and not tx.persist:
                self._fail(tx, FailureReason.TRIES, f"no reply after {tx.tries} tries")
            elif tx.next_at <= now:
                if tx.persist and tx.tries and tx.tries % tx.max_tries == 0:
                    # A whole ladder unanswered: say so (the shell warns) and keep trying under the
                    # same txn_id, so a reply that was lost is answered from the peer's reply cache
                    # and the request is never executed twice.
                    tx.silences += 1
                    self.counters["silences"] += 1
                    self._events.append(PeerSilent(tx.txn_id, tx.request_type, now - tx.started_at))
                self.counters["retransmissions"] += 1
                self._transmit(tx, now)

    def send_request(self, addr: Addr, message: Message, now: float, *, peer_role: Role | None = None,
                     txn_id: int | None = None, max_tries: int | None = None, timeout_s: float | None = None,
                     persist: bool = False) -> int:
        """Start a request to ``addr`` and return its txn_id; its reply comes as a
        :class:`ReplyReceived` (a :class:`Nack` included), or a :class:`RequestFailed`.

        With ``peer_role`` replies from other roles are ignored. ``persist`` (which needs
        ``timeout_s``) keeps one transaction going past its tries, with a :class:`PeerSilent`
        after every ladder, until ``timeout_s``. ``txn_id`` continues an earlier transaction of
        the same request (the peer's reply cache then answers it).
        Raises ``ValueError`` for bad arguments, :class:`LocalProtocolError` if it cannot be encoded.
        """
        if not isinstance(message, Message) or message.MSG_TYPE not in REQUEST_TYPES:
            raise ValueError(f"{type(message).__name__} is not a request message")
        tries = self.policy.max_tries if max_tries is None else max_tries
        if type(tries) is not int or tries < 1:
            raise ValueError("max_tries must be an integer >= 1")
        if timeout_s is not None and not timeout_s > 0:
            raise ValueError("timeout_s must be > 0")
        if persist and timeout_s is None:
            raise ValueError("a persistent request needs timeout_s")
        if txn_id is None:
            txn_id = self._allocate_id()
        elif not 0 < txn_id <= _U32 or txn_id in self._pending:
            raise ValueError(f"txn_id {txn_id} is not a free u32")
        tx = _Transaction(txn_id, tuple(addr), message, now, peer_role, tries, timeout_s, persist)
        self._transmit(tx, now)  # encodes first: an unencodable message leaves no state behind
        self._pending[txn_id] = tx
        return txn_id

    def cancel_request(self, txn_id: int) -> bool:
        tx = self._pending.pop(txn_id, None)
        if tx is None:
            return False
        self._remember(txn_id)
        return True

    def send_reply(self, request: RequestReceived, message: Message, now: float | None = None) -> None:
        """Answer ``request`` (once); a reply type that cannot answer it becomes ``Nack(INTERNAL)``.
        ``now`` tells the requester how long the request was held (None: answered at once)."""
        allowed = REPLY_TYPES.get(request.message.MSG_TYPE, frozenset())
        if not isinstance(message, Message) or message.MSG_TYPE not in allowed:
            self.counters["handler_errors"] += 1
            message = Nack(NackCode.INTERNAL, f"bad reply type {type(message).__name__}")
        addr = self.reply_address[request.peer_role]
        hold_us = 0 if now is None else min(max(int((now - request.received_at) * 1e6), 0), _U32)
        try:
            data = self._encode(message, request.txn_id, request.boot_id, hold_us)
        except LocalProtocolError:
            self.counters["handler_errors"] += 1
            message = Nack(NackCode.INTERNAL, "reply could not be encoded")
            data = self._encode(message, request.txn_id, request.boot_id, hold_us)
        self._outbox.append((data, addr))
        self._cache.complete(request.key, message)

    def decline(self, request: RequestReceived) -> None:
        """Send nothing: a retransmission of ``request`` is served afresh."""
        self._cache.abandon(request.key)

    def send_notification(self, addr: Addr, message: Message) -> None:
        """Fire and forget (e.g. :class:`~ris_core.net.protocol.Telemetry` to a monitor)."""
        if not message.MSG_TYPE.is_notification:
            raise ValueError(f"{type(message).__name__} is not a notification")
        self._outbox.append((self._encode(message, 0, self._addr_boot.get(tuple(addr), UNKNOWN_BOOT)), tuple(addr)))

    def fail_all(self, reason: str = FailureReason.CLOSED, detail: str = "endpoint closed") -> None:
        for tx in list(self._pending.values()):
            self._fail(tx, reason, detail)

    def rtt_estimate(self, addr: Addr, request_type: MsgType) -> RttEstimator | None:
        return self._rtt.get((tuple(addr), request_type))

    def pending(self) -> int:
        return len(self._pending)

    # --- receiving -----------------------------------------------------------------------------------

    def receive_datagram(self, data: bytes, addr: Addr, now: float) -> None:
        self.counters["datagrams_in"] += 1
        try:
            dg = decode(data, key=self._key, require_auth=self._require_auth)
        except AuthenticationError as exc:
            return self._drop("unauthenticated", addr, str(exc))
        except RemoteProtocolError as exc:
            return self._drop("malformed", addr, str(exc))
        role, boot, mtype = dg.sender_role, dg.boot_id, dg.msg_type
        if role is self.role and boot == self.boot_id:
            return self._drop("replayed", addr, "our own datagram, reflected")
        request = mtype in REQUEST_TYPES
        if request and role not in self.reply_address:
            return self._drop("dropped_unknown_peer", addr, f"{role.name} is no peer of ours")
        if role not in SENDERS[mtype]:
            # e.g. an Apply from the UE: a mistake or a forgery; it acts on nothing, not even a Nack
            return self._drop("wrong_role", addr, f"{role.name} may not send {mtype.name}")
        if dg.peer_boot_id != self.boot_id and mtype is not MsgType.HELLO and not (
                dg.peer_boot_id in self._previous_boots and not mtype.is_request and not mtype.is_notification):
            # (A reply to a request sent before our seq ran out is still ours: same process, memory intact.)
            return self._wrong_boot(dg, addr, now)
        if dg.authenticated:
            verdict = self._replay.accept(role, boot, dg.seq)
            if not verdict.accepted:
                return self._drop("replayed", addr, verdict.value)
        if self.peer_boot_ids.get(role) != boot:
            self._track_boot(role, boot)
        self.last_heard[role] = now
        if request:
            self._on_request(dg, addr, now)
        elif mtype.is_notification:
            self.counters["notifications"] += 1
            self._events.append(NotificationReceived(role, boot, dg.message))
        else:
            self._on_reply(dg, now)

    def _drop(self, reason: str, addr: Addr, detail: str) -> None:
        self.counters[reason] += 1
        self._events.append(DatagramDropped(reason, addr, detail))

    def _wrong_boot(self, dg: Any, source: Addr, now: float) -> None:
        """A datagram addressed to another boot of ours (or to none yet): act on nothing.

        ``unknown_boot`` counts first contacts (a sender that has not heard from us yet);
        ``stale_boot`` datagrams addressed to a previous life of ours: late, or replayed. Of those
        that are requests, ``wrong_boot_limited`` counts the ones left unanswered because their
        source spent its WRONG_BOOT budget (a replay flood; a genuine peer's request is sent
        again on its timer)."""
        first = dg.peer_boot_id == UNKNOWN_BOOT
        self._drop("unknown_boot" if first else "stale_boot", source, f"{dg.msg_type.name} for boot {dg.peer_boot_id}")
        addr = self.reply_address.get(dg.sender_role)
        if dg.msg_type in REQUEST_TYPES and addr is not None:
            # A configured peer's own address has its own budget only; every other source also
            # spends from a shared one, so spraying source addresses gains nothing.
            stranger = source not in self.reply_address.values()
            if not self._wrong_boot_limiter.allow(source, now, shared=stranger):
                self.counters["wrong_boot_limited"] += 1
                return
            # Tell the sender our boot (the Nack's header); its core sends the request again.
            nack = Nack(NackCode.WRONG_BOOT, "addressed to another boot of this daemon")
            self._outbox.append((self._encode(nack, dg.txn_id, dg.boot_id), addr))

    def _track_boot(self, role: Role, boot: int) -> None:
        previous = self.peer_boot_ids.get(role)
        if previous is not None and boot < previous:
            return  # an older boot, unauthenticated (with a key the replay window refused it)
        self.peer_boot_ids[role] = boot
        addr = self.reply_address.get(role)
        if addr is not None:
            self._addr_boot[addr] = boot
        if previous is None or role in EPHEMERAL_ROLES:
            return
        self.counters["peer_restarts"] += 1
        self._cache.forget_before(int(role), boot)
        self._events.append(PeerRestarted(role, boot))

    def _on_request(self, dg: Any, addr: Addr, now: float) -> None:
        c = self.counters
        reply_addr = self.reply_address[dg.sender_role]
        if dg.msg_type is MsgType.HELLO:  # the endpoint's own business: stateless, never cached
            self._outbox.append((self._encode(HelloReply(), dg.txn_id, dg.boot_id), reply_addr))
            return
        key = (int(dg.sender_role), dg.boot_id, dg.txn_id)
        lookup = self._cache.begin(key)
        if lookup.status is CacheStatus.NEW:
            self._events.append(RequestReceived(dg.sender_role, dg.boot_id, dg.txn_id, dg.message,
                                                dg.authenticated, addr, now))
            return
        c["duplicates"] += 1
        if lookup.status is CacheStatus.DONE:
            # the same reply with a fresh seq (the requester's replay window would drop the old one)
            self._outbox.append((self._encode(lookup.reply, dg.txn_id, dg.boot_id), reply_addr))

    def _on_reply(self, dg: Any, now: float) -> None:
        tx = self._pending.get(dg.txn_id)
        if tx is None or dg.msg_type not in tx.allowed or (tx.peer_role is not None and dg.sender_role != tx.peer_role):
            if tx is None and dg.txn_id in self._recent_set:
                self.counters["late_replies"] += 1
            else:
                self.counters["unmatched_replies"] += 1
            return
        self._addr_boot[tx.addr] = dg.boot_id
        msg = dg.message
        if type(msg) is Nack and msg.code is NackCode.WRONG_BOOT:
            # The peer restarted (or we had not heard from it yet): the same request, addressed to
            # the boot its Nack names, right away. Not a loss, so no backoff step; no RTT sample.
            self.counters["boot_syncs"] += 1
            tx.karn_ok = False
            tx.syncs += 1
            if tx.syncs <= 2:  # a peer that keeps saying so waits for the timer like any other
                self._transmit(tx, now, backoff=False)
            return
        del self._pending[tx.txn_id]
        self._remember(tx.txn_id)
        rtt_s = now - tx.started_at
        hold_s = dg.hold_us * 1e-6
        if tx.karn_ok:
            # the network's part of the round trip: the time the peer says it held the request
            # (e.g. the controller waiting for the RIS) is no reason to wait longer for a loss
            self._estimator(tx).update(max(rtt_s - hold_s, 0.0))
        self._events.append(ReplyReceived(tx.txn_id, dg.sender_role, dg.boot_id, msg, rtt_s, hold_s))

    # --- internals -----------------------------------------------------------------------------------

    def _estimator(self, tx: _Transaction) -> RttEstimator:
        key = (tx.addr, tx.request_type)
        est = self._rtt.get(key)
        if est is None:
            est = self._rtt[key] = RttEstimator()
        return est

    def _transmit(self, tx: _Transaction, now: float, *, backoff: bool = True) -> None:
        data = self._encode(tx.message, tx.txn_id, self._addr_boot.get(tx.addr, UNKNOWN_BOOT))
        self._outbox.append((data, tx.addr))
        if tx.tries:
            tx.karn_ok = False
        if backoff or not tx.tries:
            tx.tries += 1
        policy = self.policy
        rto = self._estimator(tx).rto_s(policy)
        # a lossy link costs a bounded factor (ris_core.net.transaction); a peer silent for a whole
        # ladder is backed off to max_rto_s
        tx.next_at = now + policy.wait_s(rto, tx.tries, tx.max_tries if tx.persist else None)

    def _fail(self, tx: _Transaction, reason: str, detail: str) -> None:
        self._pending.pop(tx.txn_id, None)
        self._remember(tx.txn_id)
        if reason != FailureReason.CLOSED:
            self.counters["timeouts"] += 1
        self._events.append(RequestFailed(tx.txn_id, tx.request_type, reason, detail))

    def _remember(self, txn_id: int) -> None:
        if len(self._recent) == self._recent.maxlen:
            self._recent_set.discard(self._recent[0])
        self._recent.append(txn_id)
        self._recent_set.add(txn_id)

    def _allocate_id(self) -> int:
        while True:
            txn_id = self._next_id & _U32
            self._next_id = txn_id + 1
            if txn_id and txn_id not in self._pending:
                return txn_id

    def _encode(self, message: Message, txn_id: int, peer_boot_id: int, hold_us: int = 0) -> bytes:
        self._seq += 1
        if self._seq > _U32:
            # seq never wraps (receivers compare it as a plain integer): start a new boot.
            self._previous_boots.add(self.boot_id)
            self.boot_id = max(self.boot_id + 1, new_boot_id())
            self._seq = 1
        return frame(message, self.role, self.boot_id, peer_boot_id, self._seq, txn_id, hold_us, self._key)
