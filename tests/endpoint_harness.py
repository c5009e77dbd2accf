"""The endpoint tests' harness: cores on a hand-stepped clock wired by :class:`Net`, which moves each
core's ``datagrams_to_send()`` into the addressed core's ``receive_datagram(data, source, now)`` and
keeps a copy of everything moved (what a listener on the link would have recorded)."""


from __future__ import annotations

import itertools
from collections.abc import Callable


from ris_core.net.endpoint import EndpointCore, ReplyReceived, RequestReceived
from ris_core.net.protocol import Hello, Measure, Readings, Role
from ris_core.net.transaction import RetransmissionPolicy
KEY = bytes(range(32))
CTL = ("192.0.2.1", 4001)
UE = ("192.0.2.2", 4002)
EMU = ("192.0.2.3", 4003)
EMU2 = ("192.0.2.4", 4004)
MON = ("192.0.2.5", 4005)
TOOL = ("192.0.2.6", 4006)
SPOOFED = ("203.0.113.66", 666)
POLICY = RetransmissionPolicy(initial_rto_s=0.05, min_rto_s=0.002, max_rto_s=1.0, max_tries=8, backoff_cap=4.0,
                              granularity_s=0.001, ack_delay_s=0.0)  # the RFC 6298 ladder exactly (acks: test_endpoint_ack.py)
DROP_COUNTERS = ("stale_boot", "replayed", "unknown_boot")


def core(role: Role, boot: int, **kw) -> EndpointCore:
    kw.setdefault("policy", POLICY)
    return EndpointCore(role, boot_id=boot, **kw)


def drain(c: EndpointCore) -> list:
    out = []
    while (ev := c.next_event()) is not None:
        out.append(ev)
    return out


def of(kind: type, events: list) -> list:
    return [e for e in events if isinstance(e, kind)]


def sounder(m: Measure) -> Readings:
    return Readings(m.position_index, m.measurement_index, (-60.0,) * m.n_readings)


class Net:
    """Cores at fixed addresses. ``pump(now)`` delivers until nothing moves; a node with a handler
    answers each RequestReceived at once; every other event is kept in ``events[addr]``."""

    def __init__(self, nodes: dict) -> None:
        self.nodes: dict = dict(nodes)
        self.handlers: dict = {}
        self.events: dict = {addr: [] for addr in nodes}
        self.served: dict = {addr: [] for addr in nodes}
        self.log: list[tuple[bytes, tuple, tuple]] = []  # (data, source, destination)
        self.drop: Callable[[bytes, tuple, tuple], bool] | None = None

    def serve(self, addr, answer: Callable | None = sounder) -> list[RequestReceived]:
        """Serve requests at ``addr`` with ``answer(message)`` (None: keep them for the test)."""
        self.handlers[addr] = answer
        self.served[addr] = []
        return self.served[addr]

    def pump(self, now: float) -> None:
        moved = True
        while moved:
            moved = False
            for addr, c in list(self.nodes.items()):
                for ev in drain(c):
                    if isinstance(ev, RequestReceived) and addr in self.handlers:
                        self.served[addr].append(ev)
                        if self.handlers[addr] is not None:
                            c.send_reply(ev, self.handlers[addr](ev.message))
                    else:
                        self.events.setdefault(addr, []).append(ev)
                for data, dst in c.datagrams_to_send(now):
                    moved = True
                    self.log.append((data, addr, dst))
                    if self.drop is not None and self.drop(data, addr, dst):
                        continue
                    if dst in self.nodes:
                        self.nodes[dst].receive_datagram(data, addr, now)

    def run(self, until: float) -> float:
        """Step the clock from timer to timer up to ``until``; returns the last time stepped to."""
        now = 0.0
        while True:
            timers = [(t, c) for c in self.nodes.values() if (t := c.get_timer()) is not None]
            if not timers:
                return now
            now = min(t for t, _ in timers)
            if now > until:
                return now
            for t, c in timers:
                if t <= now:
                    c.handle_timer(now)
            self.pump(now)

    def take(self, addr, kind: type) -> list:
        found = of(kind, self.events[addr])
        self.events[addr] = [e for e in self.events[addr] if not isinstance(e, kind)]
        return found


def sync(net: Net, client_addr, server_addr, now: float = 0.0) -> None:
    """Hello (the one request any boot answers): the client learns the server's boot."""
    net.nodes[client_addr].send_request(server_addr, Hello(), now)
    net.pump(now)
    assert len(net.take(client_addr, ReplyReceived)) == 1


def ladder(c: EndpointCore, first_send_at: float) -> tuple[list[float], list]:
    """A client whose peer never answers: the times of every transmission and its events."""
    sends = [first_send_at] * len(c.datagrams_to_send(first_send_at))
    while (t := c.get_timer()) is not None:
        c.handle_timer(t)
        sends += [t] * len(c.datagrams_to_send(t))
    return sends, drain(c)


def gaps(times: list[float]) -> list[float]:
    return [round(b - a, 9) for a, b in itertools.pairwise(times)]


def ue_and_emulator(**kw) -> tuple[EndpointCore, EndpointCore, Net]:
    ue = core(Role.UE, 100, **kw)
    emu = core(Role.EMULATOR, 300, reply_address={Role.UE: UE}, **kw)
    return ue, emu, Net({UE: ue, EMU: emu})
