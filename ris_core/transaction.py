"""Request/reply transactions over unreliable datagrams, sans-IO (no sockets, no clock).

Client side: a :class:`ClientTransaction` owns one request. Its first transmission is simply a
timeout that is due at creation time, so the shell drives it with one rule: whenever
``next_timeout()`` is reached, call ``handle_timeout(now)`` and, if it returns True, send
``datagram_factory()`` (which builds a fresh datagram: new seq, same txn_id). Timeouts grow
geometrically (``rto_s * backoff**k`` capped at ``max_rto_s``); after ``max_tries``
transmissions and one more timeout the transaction fails. :class:`TransactionTable` holds every
pending transaction of an endpoint, allocates txn ids and matches replies.

Server side: :class:`ReplyCache` remembers the reply to each (role, boot_id, txn_id) so that a
retransmitted request is answered again with the same reply and never executed twice.
"""

from __future__ import annotations

import enum
import secrets
from collections import OrderedDict, deque
from collections.abc import Callable, Hashable, Iterable
from dataclasses import dataclass, field
from typing import Any

from ris_core.protocol import REPLY_TYPES, Datagram, MsgType, Role

__all__ = [
    "check_transaction_arguments",
    "TxnState",
    "ClientTransaction",
    "TimeoutActions",
    "TransactionTable",
    "CacheStatus",
    "CacheLookup",
    "ReplyCache",
    "RequestKey",
]

_U32 = 0xFFFF_FFFF


class TxnState(enum.Enum):
    PENDING = "pending"
    COMPLETED = "completed"
    FAILED = "failed"  # tries exhausted or overall timeout reached
    CANCELLED = "cancelled"


_PENDING = TxnState.PENDING  # module constants: an enum attribute lookup per use was measurable


class ClientTransaction:
    """One outstanding request.

    ``datagram_factory()`` returns the bytes of one transmission; the shell calls it each time
    :meth:`handle_timeout` returns True. ``peer_role`` / ``request_type``, when given, make
    :meth:`handle_reply` ignore replies from another role or of a type that cannot answer the
    request. ``timeout_s`` bounds the whole transaction regardless of tries left. With
    ``persist`` (which needs ``timeout_s``) running out of tries is not a failure: ``silences``
    counts each unanswered ladder and retransmissions go on every ``max_rto_s`` until the deadline.

    ``sent=True`` says the shell has already sent the first transmission at ``now`` (a shell that
    sends before it sets the transaction up, so the peer starts sooner): the transaction starts
    as if :meth:`handle_timeout` had returned True at ``now``.
    """

    __slots__ = (
        "txn_id", "datagram_factory", "started_at", "rto_s", "max_tries", "backoff", "max_rto_s",
        "peer_role", "request_type", "context", "deadline", "state", "tries", "reply", "failure",
        "_rto", "_next", "persist", "silences", "_ladder", "_timeout_s", "_allowed",
    )

    def __init__(
        self,
        txn_id: int,
        datagram_factory: Callable[[], bytes],
        now: float,
        rto_s: float = 0.05,
        max_tries: int = 8,
        backoff: float = 2.0,
        max_rto_s: float = 1.0,
        *,
        timeout_s: float | None = None,
        peer_role: Role | None = None,
        request_type: MsgType | None = None,
        context: Any = None,
        persist: bool = False,
        sent: bool = False,
    ) -> None:
        check_transaction_arguments(txn_id, rto_s, max_tries, backoff, max_rto_s, timeout_s, persist)
        self.txn_id = txn_id
        self.datagram_factory = datagram_factory
        self.started_at = now
        self.rto_s = rto_s
        self.max_tries = max_tries
        self.backoff = backoff
        self.max_rto_s = max_rto_s
        self.peer_role = peer_role
        self.request_type = request_type
        self.context = context  # opaque to the core (the shell keeps its future/address here)
        self.deadline = None if timeout_s is None else now + timeout_s
        self.state = _PENDING
        self.reply: Datagram | None = None
        self.failure: str | None = None
        self.tries = 0
        self._rto = rto_s if rto_s < max_rto_s else max_rto_s
        self._next: float | None = now  # first transmission is due immediately
        # persist: when a ladder of max_tries is used up, count a "silence" and go on every
        # max_rto_s under the same txn id until the deadline (see handle_timeout)
        self.persist = persist
        self.silences = 0
        self._ladder = max_tries
        self._timeout_s = timeout_s
        # the reply types that can answer, looked up once (None: any)
        self._allowed = None if request_type is None else REPLY_TYPES.get(request_type)
        if sent:
            self._transmitted(now)

    @property
    def done(self) -> bool:
        return self.state is not _PENDING

    @property
    def retransmissions(self) -> int:
        return max(self.tries - 1, 0)

    def next_timeout(self) -> float | None:
        """When :meth:`handle_timeout` must next be called (None once done)."""
        nxt = self._next  # None once done
        if nxt is None or self.state is not _PENDING:
            return None
        deadline = self.deadline
        return nxt if deadline is None or nxt <= deadline else deadline

    def handle_timeout(self, now: float) -> bool:
        """Advance the timer. True means: transmit ``datagram_factory()`` now.

        When the tries are exhausted (or the deadline passed) the state becomes FAILED and
        False is returned; early calls (``now`` before :meth:`next_timeout`) do nothing.
        """
        due = self.next_timeout()
        if due is None or now < due:
            return False
        if self.deadline is not None and now >= self.deadline:
            self._fail(f"no reply for {self._timeout_s:g} s" if self.persist
                       else f"no reply within {self.deadline - self.started_at:g} s")
            return False
        if self.tries >= self.max_tries:
            if not self.persist:
                self._fail(f"no reply after {self.tries} tries")
                return False
            # The peer has been silent for a whole ladder: say so (the shell warns) and keep
            # trying at the longest timeout, so a reply that was lost is still answered from the
            # peer's reply cache and the request is never executed twice.
            self.silences += 1
            self.max_tries = self.tries + self._ladder
            self._rto = self.max_rto_s
        self._transmitted(now)
        return True

    def _transmitted(self, now: float) -> None:
        """Count a transmission at ``now`` and schedule the next timeout (the backoff ladder)."""
        self.tries += 1
        self._next = now + self._rto
        self._rto = min(self._rto * self.backoff, self.max_rto_s)

    def matches(self, datagram: Datagram) -> bool:
        """Could ``datagram`` be the reply to this request?"""
        if datagram.txn_id != self.txn_id:
            return False
        if self.peer_role is not None and datagram.sender_role != self.peer_role:
            return False
        allowed = self._allowed  # reply types only: a request is never in it
        return datagram.msg_type in allowed if allowed is not None else not datagram.is_request

    def handle_reply(self, datagram: Datagram) -> bool:
        """Offer a reply; True if it completed this transaction."""
        if self.state is not _PENDING or not self.matches(datagram):
            return False
        self.state = TxnState.COMPLETED
        self.reply = datagram
        self._next = None
        return True

    def cancel(self) -> None:
        if not self.done:
            self.state = TxnState.CANCELLED
            self._next = None

    def _fail(self, why: str) -> None:
        self.state = TxnState.FAILED
        self.failure = why
        self._next = None


