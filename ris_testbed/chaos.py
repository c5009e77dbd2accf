"""Seeded fault-injecting UDP relay between two daemons, and ``ris-testbed chaos``.

Two daemons A and B normally send datagrams straight to each other. To emulate a lossy factory
network a relay sits between them and binds two sockets:

* ``listen_a``: A is configured to send here as if it were B. Datagrams arriving here are forwarded
  *from the listen_b socket* to B's real address.
* ``listen_b``: B sends here as if it were A; forwarded from the listen_a socket to A's real address.

So each daemon sees its peer at one relay address, both for sending and as the source of what it
receives, and no daemon needs to know the relay exists.

The fault model is a sans-IO core, :class:`FaultPolicy` (one per direction): datagrams and ``now``
in, ``(release_time, bytes)`` out, no clock and no sockets inside, deterministic for a seed. The
asyncio shell :class:`ChaosRelay` owns the sockets and a single timer; :class:`ChaosNetwork` puts
one relay on every link of the three-daemon testbed.
"""

from __future__ import annotations

import argparse
import asyncio
import hashlib
import heapq
import ipaddress
import itertools
import math
import random
import socket
import sys
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass
from typing import Any

from ris_core.shell.daemon import stop_on_signals
from ris_core.errors import ConfigError

__all__ = [
    "Addr",
    "FaultSpec",
    "FaultPolicy",
    "PolicyStats",
    "LinkCounters",
    "ChaosRelay",
    "ChaosNetwork",
    "DEFAULT_LINKS",
    "derive_seed",
    "parse_hostport",
    "format_hostport",
    "register",
    "run",
]

Addr = tuple[str, int]
Release = tuple[float, bytes]

DEFAULT_LISTEN_HOST = "127.0.0.1"
# How long a reordered datagram waits for a successor before it is let go anyway.
DEFAULT_MAX_HOLD_S = 0.05
# asyncio may fire a timer up to its clock resolution early; releasing this much early avoids a
# re-arm spin and is far below any delay worth emulating.
_EARLY_S = 1e-4

# Linux constants missing from Python 3.11's socket module: ask for ICMP errors (port unreachable
# when a daemon is not up) on unconnected UDP sockets, which otherwise swallow them silently.
_LINUX_IP_RECVERR = 11
_LINUX_IPV6_RECVERR = 25

# The testbed's links as (A, B) pairs; A is the side whose real address is the relay's a_addr.
DEFAULT_LINKS: tuple[tuple[str, str], ...] = (
    ("controller", "emulator"),
    ("ue_agent", "emulator"),
    ("ue_agent", "controller"),
)


# --------------------------------------------------------------------------------------------
# Sans-IO core
# --------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------
# asyncio shell
# --------------------------------------------------------------------------------------------


@dataclass
class LinkCounters:
    """Counters for one direction of a relay.

    ``received`` datagrams arrived; ``forwarded`` copies were handed to the socket (duplicates
    count twice); ``dropped`` were lost on purpose; ``duplicated`` got a second copy;
    ``reordered`` were held back; ``send_errors`` are socket errors on the outgoing side: a
    failed send, or (on Linux) an ICMP port-unreachable because the peer is not up yet, which
    arrives after the copy was already counted as forwarded.
    """

    received: int = 0
    forwarded: int = 0
    dropped: int = 0
    duplicated: int = 0
    reordered: int = 0
    send_errors: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class _Direction:
    """One direction of a relay: its policy, the socket it sends from and where to."""

    def __init__(self, name: str, policy: FaultPolicy) -> None:
        self.name = name
        self.policy = policy
        self.out_transport: asyncio.DatagramTransport | None = None
        self.dest: Addr | None = None
        self.forwarded = 0
        self.send_errors = 0

    def counters(self) -> LinkCounters:
        st = self.policy.stats
        return LinkCounters(
            received=st.received,
            forwarded=self.forwarded,
            dropped=st.dropped,
            duplicated=st.duplicated,
            reordered=st.reordered,
            send_errors=self.send_errors,
        )


class _RelayProtocol(asyncio.DatagramProtocol):
    def __init__(self, relay: ChaosRelay, inbound: _Direction, outbound: _Direction) -> None:
        self._relay = relay
        self._inbound = inbound  # datagrams arriving on this socket travel this way
        self._outbound = outbound  # this socket sends for this direction

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self._relay._on_datagram(self._inbound, data)

    def error_received(self, exc: Exception) -> None:
        # Errors on a UDP socket come from what it sent, i.e. from the direction it sends for.
        self._outbound.send_errors += 1


