"""The testbed's datagram endpoint as a sans-IO state machine: no sockets, no clock, no asyncio.

One :class:`EndpointCore` per daemon socket holds the client transactions, the reply cache, the
replay window, what it knows of its peers' boots, one RTT estimate per peer and request type, and
the counters. It is driven the way aioquic drives a QUIC connection:

- ``receive_datagram(data, addr, now)`` for every datagram read;
- ``send_request(addr, message, now) -> txn_id``, ``send_reply(request, message)``,
  ``send_notification(addr, message)``, ``cancel_request(txn_id)``;
- ``datagrams_to_send(now)``: the ``(bytes, addr)`` pairs to transmit now;
- ``get_timer()`` / ``handle_timer(now)``: when to call back, and the retransmission timers;
- ``acknowledge(request, expected_s, now)``: tell the requester its request is being served and
  how long it will take (the core also acknowledges by itself any request not answered within
  ``policy.ack_delay_s``);
- ``next_event()``: what happened (:class:`RequestReceived`, :class:`ReplyReceived`,
  :class:`RequestAcknowledged`, :class:`RequestFailed`, :class:`PeerSilent`, :class:`PeerRestarted`,
  :class:`NotificationReceived`, :class:`VersionMismatch`, :class:`DatagramDropped`), in order.

Peers are (role, instance) pairs: several UEs are one role, told apart by the header's instance,
and each has its own replay window, boot and reply address (``reply_address`` takes a role for
instance 0, or a (role, instance) pair).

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
- A request acknowledged with an :class:`~ris_core.net.protocol.Ack` is not resent: the requester
  waits for the announced service time plus the RTO's margin, then asks again under the same txn_id (the
  reply cache answers). An Ack for no request of ours, from a role that does not serve it, from
  another boot than the one we address, or announcing more than ``MAX_SERVICE_S`` of its request
  type is dropped (``bad_acks``); no Ack extends a wait past that bound.
"""

from __future__ import annotations

import math
import secrets
import time
from collections import deque
from typing import Any

from ris_core.net.auth import AuthenticationError, ReplayWindow
from ris_core.errors import LocalProtocolError, RemoteProtocolError
from ris_core.net.ratelimit import SourceLimiter
from ris_core.net.protocol import (
    EPHEMERAL_ROLES, MAX_SERVICE_S, REPLY_TYPES, REQUEST_TYPES, SENDERS, UNKNOWN_BOOT, VERSION, Ack, HelloReply, Message,
    MsgType, Nack, NackCode, Role, WrongVersion, decode, frame,
)
from ris_core.net.peers import PeerTable
from ris_core.net.transaction import CacheStatus, ReplyCache, RetransmissionPolicy, RttEstimator
from ris_core.net.events import (
    Addr, DatagramDropped, FailureReason, NotificationReceived, Peer, PeerRestarted, PeerSilent, ReplyReceived,
    RequestAcknowledged, RequestFailed, RequestReceived, VersionMismatch,
)

__all__ = [
    "Addr", "EndpointCore", "RequestReceived", "ReplyReceived", "RequestFailed", "PeerSilent", "PeerRestarted",
    "NotificationReceived", "DatagramDropped", "RequestAcknowledged", "VersionMismatch", "FailureReason",
    "COUNTER_NAMES", "Peer", "new_boot_id",
]

_U32 = 0xFFFF_FFFF

COUNTER_NAMES = (
    "datagrams_in", "datagrams_out", "malformed", "unauthenticated", "replayed", "stale_boot", "unknown_boot",
    "boot_syncs",
    "retransmissions", "duplicates", "timeouts", "silences", "dropped_unknown_peer", "late_replies",
    "unmatched_replies", "handler_errors", "notifications", "peer_restarts", "wrong_boot_limited", "wrong_role",
    "wrong_version", "acks_sent", "acks_received", "ack_waits", "reasks", "bad_acks", "spurious_retransmissions",
)
# Roles that may serve each request type: the senders of its replies (an Ack from another is refused).
_SERVERS = {t: frozenset().union(*(SENDERS[r] for r in REPLY_TYPES[t] if r is not MsgType.NACK)) for t in REQUEST_TYPES}
_MAX_VERSION_WARNINGS = 64  # source addresses told about (one VersionMismatch each)


