"""The parts of a request/reply transaction over unreliable datagrams, sans-IO (no sockets, no clock).

- :class:`RetransmissionPolicy`: the configured bounds of the retransmission timer.
- :class:`RttEstimator`: RFC 6298's smoothed round-trip time and variation, and the timeout
  ``RTO = SRTT + max(G, 4 RTTVAR)`` clamped to the policy's floor and ceiling. The endpoint keeps
  one per peer address and request type: an ``Apply`` answered in 0.2 ms, a ``Measure`` of five
  readings and a ``Move`` of seconds differ by orders of magnitude, and one estimate for all of them
  would retransmit the slow ones needlessly and wait too long for the quick ones.
- :class:`ReplyCache`: the reply to each (role, boot_id, txn_id), so that a retransmitted request
  is answered again with the same reply and never executed twice.

Why the backoff is capped: with a loss probability p per direction, a request/reply round trip
succeeds with q = (1 - p)^2 (0.49 at 30 % loss). Waiting RTO * 2^k before try k + 1 has an
expected cost sum_k (1 - q)^k 2^k RTO, which diverges once 1 - q >= 1/2: a doubling ladder has no
finite mean on such a link. With the first tries at one RTO and the multiplier capped at
``backoff_cap`` the expected cost is about RTT + (1 - q) / q RTO: measured on the virtual testbed
(ris_testbed.netsim), 3-4x the jitter-only link at 30 % loss, 5 % duplication and reordering,
against 6x with doubling from the first try and 15x with today's uncapped ladder.
"""

from __future__ import annotations

import enum
import math
from collections import OrderedDict
from collections.abc import Hashable
from dataclasses import dataclass
from typing import Any

__all__ = ["RetransmissionPolicy", "RttEstimator", "CacheStatus", "CacheLookup", "ReplyCache", "RequestKey"]

# RFC 6298 section 2: alpha = 1/8, beta = 1/4, K = 4.
_ALPHA, _BETA, _K = 0.125, 0.25, 4.0


@dataclass(frozen=True)
class RetransmissionPolicy:
    """Bounds of the retransmission timer (``network.*`` in the config).

    ``initial_rto_s`` is used until the first round trip has been measured; ``min_rto_s`` and
    ``max_rto_s`` clamp every RTO; ``max_tries`` transmissions make one ladder (after it a request
    fails, or a persistent one reports its peer silent and goes on). The first ``steady_tries``
    tries each wait one RTO: on a lossy link they are independent losses, and doubling there is
    what makes loss expensive. From then on the wait doubles per try up to ``backoff_cap`` times
    the RTO, for a peer that is busy or down. ``granularity_s`` is RFC 6298's G.

    ``stall_rto_s`` is the RTO floor for ``stall_hold_s`` after a needless resend to a peer (its
    server got two copies: a stall, not a loss; the endpoint detects it, docs/protocol.md §7),
    for request types whose SRTT is below ``min_rto_s``: a peer on a loaded host answers most
    requests at once and some only when the scheduler runs it again, and those stalls never reach
    SRTT and RTTVAR, because a request that waited longer than its RTO was resent and Karn's rule
    discards its sample. So a loaded host's RTO rises while a quiet one keeps its low one (0
    disables it). Where the round trip itself is milliseconds, its jitter is in RTTVAR already
    and a higher floor would only delay each loss recovery (the 30 %-loss bound).

    ``ack_delay_s`` is QUIC's max_ack_delay: a server acknowledges a request it has not answered
    within it (docs/protocol.md §7). A requester's RTO for an acknowledged request type holds it,
    because an Ack's round-trip sample keeps its hold (a reply's has it taken out).
    """

    initial_rto_s: float = 0.05
    min_rto_s: float = 0.002
    max_rto_s: float = 1.0
    max_tries: int = 8
    backoff_cap: float = 4.0
    steady_tries: int = 3
    granularity_s: float = 0.001
    ack_delay_s: float = 0.001
    stall_rto_s: float = 0.02
    stall_hold_s: float = 10.0

    def __post_init__(self) -> None:
        values = (self.initial_rto_s, self.min_rto_s, self.max_rto_s, self.backoff_cap, self.granularity_s,
                  self.ack_delay_s, self.stall_rto_s, self.stall_hold_s)
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in values):
            raise ValueError("retransmission policy values must be finite numbers")
        if not 0 < self.min_rto_s <= self.max_rto_s:
            raise ValueError("need 0 < min_rto_s <= max_rto_s")
        if self.initial_rto_s <= 0 or min(self.granularity_s, self.ack_delay_s, self.stall_rto_s,
                                          self.stall_hold_s) < 0:
            raise ValueError("initial_rto_s must be > 0; granularity_s, ack_delay_s and the stall_* >= 0")
        if type(self.max_tries) is not int or self.max_tries < 1:
            raise ValueError("max_tries must be an integer >= 1")
        if self.backoff_cap < 1:
            raise ValueError("backoff_cap must be >= 1")
        if type(self.steady_tries) is not int or self.steady_tries < 1:
            raise ValueError("steady_tries must be an integer >= 1")

    def clamp(self, rto_s: float) -> float:
        return min(max(rto_s, self.min_rto_s), self.max_rto_s)

    def wait_s(self, rto_s: float, tries: int, ladder: int | None = None) -> float:
        """How long to wait for a reply after transmission number ``tries`` (1 = the first).

        Past two whole ``ladder``s of tries unanswered (a persistent request) the peer is down,
        not lossy (at 30 % loss sixteen lost round trips in a row happen once in 50,000; one
        ladder, once in 200, was still a measurable cost on the virtual testbed): the wait doubles
        on from ``backoff_cap`` x RTO up to ``max_rto_s``, so a dead peer costs one datagram a
        second, not hundreds, and one warning every few seconds."""
        backoff = min(2.0 ** max(tries - self.steady_tries, 0), self.backoff_cap)
        if ladder is not None and tries > 2 * ladder:
            backoff *= 2.0 ** min(tries - 2 * ladder, 30)
        return min(rto_s * backoff, self.max_rto_s)