def _report_icmp_errors(sock: Any) -> None:
    """Best effort: have the kernel report ICMP errors so they show up as ``send_errors``."""
    if not sys.platform.startswith("linux"):
        return
    level, opt = (
        (socket.IPPROTO_IPV6, _LINUX_IPV6_RECVERR)
        if sock.family == socket.AF_INET6
        else (socket.IPPROTO_IP, _LINUX_IP_RECVERR)
    )
    try:
        sock.setsockopt(level, opt, 1)
    except OSError:
        pass


async def _resolve(loop: asyncio.AbstractEventLoop, addr: Addr, family: int) -> Addr:
    host, port = addr
    if not 0 < int(port) < 65536:
        raise ConfigError(f"chaos: destination port must be in 1..65535, got {port!r}")
    try:
        infos = await loop.getaddrinfo(host, int(port), family=family, type=socket.SOCK_DGRAM)
    except socket.gaierror as exc:
        raise ConfigError(f"chaos: cannot resolve {host!r}: {exc}") from exc
    if not infos:
        raise ConfigError(f"chaos: cannot resolve {host!r} for the listen socket's family")
    sockaddr = infos[0][4]
    return (sockaddr[0], sockaddr[1])


class ChaosRelay:
    """A fault-injecting UDP relay between daemon A (``a_addr``) and daemon B (``b_addr``).

    Configure A to send to :attr:`listen_a_addr` in place of B, and B to send to
    :attr:`listen_b_addr` in place of A. ``a_to_b`` applies to what A sends, ``b_to_a`` to what B
    sends; pass two distinct policy instances (each keeps its own state and statistics).
    Datagrams still in flight or held at :meth:`close` are discarded.
    """

    def __init__(
        self,
        a_addr: Addr,
        b_addr: Addr,
        listen_a: Addr = (DEFAULT_LISTEN_HOST, 0),
        listen_b: Addr = (DEFAULT_LISTEN_HOST, 0),
        a_to_b: FaultPolicy | None = None,
        b_to_a: FaultPolicy | None = None,
    ) -> None:
        a_to_b = a_to_b if a_to_b is not None else FaultPolicy()
        b_to_a = b_to_a if b_to_a is not None else FaultPolicy()
        if a_to_b is b_to_a:
            raise ValueError("a_to_b and b_to_a must be distinct FaultPolicy instances")
        self.a_addr = (a_addr[0], int(a_addr[1]))
        self.b_addr = (b_addr[0], int(b_addr[1]))
        self._listen = {"a": (listen_a[0], int(listen_a[1])), "b": (listen_b[0], int(listen_b[1]))}
        self._ab = _Direction("a_to_b", a_to_b)
        self._ba = _Direction("b_to_a", b_to_a)
        self._transports: dict[str, asyncio.DatagramTransport] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        # Release queue shared by both directions: (release_time, seq, direction, data). The
        # sequence number keeps list order for equal release times, which reordering relies on.
        self._queue: list[tuple[float, int, _Direction, bytes]] = []
        self._seq = itertools.count()
        self._timer: asyncio.TimerHandle | None = None
        self._timer_at: float | None = None
        self._closed = False

    # -- lifecycle ---------------------------------------------------------------------------

    async def start(self) -> None:
        """Bind both listen sockets and resolve the destinations."""
        if self._loop is not None:
            raise RuntimeError("ChaosRelay already started")
        loop = asyncio.get_running_loop()
        self._loop = loop
        try:
            for side, inbound, outbound in (("a", self._ab, self._ba), ("b", self._ba, self._ab)):
                transport, _ = await loop.create_datagram_endpoint(
                    lambda i=inbound, o=outbound: _RelayProtocol(self, i, o),
                    local_addr=self._listen[side],
                )
                self._transports[side] = transport
                outbound.out_transport = transport
                _report_icmp_errors(transport.get_extra_info("socket"))
            # B is reached from the listen_b socket, A from the listen_a socket.
            self._ab.dest = await _resolve(loop, self.b_addr, self._family("b"))
            self._ba.dest = await _resolve(loop, self.a_addr, self._family("a"))
            own = {self._sockname("a"), self._sockname("b")}
            for d in (self._ab, self._ba):
                if d.dest in own:
                    raise ConfigError(f"chaos: {d.name} destination {d.dest} is the relay itself")
        except BaseException:
            await self.close()
            raise

    async def close(self) -> None:
        """Close both sockets and discard what is still queued or held."""
        self._closed = True
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
            self._timer_at = None
        self._queue.clear()
        for t in self._transports.values():
            t.close()
        self._transports.clear()
        # Let the transports' close callbacks run so nothing leaks past this await.
        await asyncio.sleep(0)

    async def __aenter__(self) -> ChaosRelay:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # -- addresses and counters ---------------------------------------------------------------

    def _family(self, side: str) -> int:
        return self._transports[side].get_extra_info("socket").family

    def _sockname(self, side: str) -> Addr:
        name = self._transports[side].get_extra_info("sockname")
        return (name[0], name[1])

    @property
    def listen_a_addr(self) -> Addr:
        """Where A must send to reach B (and the source B's datagrams appear to come from)."""
        return self._sockname("a")

    @property
    def listen_b_addr(self) -> Addr:
        """Where B must send to reach A (and the source A's datagrams appear to come from)."""
        return self._sockname("b")

    @property
    def counters(self) -> dict[str, LinkCounters]:
        """Snapshot of the counters, keyed ``"a_to_b"`` and ``"b_to_a"``."""
        return {d.name: d.counters() for d in (self._ab, self._ba)}

    @property
    def in_flight(self) -> int:
        """Datagrams queued for a later release plus those held for reordering."""
        return len(self._queue) + self._ab.policy.held + self._ba.policy.held

    # -- datagram path ------------------------------------------------------------------------

    def _on_datagram(self, direction: _Direction, data: bytes) -> None:
        if self._closed or self._loop is None:
            return
        self._enqueue(direction, direction.policy.decide(self._loop.time(), data))
        self._service()

    def _enqueue(self, direction: _Direction, releases: Iterable[Release]) -> None:
        for release_time, data in releases:
            heapq.heappush(self._queue, (release_time, next(self._seq), direction, data))

    def _service(self) -> None:
        """Release what is due, then arm the single timer for the next due item or hold."""
        if self._closed or self._loop is None:
            return
        now = self._loop.time()
        for d in (self._ab, self._ba):
            deadline = d.policy.next_deadline()
            if deadline is not None and deadline <= now + _EARLY_S:
                self._enqueue(d, d.policy.handle_timeout(max(now, deadline)))
        while self._queue and self._queue[0][0] <= now + _EARLY_S:
            _, _, d, data = heapq.heappop(self._queue)
            self._send(d, data)

        due = [self._queue[0][0]] if self._queue else []
        due += [t for d in (self._ab, self._ba) if (t := d.policy.next_deadline()) is not None]
        when = min(due) if due else None
        if when != self._timer_at:
            if self._timer is not None:
                self._timer.cancel()
            self._timer = None if when is None else self._loop.call_at(when, self._on_timer)
            self._timer_at = when

    def _on_timer(self) -> None:
        self._timer = None
        self._timer_at = None
        self._service()

    def _send(self, direction: _Direction, data: bytes) -> None:
        transport = direction.out_transport
        if transport is None or transport.is_closing() or direction.dest is None:
            return
        # asyncio reports a failed sendto through error_received() instead of raising.
        errors_before = direction.send_errors
        try:
            transport.sendto(data, direction.dest)
        except OSError:
            direction.send_errors += 1
        if direction.send_errors == errors_before:
            direction.forwarded += 1


