"""The three daemons' sans-IO cores on a virtual clock, joined by a seeded faulty network.

Each node is an :class:`~ris_core.net.endpoint.EndpointCore` with the logic its daemon puts around
it, written event by event as the daemons' shells are, but with no sockets and no asyncio: the
UE core and its requests, the controller core and its Apply requests to the RIS, the emulated
RIS, sounder and positioner. Every direction of every link has its own
:class:`~ris_testbed.chaos.FaultPolicy` (loss, duplication, reordering, delay and jitter), so a
run is exactly reproducible from its seed, and its duration is virtual time: what the protocol
costs, free of the machine's speed. The reliability tests prove the endpoint's loss bound with it
(docs/reliability.md); ``ris-testbed chaos`` measures the same over real UDP.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Mapping
from dataclasses import dataclass, field

from channel_emulator.daemon import Emulator
from ris_controller.core import build_controller
from ris_core.node import loop
from ris_core.net.endpoint import EndpointCore, ReplyReceived, RequestFailed, RequestReceived
from ris_core.net.protocol import Apply, Feedback, Nack, NackCode, Role
from ris_core.model.scan import scan_positions
from ris_core.model.signal_model import layout_from_config
from ris_core.net.transaction import RetransmissionPolicy
from ris_core.node.translate import bits_per_element, controller_event, controller_reply, ue_event, ue_request
from ris_testbed.chaos import FaultSpec, derive_seed
from ue_agent.core import UeCore

__all__ = ["VirtualRun", "run_virtual_scan"]

_ADDR = {Role.EMULATOR: ("emulator.virtual", 1), Role.CONTROLLER: ("controller.virtual", 2), Role.UE: ("ue.virtual", 3)}


@dataclass
class VirtualRun:
    time_s: float  # virtual time from the first request to the end of the scan
    trials: list[loop.RecordTrial] = field(default_factory=list)
    positions: list[loop.RecordPosition] = field(default_factory=list)
    counters: dict[str, dict[str, int]] = field(default_factory=dict)
    datagrams: int = 0


class _Net:
    """Datagrams in flight, released by the link's fault policy on the virtual clock."""

    def __init__(self, faults: FaultSpec, seed: int) -> None:
        self._policies = {}
        self._faults, self._seed = faults, seed
        self._heap: list = []
        self._order = itertools.count()
        self.sent = 0

    def send(self, src: Role, dst_addr: tuple, data: bytes, now: float) -> None:
        dst = next(r for r, a in _ADDR.items() if a == dst_addr)
        policy = self._policies.get((src, dst))
        if policy is None:
            policy = self._policies[(src, dst)] = self._faults.policy(derive_seed(self._seed, src.name, dst.name))
        self.sent += 1
        for when, copy in policy.decide(now, data):
            heapq.heappush(self._heap, (when, next(self._order), dst, _ADDR[src], copy))

    def next_time(self) -> float | None:
        times = [self._heap[0][0]] if self._heap else []
        times += [t for p in self._policies.values() if (t := p.next_deadline()) is not None]
        return min(times, default=None)

    def due(self, now: float) -> list:
        for (src, dst), policy in self._policies.items():
            for when, copy in policy.handle_timeout(now):
                heapq.heappush(self._heap, (when, next(self._order), dst, _ADDR[src], copy))
        out = []
        while self._heap and self._heap[0][0] <= now:
            out.append(heapq.heappop(self._heap))
        return out


class _Node:
    def __init__(self, role: Role, key: bytes | None, policy: RetransmissionPolicy, peers: Mapping[Role, tuple]) -> None:
        self.core = EndpointCore(role, boot_id=int(role) * 1000 + 1, key=key, require_auth=key is not None,
                                 reply_address=dict(peers), policy=policy, first_txn_id=int(role) << 24)

    def on_event(self, event, now: float) -> None:  # pragma: no cover - overridden
        raise NotImplementedError


