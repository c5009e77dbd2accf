"""The sans-IO fault model of ``ris-testbed chaos`` (ris_testbed/chaos.py): one :class:`FaultPolicy`
per direction of a link, datagrams and ``now`` in, ``(release_time, bytes)`` out, no clock and
no sockets inside, deterministic for a seed. :class:`FaultSpec` holds a direction's parameters.
"""

from __future__ import annotations

import hashlib
import math
import random
from dataclasses import dataclass

from ris_core.errors import ConfigError

__all__ = ["Addr", "Release", "DEFAULT_MAX_HOLD_S", "FaultSpec", "FaultPolicy", "PolicyStats", "derive_seed"]

Addr = tuple[str, int]
Release = tuple[float, bytes]

# How long a reordered datagram waits for a successor before it is let go anyway.
DEFAULT_MAX_HOLD_S = 0.05


def _check_probability(name: str, p: float) -> float:
    p = float(p)
    if not (0.0 <= p <= 1.0):
        raise ConfigError(f"chaos: {name} must be a probability in [0, 1], got {p!r}")
    return p


def _check_duration(name: str, t_s: float) -> float:
    t_s = float(t_s)
    if not (math.isfinite(t_s) and t_s >= 0.0):
        raise ConfigError(f"chaos: {name} must be a finite duration >= 0 s, got {t_s!r}")
    return t_s


@dataclass(frozen=True)
class FaultSpec:
    """Fault parameters for one direction, without a seed (a seed is given per policy instance).

    ``loss``, ``duplicate`` and ``reorder`` are probabilities per datagram; ``delay_s`` is a fixed
    one-way delay to which uniform jitter in ``[0, jitter_s]`` is added; a reordered datagram is
    held until after the next forwarded one or for at most ``max_hold_s``.
    """

    loss: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0
    max_hold_s: float = DEFAULT_MAX_HOLD_S

    def __post_init__(self) -> None:
        for name in ("loss", "duplicate", "reorder"):
            object.__setattr__(self, name, _check_probability(name, getattr(self, name)))
        for name in ("delay_s", "jitter_s", "max_hold_s"):
            object.__setattr__(self, name, _check_duration(name, getattr(self, name)))

    def policy(self, seed: int) -> FaultPolicy:
        """A fresh policy with these parameters and ``seed``."""
        return FaultPolicy.from_spec(self, seed)


@dataclass
class PolicyStats:
    """What a policy decided so far. ``reordered`` counts datagrams that were held back."""

    received: int = 0
    dropped: int = 0
    duplicated: int = 0
    reordered: int = 0


@dataclass
class _Held:
    copies: list[Release]
    deadline: float


def derive_seed(seed: int, *labels: object) -> int:
    """A 64-bit seed derived from ``seed`` and ``labels``, stable across runs and platforms.

    Gives every direction of every link its own independent stream from one user-facing seed
    (Python's ``hash`` is salted per process, so it cannot be used here).
    """
    text = "/".join([str(int(seed)), *map(str, labels)])
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "big")


class FaultPolicy:
    """Sans-IO fault decisions for one direction of a link.

    :meth:`decide` takes one arriving datagram and returns 0, 1 or 2 copies with absolute release
    times on the caller's clock; a datagram picked for reordering is held and comes out of a later
    :meth:`decide` (right after the next forwarded datagram) or of :meth:`handle_timeout` once
    :meth:`next_deadline` has passed. Copies that share a release time must be sent in list order.

    Every datagram consumes exactly five draws from the seeded generator whatever the parameters,
    so the decisions depend only on the seed and the arrival sequence, and e.g. raising ``loss``
    with the same seed drops a superset of the datagrams dropped before.

    Only one datagram is held at a time: a datagram arriving while another is held releases it and
    is not itself held, so the fraction of datagrams held is ``reorder / (1 + reorder)`` when
    nothing is lost.
    """

    def __init__(
        self,
        loss: float = 0.0,
        duplicate: float = 0.0,
        reorder: float = 0.0,
        delay_s: float = 0.0,
        jitter_s: float = 0.0,
        seed: int = 0,
        *,
        max_hold_s: float = DEFAULT_MAX_HOLD_S,
    ) -> None:
        self.spec = FaultSpec(loss, duplicate, reorder, delay_s, jitter_s, max_hold_s)
        self.seed = int(seed)
        self._rng = random.Random(self.seed)
        self._held: _Held | None = None
        self.stats = PolicyStats()

    @classmethod
    def from_spec(cls, spec: FaultSpec, seed: int) -> FaultPolicy:
        """Build a policy from a :class:`FaultSpec`."""
        return cls(
            spec.loss,
            spec.duplicate,
            spec.reorder,
            spec.delay_s,
            spec.jitter_s,
            seed,
            max_hold_s=spec.max_hold_s,
        )

    @property
    def held(self) -> int:
        """Number of copies held back for reordering (0 when nothing is held)."""
        return 0 if self._held is None else len(self._held.copies)

    def next_deadline(self) -> float | None:
        """When :meth:`handle_timeout` must be called to release the held datagram, if any."""
        return None if self._held is None else self._held.deadline

    def handle_timeout(self, now: float) -> list[Release]:
        """Release the held datagram if its maximum hold time has passed by ``now``."""
        held = self._held
        if held is None or now < held.deadline:
            return []
        self._held = None
        return [(max(r, now), data) for r, data in held.copies]

    def decide(self, now: float, datagram: bytes) -> list[Release]:
        """Decide the fate of ``datagram`` arriving at ``now`` (seconds, any monotonic clock)."""
        s = self.spec
        rng = self._rng
        u_loss, u_dup, u_reorder, u_jit1, u_jit2 = (rng.random() for _ in range(5))
        self.stats.received += 1
        # A hold that expired before this arrival goes out first, whether or not the caller ran
        # the timer, so the result does not depend on timer punctuality.
        out = self.handle_timeout(now)

        if u_loss < s.loss:
            # A lost datagram does not end a hold: the held one waits for a datagram it can follow.
            self.stats.dropped += 1
            return out

        copies = [(now + s.delay_s + u_jit1 * s.jitter_s, datagram)]
        if u_dup < s.duplicate:
            # The duplicate gets its own jitter, like a link-layer retransmission would.
            copies.append((now + s.delay_s + u_jit2 * s.jitter_s, datagram))
            self.stats.duplicated += 1

        if self._held is not None:
            held, self._held = self._held, None
            after = max(r for r, _ in copies)
            return out + copies + [(max(r, after), data) for r, data in held.copies]

        if u_reorder < s.reorder:
            self._held = _Held(copies, deadline=now + s.max_hold_s)
            self.stats.reordered += 1
            return out
        return out + copies