def check_transaction_arguments(
    txn_id: int, rto_s: float, max_tries: int, backoff: float, max_rto_s: float, timeout_s: float | None,
    persist: bool = False,
) -> None:
    """Raise ``ValueError`` for arguments :class:`ClientTransaction` refuses (a shell can check
    before it sends anything)."""
    if (0 <= txn_id <= _U32 and rto_s > 0 and max_rto_s > 0 and max_tries >= 1 and backoff >= 1.0
            and (timeout_s is None or timeout_s > 0) and not (persist and timeout_s is None)):
        return
    if persist and timeout_s is None:
        raise ValueError("a persistent transaction needs timeout_s")
    if not 0 <= txn_id <= _U32:
        raise ValueError(f"txn_id={txn_id} is not a u32")
    if rto_s <= 0 or max_rto_s <= 0:
        raise ValueError("rto_s and max_rto_s must be > 0")
    if max_tries < 1:
        raise ValueError("max_tries must be >= 1")
    if backoff < 1.0:
        raise ValueError("backoff must be >= 1")
    if timeout_s is not None and timeout_s <= 0:
        raise ValueError("timeout_s must be > 0")
    raise ValueError("invalid transaction arguments")  # e.g. NaN, which fails every comparison


@dataclass
class TimeoutActions:
    """What :meth:`TransactionTable.handle_timeout` asks the shell to do."""

    send: list[ClientTransaction] = field(default_factory=list)  # transmit datagram_factory()
    failed: list[ClientTransaction] = field(default_factory=list)  # report failure
    silent: list[ClientTransaction] = field(default_factory=list)  # persistent, a ladder went unanswered