def new_boot_id() -> int:
    """Microseconds since the epoch: non-zero and larger after every restart."""
    return max(time.time_ns() // 1000, 1)


# --- the client side of one request ----------------------------------------------------------------


class _Transaction:
    __slots__ = ("txn_id", "addr", "message", "request_type", "allowed", "peer_role", "started_at", "tries",
                 "next_at", "deadline", "persist", "max_tries", "silences", "timeout_s", "karn_ok", "syncs",
                 "waiting", "wait_limit")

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
        self.waiting = False  # acknowledged: next_at is when to ask again, not a loss
        self.wait_limit: float | None = None  # no Ack keeps it waiting past this (MAX_SERVICE_S)


    def due_at(self) -> float:
        return self.next_at if self.deadline is None or self.next_at < self.deadline else self.deadline


class _Serving:
    """A request being served: acknowledged yet, and with what expected time."""

    __slots__ = ("request", "acked", "expected_s")

    def __init__(self, request: RequestReceived) -> None:
        self.request = request
        self.acked = False
        self.expected_s: float | None = None


# --- the core ----------------------------------------------------------------------------------------


class EndpointCore:
    """See the module docstring. ``reply_address`` maps each requester this endpoint serves (a
    role, meaning instance 0, or a (role, instance) pair) to the address its replies go to;
    requests from any other peer are dropped unserved. ``instance`` is this process's own."""

    def __init__(self, role: Role, *, boot_id: int | None = None, key: bytes | None = None,
                 require_auth: bool = False, reply_address: dict[Any, Addr] | None = None,
                 policy: RetransmissionPolicy | None = None, reply_cache_size: int = 1024,
                 replay_window: int = 2048, first_txn_id: int | None = None, recent_txns: int = 1024,
                 wrong_boot_limiter: SourceLimiter | None = None, instance: int = 0,
                 max_service_s: dict[MsgType, float] | None = None) -> None:
        if require_auth and key is None:
            raise ValueError("require_auth needs a key")
        if type(instance) is not int or not 0 <= instance <= 0xFFFF:
            raise ValueError("instance must be an integer in 0..65535")
        self.role = Role(role)
        self.instance = instance
        self.boot_id = new_boot_id() if boot_id is None else boot_id
        self.policy = policy or RetransmissionPolicy()
        self.max_service_s = dict(MAX_SERVICE_S) | dict(max_service_s or {})
        self.reply_address = reply_address or {}
        self.counters: dict[str, int] = dict.fromkeys(COUNTER_NAMES, 0)
        self.peer_boots: dict[Peer, int] = {}
        self.heard: dict[Peer, float] = {}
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
        self._resent_once: dict[int, tuple] = {}  # txn -> (peer address, boot, seq) of the first answer
        self._stalled_until: dict[Addr, float] = {}  # the RTO floor is stall_rto_s until then
        self._cache = ReplyCache(reply_cache_size)
        self._serving: dict[Any, _Serving] = {}  # requests not answered yet, oldest first
        self._ack_due: deque[tuple[float, Any]] = deque()  # (when to acknowledge, key), in time order
        self._service: dict[MsgType, RttEstimator] = {}  # our own service times (hold), per request type
        self._version_warned: set[Addr] = set()
        self._replay = ReplayWindow(replay_window)
        self._wrong_boot_limiter = SourceLimiter() if wrong_boot_limiter is None else wrong_boot_limiter
        self._outbox: list[tuple[bytes, Addr]] = []
        self._events: deque[Any] = deque()

    @property
    def reply_address(self) -> dict[Peer, Addr]:
        return self._reply_to

    @reply_address.setter
    def reply_address(self, table: dict[Any, Addr]) -> None:
        self._reply_to = PeerTable()
        for p, a in table.items():
            if a is not None:
                self._reply_to[p] = a

    @property
    def peer_boot_ids(self) -> dict[Role, int]:
        """The boot of each peer role's instance 0 (``peer_boots`` has every instance)."""
        return {r: b for (r, i), b in self.peer_boots.items() if i == 0}

    @property
    def last_heard(self) -> dict[Role, float]:
        """When each peer role's instance 0 was last heard (``heard`` has every instance)."""
        return {r: t for (r, i), t in self.heard.items() if i == 0}

    # --- the aioquic-shaped API --------------------------------------------------------------------

    def datagrams_to_send(self, now: float | None = None) -> list[tuple[bytes, Addr]]:
        out, self._outbox = self._outbox, []
        self.counters["datagrams_out"] += len(out)
        return out

    def next_event(self) -> Any | None:
        return self._events.popleft() if self._events else None

    def get_timer(self) -> float | None:
        """When :meth:`handle_timer` must next be called (None: nothing pending)."""
        self._prune_ack_due()
        due = self._ack_due
        first = due[0][0] if due else None
        t = first
        for tx in self._pending.values():
            due_at = tx.next_at if tx.deadline is None or tx.next_at < tx.deadline else tx.deadline
            if t is None or due_at < t:
                t = due_at
        return t

    def _prune_ack_due(self) -> None:
        """Forget the heads of the ack queue answered or acknowledged meanwhile (so it stays as
        short as the requests in service, for a caller that polls get_timer rarely)."""
        due, serving = self._ack_due, self._serving
        while due and ((entry := serving.get(due[0][1])) is None or entry.acked):
            due.popleft()

    def handle_timer(self, now: float) -> None:
        due = self._ack_due
        while due and due[0][0] <= now:
            entry = self._serving.get(due.popleft()[1])
            if entry is not None and not entry.acked:
                self._send_ack(entry, self._expected(entry), now)
        for tx in [t for t in self._pending.values() if t.due_at() <= now]:
            if tx.deadline is not None and now >= tx.deadline:
                what = f"no reply for {tx.timeout_s:g} s"
                self._fail(tx, FailureReason.TIMEOUT, what)
            elif tx.waiting and tx.next_at <= now:
                # acknowledged, and the announced time plus an RTO passed: the reply was lost (or
                # is late). Ask again under the same txn_id: the server's cache answers, or it
                # acknowledges again. Not a loss of the request: no try, no backoff.
                tx.waiting = False
                self.counters["reasks"] += 1
                self._transmit(tx, now, backoff=False)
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

    def rto_s(self, addr: Addr, request_type: MsgType, now: float | None = None) -> float:
        """The retransmission timeout for ``request_type`` requests to ``addr`` (at ``now``: with
        the stall floor, if one is in force then)."""
        addr = tuple(addr)
        est = self._rtt.get((addr, MsgType(request_type)))
        return self._rto(addr, est or RttEstimator(), -math.inf if now is None else now)

    def _rto(self, addr: Addr, est: RttEstimator, now: float) -> float:
        # the stall floor only under a round trip below min_rto_s: above, its jitter is in RTTVAR
        rto, p = est.rto_s(self.policy), self.policy
        if now < self._stalled_until.get(addr, -math.inf) and (est.srtt_s or 0.0) < p.min_rto_s:
            rto = min(max(rto, p.stall_rto_s), p.max_rto_s)
        return rto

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
        addr = self._reply_to[request.peer]
        hold_us = 0 if now is None else min(max(int((now - request.received_at) * 1e6), 0), _U32)
        try:
            data = self._encode(message, request.txn_id, request.boot_id, hold_us)
        except LocalProtocolError:
            self.counters["handler_errors"] += 1
            message = Nack(NackCode.INTERNAL, "reply could not be encoded")
            data = self._encode(message, request.txn_id, request.boot_id, hold_us)
        self._outbox.append((data, addr))
        key = request.key
        self._cache.complete(key, message)
        if self._serving.pop(key, None) is not None and now is not None:
            est = self._service.get(request.message.MSG_TYPE)
            if est is None:
                est = self._service[request.message.MSG_TYPE] = RttEstimator()
            est.update(hold_us * 1e-6)

    def acknowledge(self, request: RequestReceived, expected_s: float | None, now: float) -> bool:
        """Tell the requester that ``request`` is being served and will take ``expected_s`` from
        its arrival (None: unknown), so it stops resending it. For a server that knows its
        service time (the emulator knows when the RIS is done); the core acknowledges any other
        request not answered within ``policy.ack_delay_s`` itself. False if it is answered already.
        Raises ``ValueError`` for a negative or non-finite ``expected_s``."""
        if expected_s is not None and not 0.0 <= expected_s < _U32 * 1e-6:
            raise ValueError(f"expected_s must be a finite time >= 0, not {expected_s!r}")
        entry = self._serving.get(request.key)
        if entry is None:
            return False
        self._send_ack(entry, expected_s, now)
        return True

    def decline(self, request: RequestReceived) -> None:
        """Send nothing: a retransmission of ``request`` is served afresh."""
        self._cache.abandon(request.key)
        self._serving.pop(request.key, None)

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
        except WrongVersion as exc:
            return self._wrong_version(addr, exc)
        except RemoteProtocolError as exc:
            return self._drop("malformed", addr, str(exc))
        role, boot, mtype = dg.sender_role, dg.boot_id, dg.msg_type
        peer = (role, dg.instance)
        if role is self.role and dg.instance == self.instance and boot == self.boot_id:
            return self._drop("replayed", addr, "our own datagram, reflected")
        request = mtype in REQUEST_TYPES
        if request and peer not in self._reply_to:
            return self._drop("dropped_unknown_peer", addr, f"{role.name} {dg.instance} is no peer of ours")
        if role not in SENDERS[mtype]:
            # e.g. an Apply from the UE: a mistake or a forgery; it acts on nothing, not even a Nack
            return self._drop("wrong_role", addr, f"{role.name} may not send {mtype.name}")
        if dg.peer_boot_id != self.boot_id and mtype is not MsgType.HELLO and not (
                dg.peer_boot_id in self._previous_boots and not mtype.is_request and not mtype.is_notification):
            # (A reply to a request sent before our seq ran out is still ours: same process, memory intact.)
            return self._wrong_boot(dg, peer, addr, now)
        if dg.authenticated:
            verdict = self._replay.accept(peer, boot, dg.seq)
            if not verdict.accepted:
                return self._drop("replayed", addr, verdict.value)
        if self.peer_boots.get(peer) != boot:
            self._track_boot(peer, boot)
        self.heard[peer] = now
        if request:
            self._on_request(dg, peer, addr, now)
        elif mtype.is_notification:
            self.counters["notifications"] += 1
            self._events.append(NotificationReceived(role, boot, dg.message, dg.instance))
        elif mtype is MsgType.ACK:
            self._on_ack(dg, addr, now)
        else:
            self._on_reply(dg, now)

    def _drop(self, reason: str, addr: Addr, detail: str) -> None:
        self.counters[reason] += 1
        self._events.append(DatagramDropped(reason, addr, detail))

    def _wrong_version(self, addr: Addr, exc: WrongVersion) -> None:
        """Another protocol version: nothing we could answer is understood. Say so once per
        source (the daemon logs one line), count every one."""
        self._drop("wrong_version", addr, str(exc))
        if addr not in self._version_warned and len(self._version_warned) < _MAX_VERSION_WARNINGS:
            self._version_warned.add(addr)
            self._events.append(VersionMismatch(addr, exc.version, f"peer at {addr[0]}:{addr[1]} speaks protocol "
                                                                   f"v{exc.version}, this is v{VERSION}"))

    def _wrong_boot(self, dg: Any, peer: Peer, source: Addr, now: float) -> None:
        """A datagram addressed to another boot of ours (or to none yet): act on nothing.

        ``unknown_boot`` counts first contacts (a sender that has not heard from us yet);
        ``stale_boot`` datagrams addressed to a previous life of ours: late, or replayed. Of those
        that are requests, ``wrong_boot_limited`` counts the ones left unanswered because their
        source spent its WRONG_BOOT budget (a replay flood; a genuine peer's request is sent
        again on its timer)."""
        first = dg.peer_boot_id == UNKNOWN_BOOT
        self._drop("unknown_boot" if first else "stale_boot", source, f"{dg.msg_type.name} for boot {dg.peer_boot_id}")
        addr = self._reply_to.get(peer)
        if dg.msg_type in REQUEST_TYPES and addr is not None:
            # A configured peer's own address has its own budget only; every other source also
            # spends from a shared one, so spraying source addresses gains nothing.
            stranger = source not in self._reply_to.values()
            if not self._wrong_boot_limiter.allow(source, now, shared=stranger):
                self.counters["wrong_boot_limited"] += 1
                return
            # Tell the sender our boot (the Nack's header); its core sends the request again.
            nack = Nack(NackCode.WRONG_BOOT, "addressed to another boot of this daemon")
            self._outbox.append((self._encode(nack, dg.txn_id, dg.boot_id), addr))

    def _track_boot(self, peer: Peer, boot: int) -> None:
        previous = self.peer_boots.get(peer)
        if previous is not None and boot < previous:
            return  # an older boot, unauthenticated (with a key the replay window refused it)
        self.peer_boots[peer] = boot
        addr = self._reply_to.get(peer)
        if addr is not None:
            self._addr_boot[addr] = boot
        if previous is None or peer[0] in EPHEMERAL_ROLES:
            return
        self.counters["peer_restarts"] += 1
        self._cache.forget_before(peer, boot)
        self._events.append(PeerRestarted(peer[0], boot, peer[1]))

    def _on_request(self, dg: Any, peer: Peer, addr: Addr, now: float) -> None:
        c = self.counters
        reply_addr = self._reply_to[peer]
        if dg.msg_type is MsgType.HELLO:  # the endpoint's own business: stateless, never cached
            self._outbox.append((self._encode(HelloReply(), dg.txn_id, dg.boot_id), reply_addr))
            return
        key = (peer, dg.boot_id, dg.txn_id)
        lookup = self._cache.begin(key)
        if lookup.status is CacheStatus.NEW:
            request = RequestReceived(dg.sender_role, dg.boot_id, dg.txn_id, dg.message, dg.authenticated, addr, now,
                                      dg.instance)
            serving = self._serving
            serving[key] = _Serving(request)
            if len(serving) > self._cache.max_entries:  # a handler that never answers: forget the oldest
                del serving[next(iter(serving))]
            self._prune_ack_due()
            self._ack_due.append((now + self.policy.ack_delay_s, key))
            self._events.append(request)
            return
        c["duplicates"] += 1
        if lookup.status is CacheStatus.DONE:
            # the same reply with a fresh seq (the requester's replay window would drop the old one)
            self._outbox.append((self._encode(lookup.reply, dg.txn_id, dg.boot_id), reply_addr))
        elif (entry := self._serving.get(key)) is not None:
            # still being served and the requester resent it: its Ack was lost (or never sent)
            self._send_ack(entry, entry.expected_s if entry.acked else self._expected(entry), now)

    def _expected(self, entry: _Serving) -> float | None:
        """Our expected service time of a request we did not announce one for: our past service
        times of its type (their smoothed mean), None when unknown or already passed. The mean,
        no deviations added: a requester re-asks one RTO margin after it, an early re-ask costs
        two small datagrams (it is acknowledged again), while a late one delays the recovery of
        every lost reply (ris_testbed.netsim, 30 % loss against the jitter-only link: mean + 2
        deviations 5.1x, + 1 deviation 4.8-5.0x, the mean 4.6-4.8x; the bar is 5x)."""
        est = self._service.get(entry.request.message.MSG_TYPE)
        if est is None or est.srtt_s is None:
            return None
        expected = est.srtt_s
        return expected if expected > self.policy.ack_delay_s else None

    def _send_ack(self, entry: _Serving, expected_s: float | None, now: float) -> None:
        request = entry.request
        entry.acked, entry.expected_s = True, expected_s
        hold_us = min(max(int((now - request.received_at) * 1e6), 0), _U32)
        ack = Ack(0 if expected_s is None else min(max(round(expected_s * 1e6), 1), _U32))
        self._outbox.append((self._encode(ack, request.txn_id, request.boot_id, hold_us),
                             self._reply_to[request.peer]))
        self.counters["acks_sent"] += 1

    def _on_ack(self, dg: Any, addr: Addr, now: float) -> None:
        tx = self._pending.get(dg.txn_id)
        if tx is None:
            if dg.txn_id in self._recent_set:
                self.counters["late_replies"] += 1  # overtaken by its reply, or after a timeout
                return
            return self._drop("bad_acks", addr, f"Ack for txn {dg.txn_id}, which we never sent")
        role, rtype = dg.sender_role, tx.request_type
        known = self._addr_boot.get(tx.addr)
        if (role not in _SERVERS[rtype] or (tx.peer_role is not None and role != tx.peer_role)
                or (known is not None and dg.boot_id != known)):
            return self._drop("bad_acks", addr, f"Ack for {rtype.name} from {role.name} {dg.instance} (boot "
                                                f"{dg.boot_id}), which is not its server")
        bound = self.max_service_s.get(rtype, 0.0)
        expected, hold = dg.message.expected_us * 1e-6, dg.hold_us * 1e-6
        if expected > bound or hold > bound or not bound:
            return self._drop("bad_acks", addr, f"Ack for {rtype.name} announces {max(expected, hold):g} s, "
                                                f"bound {bound:g} s")
        first = tx.wait_limit is None
        if first:
            tx.wait_limit = tx.started_at + bound
            if tx.tries > 1 and hold < self.policy.ack_delay_s / 2:
                # well within the ack delay: the Ack of a copy that found the request in progress,
                # so the server had the first copy too and the resend was needless
                self._spurious(tx.addr, now)
        elif now >= tx.wait_limit:
            return self._drop("bad_acks", addr, f"Ack for {rtype.name} after its {bound:g} s bound")
        self.counters["acks_received"] += 1
        self._addr_boot[tx.addr] = dg.boot_id
        est = self._estimator(tx)
        if tx.karn_ok:
            # The Ack's whole round trip, its hold kept in: an Ack is what the retransmission
            # timer waits for, and a server's timer runs late under load (measured on loopback,
            # 2 cores, three daemons: 15 % of Measures resent with the hold taken out). Its hold
            # is the ack delay, not the service, so a slow server still costs no longer RTO.
            est.update(max(now - tx.started_at, 0.0))
            tx.karn_ok = False  # one sample per transaction
        rto = self._rto(tx.addr, est, now)
        # A known time: the reply should arrive (expected - hold) after this Ack did, as it travels
        # the same way; allow it the RTO's margin for variance (RTO - SRTT, at least G), so the
        # re-ask's round trip still ends within about one RTO of the announced time. Unknown: ask
        # again after as long as waited so far (a few doubling re-asks, each answered by an Ack).
        if expected and expected > hold:
            # plus the ack delay: a server's timers run that late (1 ms epoll granularity), so its
            # reply may leave that long after the time it announced (loopback, lab timings: 12 %
            # of the acknowledged Measures re-asked without it)
            margin = rto if est.srtt_s is None else max(rto - est.srtt_s, self.policy.granularity_s)
            wake = now + (expected - hold) + margin + self.policy.ack_delay_s
        elif expected:
            # the server is past its announced time (this Ack answers a re-ask): back off with the
            # overrun, so a service that runs long costs a few re-asks, not one per RTO
            wake = now + max(rto, hold - expected)
        else:
            wake = now + max(rto, now - tx.started_at)
        tx.next_at = min(wake, tx.wait_limit + rto)
        tx.waiting = True
        if first:
            self.counters["ack_waits"] += 1
            self._events.append(RequestAcknowledged(tx.txn_id, rtype, expected or None, now - tx.started_at))
    def _on_reply(self, dg: Any, now: float) -> None:
        tx = self._pending.get(dg.txn_id)
        if tx is None or dg.msg_type not in tx.allowed or (tx.peer_role is not None and dg.sender_role != tx.peer_role):
            if tx is None and dg.txn_id in self._recent_set:
                self.counters["late_replies"] += 1
                first = self._resent_once.pop(dg.txn_id, None)
                if first is not None and first[1] == dg.boot_id and first[2] != dg.seq:
                    # a second answer, with a fresh seq (the network's copy of the first has its
                    # seq): the server answered both copies, so the resend was needless
                    self._spurious(first[0], now)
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
        elif tx.tries > 1 and tx.wait_limit is None:  # resent: a second answer would show a copy needless
            if len(self._resent_once) >= 64:
                del self._resent_once[next(iter(self._resent_once))]
            self._resent_once[tx.txn_id] = (tx.addr, dg.boot_id, dg.seq)
        self._events.append(ReplyReceived(tx.txn_id, dg.sender_role, dg.boot_id, msg, rtt_s, hold_s, dg.instance))

    def _spurious(self, addr: Addr, now: float) -> None:
        """A needless resend to ``addr``: its server got two copies (a stall, not a loss; RFC 3708's
        detection by the duplicate answer). Its RTO floor is ``stall_rto_s`` for ``stall_hold_s``."""
        self.counters["spurious_retransmissions"] += 1
        self._stalled_until[addr] = now + self.policy.stall_hold_s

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
        rto = self._rto(tx.addr, self._estimator(tx), now)
        # a lossy link costs a bounded factor (ris_core.net.transaction); a peer silent for a whole
        # ladder is backed off to max_rto_s. The server's ack delay is not added here: the RTO of a
        # request type that is acknowledged already holds it (an Ack's sample keeps its hold), and
        # adding it to every wait cost the 30 %-loss link more than its 5x bound.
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
        return frame(message, self.role, self.boot_id, peer_boot_id, self._seq, txn_id, hold_us, self._key,
                     self.instance)
