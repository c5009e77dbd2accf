"""Nodes joined in one process: the link ``simulate`` gives them, and the clock that drives them.

:class:`LocalLink` has the part of :class:`~ris_core.net.endpoint.EndpointCore`'s interface a
node uses (``send_request``, ``send_reply``, ``decline``, ``send_notification``, ``next_event``,
the timers, the counters), and carries the same events (``RequestReceived``, ``ReplyReceived``)
between the nodes of one :class:`LocalNet`, as message objects: no codec, no tag, no loss, no
retransmission, zero latency. A request is still served once, by the receiving node's
``on_request``, exactly as the daemon serves the decoded datagram: the nodes cannot tell the two
links apart, so ``simulate`` runs the daemons' logic by construction.

:meth:`LocalNet.run` is the virtual clock: it runs every node until none has an event, then jumps
to the earliest timer (a reply due when modelled hardware is done) and runs it, and so on until
``done()``. Commands the nodes emit (records, log lines) go to ``on_command``.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

from ris_core.net.endpoint import COUNTER_NAMES, ReplyReceived, RequestReceived
from ris_core.net.protocol import Message, Role

__all__ = ["LocalLink", "LocalNet"]


class LocalLink:
    def __init__(self, net: "LocalNet", role: Role, addr, boot_id: int, instance: int = 0) -> None:
        self.net, self.role, self.addr, self.boot_id = net, Role(role), tuple(addr), boot_id
        # this node's instance (several UEs are one role, told apart by it, as on the wire)
        self.instance = instance
        self.counters = dict.fromkeys(COUNTER_NAMES, 0)
        self.peer_boot_ids: dict[Role, int] = {}
        self.last_heard: dict[Role, float] = {}  # instance 0 of each role, as EndpointCore's
        self.heard: dict[tuple[Role, int], float] = {}  # every (role, instance)
        self.events: deque = deque()
        self._txn = 0
        self.closed = False

    # --- what a node calls ----------------------------------------------------------------------

    def next_event(self):
        return self.events.popleft() if self.events else None

    def get_timer(self) -> None:
        return None  # nothing is ever retransmitted

    def handle_timer(self, now: float) -> None:
        pass

    def datagrams_to_send(self, now: float | None = None) -> list:
        return []

    def receive_datagram(self, data: bytes, addr, now: float) -> None:  # pragma: no cover - no sockets here
        raise TypeError("a LocalLink carries objects, not datagrams")

    def send_request(self, addr, message: Message, now: float, *, peer_role: Role | None = None,
                     persist: bool = False, timeout_s: float | None = None, max_tries: int | None = None) -> int:
        self._txn += 1
        peer = self.net.links[tuple(addr)]
        if not self.instance:
            peer.last_heard[self.role] = now
            peer.peer_boot_ids.setdefault(self.role, self.boot_id)
        peer.heard[(self.role, self.instance)] = now
        peer.events.append(RequestReceived(self.role, self.boot_id, self._txn, message, True, self.addr, now,
                                           self.instance))
        self.net.ready.add(peer)
        return self._txn

    def cancel_request(self, txn_id: int) -> bool:
        return False

    def send_reply(self, request: RequestReceived, message: Message, now: float | None = None) -> None:
        peer = self.net.links[request.addr]
        heard = request.received_at if now is None else now
        if not self.instance:
            peer.last_heard[self.role] = heard
        peer.heard[(self.role, self.instance)] = heard
        peer.events.append(ReplyReceived(request.txn_id, self.role, self.boot_id, message, 0.0, 0.0, self.instance))
        self.net.ready.add(peer)

    def decline(self, request: RequestReceived) -> None:
        pass

    def acknowledge(self, request: RequestReceived, expected_s: float | None, now: float) -> bool:
        return False  # nothing is resent in process, so nothing needs to be told to wait

    def send_notification(self, addr, message: Message) -> None:
        pass  # no monitor in process


class _Ready:
    """The links with events, served first in first out (``LocalNet(ordered=True)``): a set's
    order follows the objects' addresses, which differ from run to run, and with several UEs the
    order of events at one instant is the order of the rows. With one UE at most one message is
    in flight, so the order cannot matter and the cheaper set stays."""

    __slots__ = ("_d",)

    def __init__(self) -> None:
        self._d: dict = {}

    def add(self, link) -> None:
        self._d[link] = None

    def update(self, links) -> None:
        self._d.update(dict.fromkeys(links))

    def pop(self):
        d = self._d
        link = next(iter(d))
        del d[link]
        return link

    def __bool__(self) -> bool:
        return bool(self._d)


class LocalNet:
    """The nodes of one in-process run (see the module docstring)."""

    def __init__(self, *, ordered: bool = False) -> None:
        self.links: dict[tuple, LocalLink] = {}
        self.nodes: dict[LocalLink, object] = {}
        self.ready: set[LocalLink] | _Ready = _Ready() if ordered else set()

    def link(self, role: Role, addr, boot_id: int = 1, instance: int = 0) -> LocalLink:
        link = self.links[tuple(addr)] = LocalLink(self, role, addr, boot_id, instance)
        return link

    def add(self, node) -> None:
        self.nodes[node.link] = node

    def run(self, now: float, done: Callable[[], bool], on_command: Callable[[object, object], None]) -> float:
        """Drive every node until ``done()``; returns the virtual clock then."""
        nodes = self.nodes
        ready = self.ready
        while True:
            self._drain(now, on_command)
            if done():
                return now
            when = min((t for n in nodes.values() if (t := n.get_timer()) is not None), default=None)
            if when is None:
                raise RuntimeError("the in-process testbed is stuck: no event and no timer")
            now = max(now, when)
            for node in list(nodes.values()):
                t = node.get_timer()
                if t is not None and t <= now:
                    node.handle_timer(now)
            ready.update(nodes)

    def _drain(self, now: float, on_command) -> None:
        nodes, ready = self.nodes, self.ready
        while ready:
            node = nodes[ready.pop()]
            node.process(now)
            while (cmd := node.next_command()) is not None:
                on_command(node, cmd)