class RttEstimator:
    """Smoothed RTT of one kind of request to one peer (RFC 6298, section 2)."""

    __slots__ = ("srtt_s", "rttvar_s", "samples")

    def __init__(self) -> None:
        self.srtt_s: float | None = None
        self.rttvar_s = 0.0
        self.samples = 0

    def update(self, rtt_s: float) -> None:
        """Add one sample. Only from a request that was sent once (Karn's rule): the reply to a
        retransmitted request cannot be told apart from the reply to its first copy."""
        if not rtt_s >= 0.0:  # negative or NaN: a clock that went backwards, never a sample
            return
        if self.srtt_s is None:
            self.srtt_s, self.rttvar_s = rtt_s, rtt_s / 2.0
        else:
            self.rttvar_s = (1.0 - _BETA) * self.rttvar_s + _BETA * abs(self.srtt_s - rtt_s)
            self.srtt_s = (1.0 - _ALPHA) * self.srtt_s + _ALPHA * rtt_s
        self.samples += 1

    def rto_s(self, policy: RetransmissionPolicy) -> float:
        if self.srtt_s is None:
            return policy.clamp(policy.initial_rto_s)
        return policy.clamp(self.srtt_s + max(policy.granularity_s, _K * self.rttvar_s))


# ---------------------------------------------------------------------------------------------
# server side

RequestKey = tuple[Hashable, int, int]  # (sender: role and instance, boot_id, txn_id)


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
_LOOKUP_NEW = CacheLookup(CacheStatus.NEW)
_LOOKUP_IN_PROGRESS = CacheLookup(CacheStatus.IN_PROGRESS)


class ReplyCache:
    """Bounded map request key -> reply, for idempotent handling of retransmitted requests.

    :meth:`begin` is called for every incoming request: the first copy gets ``NEW`` (and the key
    is marked in progress), later copies get ``IN_PROGRESS`` or ``DONE`` with the reply. The
    server then calls :meth:`complete` with the reply, or :meth:`abandon` when it chose not to
    answer (so a retransmission is served afresh). Oldest entries are evicted beyond
    ``max_entries``.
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

    def in_progress(self, key: Hashable) -> bool:
        return self._entries.get(key, None) is _IN_PROGRESS

    def forget_before(self, peer: Hashable, boot_id: int) -> int:
        """Drop entries of ``peer`` (a key's first item) from boots older than ``boot_id`` (it restarted)."""
        stale = [k for k in self._entries
                 if isinstance(k, tuple) and len(k) == 3 and k[0] == peer and k[1] < boot_id]
        for k in stale:
            del self._entries[k]
        return len(stale)

    def _insert(self, key: Hashable, value: Any) -> None:
        self._entries[key] = value
        while len(self._entries) > self.max_entries:
            self._entries.popitem(last=False)
            self.evictions += 1