class _Emulator(_Node):
    """The channel-emulator daemon's own request handler (``channel_emulator.daemon.Emulator``)
    around its core, answering at once: the scenario's modelled durations are zeroed, so the
    virtual time is the network's."""

    def __init__(self, cfg, *args) -> None:
        super().__init__(Role.EMULATOR, *args)
        quick = {**cfg, "emulator": {**cfg["emulator"], "switching_time_s": 0.0, "measurement_time_s": 0.0,
                                     "positioner_speed_m_s": 0.0}}
        self.emu = Emulator(quick)

    def on_event(self, event, now: float) -> None:
        if type(event) is RequestReceived:
            reply, _ = self.emu.handle(event, now)
            self.core.send_reply(event, reply)


class _Controller(_Node):
    """ris-controller: a UE request is answered once the RIS has shown the next configuration."""

    def __init__(self, cfg, layout, *args) -> None:
        super().__init__(Role.CONTROLLER, *args)
        self.ctl = build_controller(cfg, layout)
        self.num_states = self.ctl.num_states
        self.bits = bits_per_element(self.num_states)
        self._apply_id = 0
        self._work: list = []  # actions still to carry out for the request being served
        self._serving: RequestReceived | None = None
        self._reply = None
        self._waiting_apply: int | None = None

    def start(self, now: float) -> None:
        self._carry_out(self.ctl.start(), None, now)

    def on_event(self, event, now: float) -> None:
        kind = type(event)
        if kind is RequestReceived:
            if self._serving is not None:  # one at a time, as the daemon's lock serialises them
                self.core.decline(event)
                return
            actions = self.ctl.handle(controller_event(event.message, event.boot_id))
            if not actions:  # a duplicate trigger waits for its reply; a stale bit is refused
                if type(event.message) is Feedback:
                    self.core.send_reply(event, Nack(NackCode.STALE, "not the running trial"))
                else:
                    self.core.decline(event)
                return
            self._carry_out(actions, event, now)
        elif kind is ReplyReceived and event.txn_id == self._waiting_apply:
            self._waiting_apply = None
            self._continue(now)
        elif kind is RequestFailed:
            raise RuntimeError(f"the controller's {event.request_type.name} failed: {event.detail}")

    def _carry_out(self, actions, request, now: float) -> None:
        self._work, self._serving, self._reply = list(actions), request, None
        self._continue(now)

    def _continue(self, now: float) -> None:
        while self._work:
            act = self._work.pop(0)
            if type(act) is loop.ShowConfiguration:
                self._apply_id += 1
                self._waiting_apply = self.core.send_request(
                    _ADDR[Role.EMULATOR], Apply(self._apply_id, act.states, self.bits), now,
                    peer_role=Role.EMULATOR, persist=True, timeout_s=60.0)
                return  # resumes when Applied comes
            self._reply = controller_reply(act, self.num_states)
        if self._serving is not None:
            self.core.send_reply(self._serving, self._reply, now)
        self._serving = None


class _Ue(_Node):
    """ue-agent: the scan, one request at a time, each retried as one transaction."""

    def __init__(self, cfg, threshold_dbm: float, run: VirtualRun, *args) -> None:
        super().__init__(Role.UE, *args)
        self.ue = UeCore(scan_positions(cfg), threshold_dbm, cfg["scan"]["repeats"])
        self.run = run
        self._todo: list = []
        self._waiting: int | None = None
        self.done = False

    def start(self, now: float) -> None:
        self._todo = list(self.ue.start())
        self._next(now)

    def on_event(self, event, now: float) -> None:
        if type(event) is ReplyReceived and event.txn_id == self._waiting:
            self._waiting = None
            if type(event.message) is Nack and event.message.code is NackCode.BUSY:
                raise RuntimeError("the emulator was not configured")
            self._todo.extend(self.ue.handle(ue_event(event.message)))
            self._next(now)
        elif type(event) is RequestFailed:
            raise RuntimeError(f"the UE's {event.request_type.name} failed: {event.detail}")

    def _next(self, now: float) -> None:
        while self._todo and self._waiting is None:
            act = self._todo.pop(0)
            kind = type(act)
            if kind is loop.RecordTrial:
                self.run.trials.append(act)
            elif kind is loop.RecordPosition:
                self.run.positions.append(act)
            elif kind is loop.ScanComplete:
                self.done = True
            else:
                to = Role.CONTROLLER if kind in (loop.ReportBit, loop.RequestAdaptation) else Role.EMULATOR
                self._waiting = self.core.send_request(_ADDR[to], ue_request(act), now, peer_role=to,
                                                       persist=True, timeout_s=60.0)


