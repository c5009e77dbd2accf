"""Token buckets per source address, with bounded memory and a clock passed in (sans-IO).

Used by :class:`~ris_core.net.endpoint.EndpointCore` to bound its ``Nack(WRONG_BOOT)`` answers: a
recorded first contact can be replayed forever (it is addressed to no boot, so it is valid for
every boot of ours), and each replay would otherwise cost an encode, a send, and a datagram the
genuine peer at the configured address must verify and drop (docs/protocol.md §5).
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Hashable

__all__ = ["SourceLimiter", "WRONG_BOOT_RATE_PER_S", "WRONG_BOOT_BURST", "WRONG_BOOT_SHARED_RATE_PER_S",
           "WRONG_BOOT_SHARED_BURST", "WRONG_BOOT_MAX_SOURCES"]

# Per source address: a genuine peer needs one WRONG_BOOT per request in flight when it first
# meets a boot of ours (a handful); 20 at once and 10 a second more leave it unhindered.
WRONG_BOOT_RATE_PER_S = 10.0
WRONG_BOOT_BURST = 20
# One budget shared by every source that is not a configured peer address, so spraying source
# addresses (each a fresh bucket) cannot multiply the answers.
WRONG_BOOT_SHARED_RATE_PER_S = 50.0
WRONG_BOOT_SHARED_BURST = 100
# Source buckets remembered at most; the least recently used is forgotten first.
WRONG_BOOT_MAX_SOURCES = 256


class _Bucket:
    __slots__ = ("tokens", "stamp")

    def __init__(self, tokens: float, stamp: float) -> None:
        self.tokens = tokens
        self.stamp = stamp

    def refill(self, now: float, rate_per_s: float, burst: float) -> None:
        # a clock that steps back refills nothing (and never drains)
        self.tokens = min(burst, self.tokens + max(now - self.stamp, 0.0) * rate_per_s)
        self.stamp = max(self.stamp, now)


class SourceLimiter:
    """``allow(source, now, shared=...)``: True (and one token spent) if ``source`` may be answered.

    Each source has a bucket of ``burst`` tokens refilled at ``rate_per_s``; a source with
    ``shared=True`` also spends from one bucket common to all such sources. At most
    ``max_sources`` buckets are kept: a forgotten source starts full again, which the shared
    bucket bounds. Refused calls spend nothing."""

    def __init__(self, rate_per_s: float = WRONG_BOOT_RATE_PER_S, burst: int = WRONG_BOOT_BURST, *,
                 shared_rate_per_s: float = WRONG_BOOT_SHARED_RATE_PER_S, shared_burst: int = WRONG_BOOT_SHARED_BURST,
                 max_sources: int = WRONG_BOOT_MAX_SOURCES) -> None:
        if not (rate_per_s >= 0 and shared_rate_per_s >= 0 and burst >= 1 and shared_burst >= 1 and max_sources >= 1):
            raise ValueError("rates must be >= 0, bursts and max_sources >= 1")
        self.rate_per_s = float(rate_per_s)
        self.burst = float(burst)
        self.shared_rate_per_s = float(shared_rate_per_s)
        self.shared_burst = float(shared_burst)
        self.max_sources = max_sources
        self._buckets: OrderedDict[Hashable, _Bucket] = OrderedDict()
        self._shared: _Bucket | None = None

    def __len__(self) -> int:
        return len(self._buckets)

    def allow(self, source: Hashable, now: float, *, shared: bool = True) -> bool:
        bucket = self._buckets.get(source)
        if bucket is None:
            if len(self._buckets) >= self.max_sources:
                self._buckets.popitem(last=False)
            bucket = self._buckets[source] = _Bucket(self.burst, now)
        else:
            self._buckets.move_to_end(source)
            bucket.refill(now, self.rate_per_s, self.burst)
        if bucket.tokens < 1.0:
            return False
        if shared:
            common = self._shared
            if common is None:
                common = self._shared = _Bucket(self.shared_burst, now)
            else:
                common.refill(now, self.shared_rate_per_s, self.shared_burst)
            if common.tokens < 1.0:
                return False
            common.tokens -= 1.0
        bucket.tokens -= 1.0
        return True
