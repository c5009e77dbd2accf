"""The asyncio shell of ``ris-testbed chaos`` (ris_testbed/chaos.py): :class:`ChaosRelay` owns the
two sockets of one link and a single timer around the sans-IO :class:`~ris_testbed.chaos_policy.FaultPolicy`
of each direction; :class:`ChaosNetwork` puts one relay on every link of the three-daemon testbed.
"""

from __future__ import annotations

import asyncio
import heapq
import itertools
import os
import socket
import sys
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass
from typing import Any

from ris_core.errors import ConfigError

from .chaos_policy import Addr, FaultPolicy, FaultSpec, Release, derive_seed

__all__ = ["DEFAULT_LISTEN_HOST", "DEFAULT_LINKS", "LinkCounters", "ChaosRelay", "ChaosNetwork"]

DEFAULT_LISTEN_HOST = "127.0.0.1"
# asyncio may fire a timer up to its clock resolution early; releasing this much early avoids a
# re-arm spin and is far below any delay worth emulating.
_EARLY_S = 1e-4

# Linux constants missing from Python 3.11's socket module: ask for ICMP errors (port unreachable
# when a daemon is not up) on unconnected UDP sockets, which otherwise swallow them silently.
_LINUX_IP_RECVERR = 11
_LINUX_IPV6_RECVERR = 25
# recvmsg flag that reads the socket's error queue (where IP_RECVERR puts each ICMP error)
_ERRQUEUE = getattr(socket, "MSG_ERRQUEUE", None) if sys.platform.startswith("linux") else None

# The testbed's links as (A, B) pairs; A is the side whose real address is the relay's a_addr.
DEFAULT_LINKS: tuple[tuple[str, str], ...] = (
    ("controller", "emulator"),
    ("ue_agent", "emulator"),
    ("ue_agent", "controller"),
)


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
        self._errors: socket.socket | None = None  # the same socket, to read its error queue

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        if _ERRQUEUE is not None:
            sock = transport.get_extra_info("socket")
            # a second descriptor of the same socket (asyncio's own offers no recvmsg)
            self._errors = socket.socket(sock.family, sock.type, fileno=os.dup(sock.fileno()))

    def connection_lost(self, exc: Exception | None) -> None:
        if self._errors is not None:
            self._errors.close()
            self._errors = None

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self._relay._on_datagram(self._inbound, data)

    def error_received(self, exc: Exception) -> None:
        # Errors on a UDP socket come from what it sent, i.e. from the direction it sends for.
        self._outbound.send_errors += 1
        self._drain_errors()

    def _drain_errors(self) -> None:
        """Read the ICMP errors IP_RECVERR queued. A read of data reports only the latest error,
        and while the queue holds any, epoll reports the socket ready on every turn of the loop:
        left there, the first port unreachable (a daemon not up yet, or killed) turns the relay's
        loop into a busy one, a whole core for as long as the relay runs."""
        if self._errors is None:
            return
        for _ in range(1024):  # a bound, not a guess: the queue is far shorter (net.core.optmem)
            try:
                self._errors.recvmsg(1, 512, _ERRQUEUE)
            except OSError:  # empty (BlockingIOError) or closed
                return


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