class TransactionTable:
    """Pending client transactions of one endpoint.

    Txn ids start at a random u32 (so a restarted process does not reuse the ids of its previous
    life in the same order) and increase, skipping 0 and ids still in use. Replies that match
    nothing pending are ignored and counted: ``late_replies`` when the txn id belongs to a
    recently finished transaction (a reply to a retransmission, or after a timeout),
    ``unmatched_replies`` otherwise (unknown id, wrong role or wrong reply type).
    """

    def __init__(self, *, first_id: int | None = None, recent: int = 1024) -> None:
        self._next_id = secrets.randbelow(_U32) + 1 if first_id is None else first_id
        self._pending: dict[int, ClientTransaction] = {}
        self._recent: deque[int] = deque(maxlen=recent)
        self._recent_set: set[int] = set()
        self.counters = {"late_replies": 0, "unmatched_replies": 0}

    def __len__(self) -> int:
        return len(self._pending)

    def __contains__(self, txn_id: int) -> bool:
        return txn_id in self._pending

    def get(self, txn_id: int) -> ClientTransaction | None:
        return self._pending.get(txn_id)

    def pending(self) -> Iterable[ClientTransaction]:
        return list(self._pending.values())

    def allocate_id(self) -> int:
        """A txn id not in use (never 0)."""
        while True:
            txn_id = self._next_id & _U32
            self._next_id = txn_id + 1
            if txn_id and txn_id not in self._pending:
                return txn_id

    def add(self, tx: ClientTransaction) -> None:
        if tx.txn_id in self._pending:
            raise ValueError(f"txn_id {tx.txn_id} already pending")
        self._pending[tx.txn_id] = tx

    def next_timeout(self) -> float | None:
        times = [t for tx in self._pending.values() if (t := tx.next_timeout()) is not None]
        return min(times) if times else None

    def handle_timeout(self, now: float) -> TimeoutActions:
        """Run every due timer: returns transactions to (re)transmit and the ones that failed."""
        actions = TimeoutActions()
        for tx in list(self._pending.values()):
            due = tx.next_timeout()
            if due is None or now < due:
                continue
            silences = tx.silences
            if tx.handle_timeout(now):
                actions.send.append(tx)
                if tx.silences != silences:
                    actions.silent.append(tx)
            elif tx.done:
                self._finish(tx)
                actions.failed.append(tx)
        return actions

    def handle_reply(self, datagram: Datagram) -> ClientTransaction | None:
        """Match a reply; returns the completed transaction, or None (counted) if none matches."""
        tx = self._pending.get(datagram.txn_id)
        if tx is not None and tx.handle_reply(datagram):
            self._finish(tx)
            return tx
        if tx is None and datagram.txn_id in self._recent_set:
            self.counters["late_replies"] += 1
        else:
            self.counters["unmatched_replies"] += 1
        return None

    def cancel(self, txn_id: int) -> ClientTransaction | None:
        tx = self._pending.get(txn_id)
        if tx is not None:
            tx.cancel()
            self._finish(tx)
        return tx

    def _finish(self, tx: ClientTransaction) -> None:
        self._pending.pop(tx.txn_id, None)
        if len(self._recent) == self._recent.maxlen:
            self._recent_set.discard(self._recent[0])
        self._recent.append(tx.txn_id)
        self._recent_set.add(tx.txn_id)


# ---------------------------------------------------------------------------------------------
# server side

RequestKey = tuple[int, int, int]  # (sender role, boot_id, txn_id)


class CacheStatus(enum.Enum):
    NEW = "new"  # first copy: now marked in progress, serve it
    IN_PROGRESS = "in_progress"  # a copy is being served: drop this one, the reply will come
    DONE = "done"  # answered before: send the cached reply again


@dataclass(frozen=True)
class CacheLookup:
    status: CacheStatus
    reply: Any = None


_IN_PROGRESS = object()
_ABSENT = object()
# lookups are immutable: the two without a reply are shared (one per served request otherwise)
_LOOKUP_NEW = CacheLookup(CacheStatus.NEW)
_LOOKUP_IN_PROGRESS = CacheLookup(CacheStatus.IN_PROGRESS)


class ReplyCache:
    """Bounded map request key -> reply, for idempotent handling of retransmitted requests.

    :meth:`begin` is called for every incoming request: the first copy gets ``NEW`` (and the key
    is marked in progress), later copies get ``IN_PROGRESS`` or ``DONE`` with the reply. The
    server then calls :meth:`complete` with the reply, or :meth:`abandon` when it chose not to
    answer (so a retransmission is served afresh). Oldest entries are evicted beyond
    ``max_entries``; the reply is stored as given (the endpoint stores the message and re-encodes
    it with a fresh seq).
    """

    def __init__(self, max_entries: int = 1024) -> None:
        if max_entries < 1:
            raise ValueError("max_entries must be >= 1")
        self.max_entries = max_entries
        self._entries: OrderedDict[Hashable, Any] = OrderedDict()
        self.evictions = 0

    def __len__(self) -> int:
        return len(self._entries)

    def __contains__(self, key: Hashable) -> bool:
        return key in self._entries

    def begin(self, key: Hashable) -> CacheLookup:
        value = self._entries.get(key, _ABSENT)
        if value is _ABSENT:
            self._insert(key, _IN_PROGRESS)
            return _LOOKUP_NEW
        if value is _IN_PROGRESS:
            return _LOOKUP_IN_PROGRESS
        return CacheLookup(CacheStatus.DONE, value)

    def complete(self, key: Hashable, reply: Any) -> None:
        """Store the reply of a request (also if its entry was evicted meanwhile)."""
        if key in self._entries:
            self._entries[key] = reply
        else:
            self._insert(key, reply)

    def abandon(self, key: Hashable) -> None:
        """Forget an in-progress request that produced no reply."""
        if self._entries.get(key, None) is _IN_PROGRESS:
            del self._entries[key]

    def forget_before(self, role: int, boot_id: int) -> int:
        """Drop entries of ``role`` from boots older than ``boot_id`` (the peer restarted)."""
        stale = [
            k
            for k in self._entries
            if isinstance(k, tuple) and len(k) == 3 and k[0] == role and k[1] < boot_id
        ]
        for k in stale:
            del self._entries[k]
        return len(stale)

    def _insert(self, key: Hashable, value: Any) -> None:
        self._entries[key] = value
        if len(self._entries) <= self.max_entries:
            return
        while len(self._entries) > self.max_entries:
            self._entries.popitem(last=False)
            self.evictions += 1