# --------------------------------------------------------------------------------------------
# Three-daemon helper
# --------------------------------------------------------------------------------------------


class ChaosNetwork:
    """One :class:`ChaosRelay` per link between the testbed daemons.

    ``daemons`` maps names (``"emulator"``, ``"controller"``, ``"ue_agent"``) to their real bound
    addresses. ``spec`` applies to every direction of every link unless ``overrides`` names the
    direction as ``(sender, receiver)``. Each direction gets its own stream derived from ``seed``.
    After :meth:`start`, :meth:`peers_for` gives the peer address map each daemon must be
    started with (``--peer NAME=HOST:PORT``).
    """

    def __init__(
        self,
        daemons: Mapping[str, Addr],
        spec: FaultSpec = FaultSpec(),
        seed: int = 0,
        *,
        overrides: Mapping[tuple[str, str], FaultSpec] | None = None,
        links: Iterable[tuple[str, str]] = DEFAULT_LINKS,
        listen_host: str = DEFAULT_LISTEN_HOST,
    ) -> None:
        self.daemons = {name: (a[0], int(a[1])) for name, a in daemons.items()}
        self.links = tuple((a, b) for a, b in links)
        overrides = dict(overrides or {})
        known = {frozenset(link) for link in self.links}
        for name in {n for link in self.links for n in link}:
            if name not in self.daemons:
                raise ConfigError(f"chaos: no address for daemon {name!r}")
        for src, dst in overrides:
            if frozenset((src, dst)) not in known:
                raise ConfigError(f"chaos: override for {src}->{dst}, which is not a link")
        if len(known) != len(self.links):
            raise ConfigError("chaos: a link is listed twice")

        def policy(src: str, dst: str) -> FaultPolicy:
            return overrides.get((src, dst), spec).policy(derive_seed(seed, src, dst))

        self._relays: dict[tuple[str, str], ChaosRelay] = {
            (a, b): ChaosRelay(
                self.daemons[a],
                self.daemons[b],
                listen_a=(listen_host, 0),
                listen_b=(listen_host, 0),
                a_to_b=policy(a, b),
                b_to_a=policy(b, a),
            )
            for a, b in self.links
        }
        self._started = False

    async def start(self) -> None:
        """Start every relay (all or none)."""
        try:
            for relay in self._relays.values():
                await relay.start()
        except BaseException:
            await self.close()
            raise
        self._started = True

    async def close(self) -> None:
        """Close every relay."""
        for relay in self._relays.values():
            await relay.close()
        self._started = False

    async def __aenter__(self) -> ChaosNetwork:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    def relay(self, x: str, y: str) -> ChaosRelay:
        """The relay on the link between ``x`` and ``y`` (either order)."""
        for (a, b), relay in self._relays.items():
            if {a, b} == {x, y}:
                return relay
        raise KeyError(f"no link between {x!r} and {y!r}")

    def peers_for(self, name: str) -> dict[str, Addr]:
        """Addresses ``name`` must send to, per peer, so that its traffic crosses the relays."""
        if not self._started:
            raise RuntimeError("ChaosNetwork.start() has not been awaited")
        if name not in self.daemons:
            raise KeyError(name)
        peers: dict[str, Addr] = {}
        for (a, b), relay in self._relays.items():
            if name == a:
                peers[b] = relay.listen_a_addr
            elif name == b:
                peers[a] = relay.listen_b_addr
        return peers

    def counters(self) -> dict[str, LinkCounters]:
        """Counters per direction, keyed ``"sender->receiver"``."""
        out: dict[str, LinkCounters] = {}
        for (a, b), relay in self._relays.items():
            c = relay.counters
            out[f"{a}->{b}"] = c["a_to_b"]
            out[f"{b}->{a}"] = c["b_to_a"]
        return out


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


