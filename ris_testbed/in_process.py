"""The three daemons' nodes in one process: the closed loop ``simulate`` (and ``bench``) run.

There is no second copy of the loop here: the controller, the UE and the channel emulator are
the daemons' own sans-IO nodes (:class:`~ris_controller.node.ControllerNode`,
:class:`~ue_agent.node.UeNode`, :class:`~channel_emulator.node.EmulatorNode`), joined by a
:class:`~ris_core.node.local.LocalNet` instead of UDP: the same requests, served once by the same
``on_request``, with the emulator's modelled durations on the net's virtual clock. What differs
from the daemons is only what no physics depends on: no codec, no authentication, no loss.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from channel_emulator.core import EmulatorCore
from channel_emulator.lanes import SlotWindows
from channel_emulator.node import EmulatorNode
from ris_controller.core import ControllerCore
from ris_controller.node import ControllerNode
from ris_core.net.protocol import Role
from ris_core.node import loop
from ris_core.node.commands import KeptConfiguration
from ris_core.node.local import LocalNet
from ue_agent.node import Pacing, UeNode

__all__ = ["run_closed_loop", "RUN_ID"]

# Addresses on the in-process net only: they name the nodes, nothing listens there.
_EMULATOR, _CONTROLLER, _UE = ("emulator", 1), ("controller", 2), ("ue", 3)
RUN_ID = 1  # one run per in-process testbed
_NEVER_S = float("inf")  # nothing is ever lost in process: no request gives up


class _PrecomputedPhasors:
    """The emulator core, with each Move's element phasors taken from the scan's precomputed ones
    (``model.element_phasors`` of all positions at once) instead of one position at a time."""

    def __init__(self, core, phasors) -> None:
        self._core, self._phasors = core, phasors

    def move(self, position_index, position_m, now, *, phasors=None):
        return self._core.move(position_index, position_m, now, phasors=self._phasors[position_index])

    def __getattr__(self, name):
        return getattr(self._core, name)


def _once(controller: ControllerCore) -> Callable[[], ControllerCore]:
    """The controller node's ``rebuild`` for an in-process testbed: its one run's fresh core (the
    StartRun takes it), and never a second."""
    fresh = [controller]

    def rebuild() -> ControllerCore:
        if not fresh:  # pragma: no cover - one StartRun per in-process run
            raise RuntimeError("a second run on an in-process testbed")
        return fresh.pop()

    return rebuild


def run_closed_loop(
    controller: ControllerCore,
    ue_core,
    emulator: EmulatorCore,
    phasors: np.ndarray | None,
    *,
    on_trial: Callable[[loop.RecordTrial], None],
    on_position: Callable[[loop.RecordPosition], None],
    on_sample: Callable[[loop.RecordSample], None] | None = None,
) -> float:
    """Run one scan through the three nodes until the UE's scan completes.

    ``controller`` is the run's fresh core (the controller's ``StartRun`` takes it as the run's
    seeded initial configuration), ``ue_core`` a stop-and-go ``UeCore`` or a continuous
    ``MovingUeCore`` (its hold ticks paced by the emulated sounder's clock), ``phasors`` the
    element phasors of every scan position (or None: the emulator computes each). Returns the
    virtual clock at the end: the scan's modelled hardware time (0 with the defaults).
    A node that stops with an error (the emulator refused what the loop asked: a bug) raises it."""
    net = LocalNet()
    em_core = emulator if phasors is None or not len(phasors) else _PrecomputedPhasors(emulator, phasors)
    emulator_node = EmulatorNode(net.link(Role.EMULATOR, _EMULATOR), em_core)
    rebuild = _once(controller)
    ctl_node = ControllerNode(net.link(Role.CONTROLLER, _CONTROLLER), controller, rebuild=rebuild,
                              ue_timeout_s=_NEVER_S, emulator_address=_EMULATOR, peer_timeout_s=_NEVER_S, rto_s=0.0)
    continuous = hasattr(ue_core, "trajectory")
    ue_node = UeNode(net.link(Role.UE, _UE), ue_core, controller_address=_CONTROLLER, peer_timeout_s=_NEVER_S,
                     rto_s=0.0, run_id=RUN_ID, num_states=controller.num_states,
                     pacing=Pacing.SENSOR if continuous else Pacing.STOP_AND_GO,
                     hold_period_s=getattr(ue_core, "hold_period_s", 0.0), emulator_address=_EMULATOR,
                     sensor_emulated=True, positioner_emulated=True)
    for node in (emulator_node, ctl_node, ue_node):
        net.add(node)
    ue_node.start(0.0)

    RecordTrial, RecordPosition, RecordSample = loop.RecordTrial, loop.RecordPosition, loop.RecordSample

    def carry_out(node, cmd) -> None:
        kind = type(cmd)
        if kind is RecordTrial:
            on_trial(cmd)
        elif kind is RecordPosition:
            on_position(cmd)
        elif kind is RecordSample:
            if on_sample is not None:
                on_sample(cmd)
        # log lines, kept configurations and telemetry: nothing to show in process

    def done() -> bool:
        return any(n.stopped is not None for n in (ue_node, ctl_node, emulator_node))

    end = net.run(0.0, done, carry_out)
    for node in (ue_node, ctl_node, emulator_node):
        if node.stopped is not None and node.stopped[1] is not None:
            raise RuntimeError(f"the in-process testbed stopped: {node.stopped[1]}") from node.stopped[1]
    return end


# --- several UEs on one RIS (issue 30) ---------------------------------------------------------------

_UE_BASE_PORT = 100  # UE instance i is ("ue", 100 + i) on the in-process net


def run_multi_ue(
    controller: ControllerCore,
    ue_cores: dict,
    lanes: dict,
    *,
    sharing: str,
    joint_rule: str = "no_ue_worse",
    slot_s: float = 0.1,
    cores: dict | None = None,
    on_sample: Callable[[int, loop.RecordSample], None],
    on_trial: Callable[[int, loop.RecordTrial], None] | None = None,
    on_kept: Callable[[int, KeptConfiguration], None] | None = None,
) -> tuple[float, dict]:
    """Run N moving UEs (``ue_cores``: instance -> ``MovingUeCore``) on one RIS until every UE's
    scan completes. ``lanes``: instance -> that UE's ``EmulatorCore`` (its trajectory, its sounder)
    on the wall clock: the net's virtual clock is then the one clock of every UE and the
    controller, so a UE that holds and one that adapts share one timeline (with the emulated clock
    each core would run its own). ``controller``: the run's core (``joint``; with ``time_shared``,
    ``cores`` has one per UE and ``controller`` is UE 0's). Returns the end time and the
    controller node's sharing counters."""
    net = LocalNet(ordered=True)  # several UEs: events at one instant in a fixed order, the same rows every run
    first = next(iter(lanes))
    windows = None
    if sharing == "time_shared":
        # each UE's sounder measures in its own slots only, after the switch (channel_emulator/lanes.py)
        t = lanes[first].timings
        windows = SlotWindows(sorted(lanes), slot_s, 2.0 * (t.switching_time_s + t.link_latency_s))
    emulator_node = EmulatorNode(net.link(Role.EMULATOR, _EMULATOR), lanes[first], lanes=lanes, windows=windows)
    rebuild = _once(controller)
    ctl_node = ControllerNode(net.link(Role.CONTROLLER, _CONTROLLER), controller, rebuild=rebuild,
                              ue_timeout_s=_NEVER_S, emulator_address=_EMULATOR, peer_timeout_s=_NEVER_S, rto_s=0.0,
                              sharing=sharing, joint_rule=joint_rule, ues=tuple(ue_cores), slot_s=slot_s, cores=cores)
    ue_nodes = {}
    for i, core in ue_cores.items():
        ue_nodes[i] = UeNode(net.link(Role.UE, ("ue", _UE_BASE_PORT + i), instance=i), core,
                             controller_address=_CONTROLLER, peer_timeout_s=_NEVER_S, rto_s=0.0, run_id=RUN_ID,
                             num_states=controller.num_states, pacing=Pacing.SENSOR,
                             hold_period_s=core.hold_period_s, emulator_address=_EMULATOR,
                             sensor_emulated=True, positioner_emulated=True)
    for node in (emulator_node, ctl_node, *ue_nodes.values()):
        net.add(node)
    for node in ue_nodes.values():
        node.start(0.0)
    instance_of = {node: i for i, node in ue_nodes.items()}
    RecordTrial, RecordSample = loop.RecordTrial, loop.RecordSample

    def carry_out(node, cmd) -> None:
        kind = type(cmd)
        if kind is RecordSample:
            on_sample(instance_of[node], cmd)
        elif kind is RecordTrial and on_trial is not None:
            on_trial(instance_of[node], cmd)
        elif kind is KeptConfiguration and on_kept is not None and node in instance_of:
            on_kept(instance_of[node], cmd)

    def done() -> bool:
        return (all(n.stopped is not None for n in ue_nodes.values())
                or ctl_node.stopped is not None or emulator_node.stopped is not None)

    end = net.run(0.0, done, carry_out)
    for node in (*ue_nodes.values(), ctl_node, emulator_node):
        if node.stopped is not None and node.stopped[1] is not None:
            raise RuntimeError(f"the in-process testbed stopped: {node.stopped[1]}") from node.stopped[1]
    counters = dict(getattr(ctl_node.sharing, "counters", {}))
    counters["trials"] = ctl_node.status()["trials"]  # every UE's, as the daemon's status says
    if hasattr(ctl_node.sharing, "served"):
        counters["served"] = list(ctl_node.sharing.served)
        counters["origin_s"] = ctl_node.sharing.origin
    return end, counters
