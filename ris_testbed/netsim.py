"""The three daemons' sans-IO nodes on a virtual clock, joined by a seeded faulty network.

The nodes are the daemons' own (:class:`~ue_agent.node.UeNode`,
:class:`~ris_controller.node.ControllerNode`, :class:`~channel_emulator.node.EmulatorNode`), each on
its :class:`~ris_core.net.endpoint.EndpointCore`, with no sockets and no asyncio: the datagrams
they would send go through this module's network instead of UDP. Every direction of every link has its own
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

from channel_emulator.core import EmulatorCore
from channel_emulator.node import EmulatorNode
from ris_controller.core import build_controller
from ris_controller.node import ControllerNode
from ris_core.model.scan import scan_positions
from ris_core.model.signal_model import layout_from_config
from ris_core.net.endpoint import EndpointCore
from ris_core.net.protocol import Role
from ris_core.net.transaction import RetransmissionPolicy
from ris_core.node import loop
from ris_testbed.chaos_policy import FaultSpec, derive_seed
from ue_agent.core import UeCore
from ue_agent.node import UeNode

__all__ = ["VirtualRun", "run_virtual_scan"]

_PEER_TIMEOUT_S = 60.0  # a request given up after this much virtual time: the run is broken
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


def _core(role: Role, key: bytes | None, policy: RetransmissionPolicy, peers: Mapping[Role, tuple]) -> EndpointCore:
    return EndpointCore(role, boot_id=int(role) * 1000 + 1, key=key, require_auth=key is not None,
                        reply_address=dict(peers), policy=policy, first_txn_id=int(role) << 24)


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
    # the scenario's modelled durations are zeroed, so the virtual time is the network's
    quick = {**cfg, "emulator": {**cfg["emulator"], "switching_time_s": 0.0, "measurement_time_s": 0.0,
                                 "positioner_speed_m_s": 0.0}}
    emulator = EmulatorNode(_core(Role.EMULATOR, key, policy, serve[Role.EMULATOR]), EmulatorCore.from_config(quick))
    controller = ControllerNode(_core(Role.CONTROLLER, key, policy, serve[Role.CONTROLLER]),
                                build_controller(cfg, layout), rebuild=lambda: build_controller(cfg, layout),
                                ue_timeout_s=cfg["controller"]["ue_timeout_s"], emulator_address=_ADDR[Role.EMULATOR],
                                peer_timeout_s=_PEER_TIMEOUT_S, rto_s=policy.initial_rto_s)
    ue = UeNode(_core(Role.UE, key, policy, serve[Role.UE]),
                UeCore(scan_positions(cfg), threshold_dbm, cfg["scan"]["repeats"]),
                controller_address=_ADDR[Role.CONTROLLER], peer_timeout_s=_PEER_TIMEOUT_S, rto_s=policy.initial_rto_s,
                run_id=1, num_states=controller.core.num_states, emulator_address=_ADDR[Role.EMULATOR],
                sensor_emulated=True, positioner_emulated=True)
    nodes = {Role.EMULATOR: emulator, Role.CONTROLLER: controller, Role.UE: ue}
    net = _Net(faults, seed)

    def flush(node, now: float) -> None:
        for data, addr in node.datagrams_to_send(now):
            net.send(node.role, addr, data, now)
        while (cmd := node.next_command()) is not None:
            kind = type(cmd)
            if kind is loop.RecordTrial:
                run.trials.append(cmd)
            elif kind is loop.RecordPosition:
                run.positions.append(cmd)
        if node.stopped is not None and node.stopped[1] is not None:
            raise RuntimeError(f"the virtual {node.role.name.lower()} stopped: {node.stopped[1]}")

    now = 0.0
    controller.start(now)
    flush(controller, now)
    # the RIS shows the initial configuration before the UE starts, as the daemons' start-up does
    while not controller.started:
        now = _step(nodes, net, flush, now)
    start = now
    ue.start(now)
    flush(ue, now)
    while not ue.done:
        now = _step(nodes, net, flush, now)
        if now - start > max_time_s:
            raise RuntimeError(f"the scan did not end within {max_time_s:g} s of virtual time")
    run.time_s = now - start
    run.counters = {role.name: dict(node.link.counters) for role, node in nodes.items()}
    run.datagrams = net.sent
    return run


def _step(nodes, net: _Net, flush, now: float) -> float:
    """Advance the virtual clock to the next delivery or timer and run what is due then."""
    times = [t for t in (net.next_time(), *(n.get_timer() for n in nodes.values())) if t is not None]
    if not times:
        raise RuntimeError("nothing in flight and no timer: the virtual testbed is stuck")
    now = max(now, min(times))
    for _, _, dst, src_addr, data in net.due(now):
        nodes[dst].receive_datagram(data, src_addr, now)
        flush(nodes[dst], now)
    for node in nodes.values():
        timer = node.get_timer()
        if timer is not None and timer <= now:
            node.handle_timer(now)
            flush(node, now)
    return now