def parse_hostport(text: str, default_host: str = DEFAULT_LISTEN_HOST) -> Addr:
    """Parse ``HOST:PORT``, ``[IPv6]:PORT`` or a bare ``PORT`` (host ``default_host``)."""
    text = text.strip()
    if text.startswith("["):
        host, sep, rest = text[1:].partition("]")
        if not sep or not rest.startswith(":"):
            raise ConfigError(f"chaos: bad address {text!r} (expected [IPv6]:PORT)")
        port_text = rest[1:]
    elif text.count(":") == 1:
        host, port_text = text.split(":")
    elif ":" not in text:
        host, port_text = default_host, text
    else:
        raise ConfigError(f"chaos: bad address {text!r} (write IPv6 as [ADDR]:PORT)")
    if not host:
        host = default_host
    try:
        port = int(port_text)
    except ValueError:
        raise ConfigError(f"chaos: bad port in {text!r}") from None
    if not 0 <= port < 65536:
        raise ConfigError(f"chaos: port out of range in {text!r}")
    return (host, port)


def format_hostport(addr: Addr) -> str:
    """Inverse of :func:`parse_hostport` (brackets around IPv6 literals)."""
    host, port = addr[0], addr[1]
    try:
        if ipaddress.ip_address(host).version == 6:
            return f"[{host}]:{port}"
    except ValueError:
        pass
    return f"{host}:{port}"


def _probability(text: str) -> float:
    try:
        return _check_probability("probability", float(text))
    except (ValueError, ConfigError) as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _milliseconds(text: str) -> float:
    try:
        return _check_duration("duration", float(text))
    except (ValueError, ConfigError) as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