def run_virtual_scan(cfg: dict, threshold_dbm: float, *, faults: FaultSpec = FaultSpec(), seed: int = 1,
                     key: bytes | None = None, policy: RetransmissionPolicy | None = None,
                     max_time_s: float = 3600.0) -> VirtualRun:
    """One stop-and-go scan of ``cfg`` at ``threshold_dbm`` through the virtual network."""
    policy = policy or RetransmissionPolicy(initial_rto_s=cfg["network"]["rto_s"], min_rto_s=cfg["network"]["min_rto_s"],
                                            max_rto_s=cfg["network"]["max_rto_s"], max_tries=cfg["network"]["max_tries"])
    layout = layout_from_config(cfg)
    run = VirtualRun(0.0)
    serve = {Role.EMULATOR: {Role.CONTROLLER: _ADDR[Role.CONTROLLER], Role.UE: _ADDR[Role.UE]},
             Role.CONTROLLER: {Role.UE: _ADDR[Role.UE], Role.EMULATOR: _ADDR[Role.EMULATOR]},
             Role.UE: {Role.CONTROLLER: _ADDR[Role.CONTROLLER], Role.EMULATOR: _ADDR[Role.EMULATOR]}}
    emulator = _Emulator(cfg, key, policy, serve[Role.EMULATOR])
    controller = _Controller(cfg, layout, key, policy, serve[Role.CONTROLLER])
    ue = _Ue(cfg, threshold_dbm, run, key, policy, serve[Role.UE])
    nodes = {Role.EMULATOR: emulator, Role.CONTROLLER: controller, Role.UE: ue}
    net = _Net(faults, seed)

    def flush(node: _Node, now: float) -> None:
        while True:
            while (ev := node.core.next_event()) is not None:
                node.on_event(ev, now)
            out = node.core.datagrams_to_send(now)
            if not out:
                return
            for data, addr in out:
                net.send(node.core.role, addr, data, now)

    now = 0.0
    controller.start(now)
    flush(controller, now)
    # the RIS shows the initial configuration before the UE starts, as the daemons' start-up does
    while controller._serving is not None or controller._waiting_apply is not None:
        now = _step(nodes, net, flush, now)
    start = now
    ue.start(now)
    flush(ue, now)
    while not ue.done:
        now = _step(nodes, net, flush, now)
        if now - start > max_time_s:
            raise RuntimeError(f"the scan did not end within {max_time_s:g} s of virtual time")
    run.time_s = now - start
    run.counters = {role.name: dict(node.core.counters) for role, node in nodes.items()}
    run.datagrams = net.sent
    return run


def _step(nodes, net: _Net, flush, now: float) -> float:
    """Advance the virtual clock to the next delivery or timer and run what is due then."""
    times = [t for t in (net.next_time(), *(n.core.get_timer() for n in nodes.values())) if t is not None]
    if not times:
        raise RuntimeError("nothing in flight and no timer: the virtual testbed is stuck")
    now = max(now, min(times))
    for _, _, dst, src_addr, data in net.due(now):
        nodes[dst].core.receive_datagram(data, src_addr, now)
        flush(nodes[dst], now)
    for node in nodes.values():
        timer = node.core.get_timer()
        if timer is not None and timer <= now:
            node.core.handle_timer(now)
            flush(node, now)
    return now