# (option stem, FaultSpec field, argparse type, scale from option units to spec units, help)
_FAULT_OPTIONS = (
    ("loss", "loss", _probability, 1.0, "probability a datagram is dropped"),
    ("duplicate", "duplicate", _probability, 1.0, "probability a datagram is sent twice"),
    ("reorder", "reorder", _probability, 1.0, "probability a datagram is held behind the next"),
    ("delay-ms", "delay_s", _milliseconds, 1e-3, "fixed one-way delay in ms"),
    ("jitter-ms", "jitter_s", _milliseconds, 1e-3, "extra uniform delay in [0, X] ms"),
    ("max-hold-ms", "max_hold_s", _milliseconds, 1e-3, "longest hold of a reordered datagram"),
)


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``chaos`` sub-command; its handler is stored as ``func`` (``run(args) -> int``)."""
    p = subparsers.add_parser(
        "chaos",
        help="fault-injecting UDP relay between two daemons",
        description=(
            "Relay UDP between daemon A and daemon B with seeded loss, duplication, reordering, "
            "delay and jitter. Point A at the printed listen_a address in place of B, and B at "
            "listen_b in place of A. Runs until SIGINT/SIGTERM, then prints the counters."
        ),
    )
    p.add_argument("--a", required=True, metavar="HOST:PORT", help="daemon A's real address")
    p.add_argument("--b", required=True, metavar="HOST:PORT", help="daemon B's real address")
    p.add_argument("--listen-a", default=f"{DEFAULT_LISTEN_HOST}:0", metavar="HOST:PORT",
                   help="socket A sends to (default 127.0.0.1, ephemeral port)")
    p.add_argument("--listen-b", default=f"{DEFAULT_LISTEN_HOST}:0", metavar="HOST:PORT",
                   help="socket B sends to (default 127.0.0.1, ephemeral port)")
    for stem, fld, typ, scale, text in _FAULT_OPTIONS:
        default = round(getattr(FaultSpec(), fld) / scale, 9)
        p.add_argument(f"--{stem}", type=typ, default=default, metavar="X",
                       help=f"{text}, both directions (default {default:g})")
        for suffix, way in (("ab", "A to B"), ("ba", "B to A")):
            p.add_argument(f"--{stem}-{suffix}", type=typ, default=None, metavar="X",
                           help=f"override for {way}")
    p.add_argument("--seed", type=int, default=0, help="seed of the fault generator (default 0)")
    p.add_argument("--duration-s", type=float, default=None, metavar="S",
                   help="stop after S seconds instead of waiting for a signal")
    p.set_defaults(func=run)
    return p


def _spec_from_args(args: argparse.Namespace, suffix: str) -> FaultSpec:
    values = {}
    for stem, fld, _, scale, _ in _FAULT_OPTIONS:
        attr = stem.replace("-", "_")
        override = getattr(args, f"{attr}_{suffix}")
        values[fld] = (getattr(args, attr) if override is None else override) * scale
    return FaultSpec(**values)


async def _serve(args: argparse.Namespace) -> dict[str, LinkCounters]:
    a_addr = parse_hostport(args.a)
    b_addr = parse_hostport(args.b)
    relay = ChaosRelay(
        a_addr,
        b_addr,
        listen_a=parse_hostport(args.listen_a),
        listen_b=parse_hostport(args.listen_b),
        a_to_b=_spec_from_args(args, "ab").policy(derive_seed(args.seed, "a_to_b")),
        b_to_a=_spec_from_args(args, "ba").policy(derive_seed(args.seed, "b_to_a")),
    )
    with stop_on_signals(asyncio.Event()) as stop:
        async with relay:
            print(f"chaos a={format_hostport(a_addr)} b={format_hostport(b_addr)} seed={args.seed}")
            print(f"listen_a={format_hostport(relay.listen_a_addr)}")
            print(f"listen_b={format_hostport(relay.listen_b_addr)}", flush=True)
            try:
                await asyncio.wait_for(stop.wait(), timeout=args.duration_s)
            except TimeoutError:
                pass
            return relay.counters


def run(args: argparse.Namespace) -> int:
    """Handler of ``ris-testbed chaos``: 0 on a clean stop, 2 on a bad option, 1 if binding fails."""
    try:
        counters = asyncio.run(_serve(args))
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"error: chaos relay: {exc}", file=sys.stderr)
        return 1
    for name, c in counters.items():
        print(name + " " + " ".join(f"{k}={v}" for k, v in c.as_dict().items()))
    sys.stdout.flush()
    return 0
