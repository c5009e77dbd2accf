"""Several UEs on one RIS: how the controller node shares the surface (``controller.sharing``).

The RIS shows one configuration at a time, and each UE still sends nothing but bits. The UEs are
told apart by their instance (the wire header's, ``RequestReceived.instance``).

``joint`` (:class:`JointSharing`): one configuration for all UEs and one core (one kept
configuration, one candidate generator). Any UE below its threshold asks for an adaptation; the
controller then invites every other UE (an ``Invite``, docs/protocol.md §4.7a: the UE joins at its
next hold measurement, which is its reference, and answers once its Trigger is sent, naming it, or
once its scan is over, with 0) and starts trial 1 only when every UE still running has joined. The
invitation is a request of its own, served by the UE node in process and over UDP alike (a
``Hello`` would be answered by the endpoint itself, §4.11). Each trial
collects one bit from every UE: the controller holds each UE's Feedback until the last one is in,
then folds the bits into one by ``controller.joint_rule`` and the core decides on that bit alone:

- ``no_ue_worse`` (the default): keep a flip only if no UE found it worse;
- ``majority``: keep it if more than half of the UEs found it not worse;
- ``weakest_ue``: the weakest UE's bit decides. The controller never sees a power, so "weakest"
  is what the bits say: a UE that reports itself below its threshold (``above_threshold`` clear)
  is weaker than one above it, and among those the one that joined first (the UE that asked, the
  first to fall below) is taken as the one nearest (or furthest beyond) its threshold.

The early stop (``controller.early_stop``) ends an adaptation once every UE is above its
threshold. A UE silent mid-adaptation (its watchdog: nothing heard for ``controller.ue_timeout_s``
after a trial was announced to it, or after it promised to join) is dropped from this adaptation
only: the others go on without its bit (the trial is decided at once if theirs are all in), and
it is invited again once it is heard from (a stale Feedback, a new Trigger). The adaptation ends
only when no UE is left in it. Under the shared virtual clock a UE found dead (a LOST turn,
ris_core/node/vclock.py) is counted out at once and never invited again (``ue_lost``). The
replies (the next ``TrialReady`` or the ``Finished``) go to every UE at once, each under its own
adaptation id.

``time_shared`` (:class:`TimeShared`, ris_controller/time_shared.py) gives each UE a slot.
"""

from __future__ import annotations

from dataclasses import replace

from ris_core.errors import DeviceError
from ris_core.net.protocol import Feedback, Invite, InviteReply, Nack, NackCode, Role, Trigger
from ris_core.node import loop
from ris_core.node.commands import Log
from ris_core.node.translate import controller_reply

from . import core as ctl

__all__ = ["JOINT_RULES", "SHARING_MODES", "JointSharing", "joint_bit"]

SHARING_MODES = ("joint", "time_shared")
JOINT_RULES = ("no_ue_worse", "majority", "weakest_ue")


def joint_bit(rule: str, bits: dict) -> tuple[bool, bool]:
    """``(worse, above_threshold)`` of one trial from every UE's Feedback (``bits``: instance ->
    Feedback, in the order the UEs joined the adaptation)."""
    feedback = list(bits.values())
    above = all(f.above_threshold for f in feedback)
    if rule == "no_ue_worse":
        return any(f.worse for f in feedback), above
    if rule == "majority":
        not_worse = sum(1 for f in feedback if not f.worse)
        return not not_worse * 2 > len(feedback), above
    if rule == "weakest_ue":
        below = [f for f in feedback if not f.above_threshold]
        return (below or feedback)[0].worse, above
    raise ValueError(f"unknown controller.joint_rule {rule!r} (expected one of: {', '.join(JOINT_RULES)})")


class JointSharing:
    """``controller.sharing: joint`` for a :class:`~ris_controller.node.ControllerNode` (see the
    module docstring). Every method that gets ``now`` runs in one of the node's turns and ends it."""

    def __init__(self, node, ues, rule: str) -> None:
        joint_bit(rule, {0: Feedback(1, 1, False, True)})  # an unknown rule fails here, not mid-run
        self.node = node
        self.rule = rule
        self.members = set(ues)  # the UEs still running (a UE whose scan is over leaves)
        self.key = 0  # the joint adaptation's number (the core's adaptation key is (0, key))
        self.ue_keys: dict[int, tuple[int, int]] = {}  # instance -> (boot id, adaptation id) it joined with
        self.held: dict[int, object] = {}  # instance -> its request waiting for the next instruction
        self.bits: dict[int, Feedback] = {}  # this trial's bits so far, in joining order
        self.next_up: list = []  # Triggers that came while an adaptation ran: the next one's first
        self.gathering = False
        self.counters = {"joint_adaptations": 0, "invitations": 0, "left": 0, "dropped": 0, "lost": 0}

    @property
    def core(self) -> ctl.ControllerCore:
        return self.node.core

    def on_request(self, request, now: float) -> None:
        """A UE's Trigger or Feedback: served in a turn of its own, as the node serves one UE's."""
        serve = self._trigger if type(request.message) is Trigger else self._feedback
        self.node._turn(lambda t: serve(request, t), now)

    def run_states(self, instance: int):
        """The configuration a UE joining the run is told the RIS shows (the one kept)."""
        return self.core.kept

    def run_started(self, now: float) -> None:
        pass  # one configuration for all: nothing to schedule

    # --- gathering the UEs ---------------------------------------------------------------------------

    def _trigger(self, request, now: float) -> None:
        i = request.instance
        key = (request.boot_id, request.message.adaptation_id)
        if self.core.phase is ctl.Phase.ADAPTING:
            self.next_up.append(request)  # a UE that gave up on this one (a Nack): it starts the next
            self.node._end_turn(now)
            return
        if self.ue_keys.get(i) == key:  # a duplicate trigger
            self.node._answer(request, None, now)
            return
        self.ue_keys[i] = key
        self.held[i] = request
        self.members.add(i)
        self.node._disarm_watchdog(i)  # it joined: heard, and waiting for trial 1
        if not self.gathering:
            self.gathering = True
            for j in sorted(self.members - set(self.ue_keys)):
                self._invite(j, now)
        self._start_if_gathered(now)

    def _invite(self, j: int, now: float) -> None:
        addr = self.node.ue_addresses.get(j)
        if addr is None:  # never started its run: nothing to wait for
            self.members.discard(j)
            return
        self.counters["invitations"] += 1

        def answered(reply, _failure, t: float) -> None:
            message = None if reply is None else reply.message
            if type(message) is InviteReply and message.joined:
                if j not in self.ue_keys and self.gathering:
                    self.node._arm_watchdog(t, j)  # its Trigger is on its way (UDP may reorder): wait, not forever
                return  # its Trigger is in, or on its way
            # its scan is over (0), it refused or it never answered: it will not join, stop waiting
            if j not in self.ue_keys:
                self.members.discard(j)
                self.counters["left"] += 1
                self.node._turn(self._start_if_gathered, t)

        self.node.request(addr, Invite(self.key + 1), now, answered, peer_role=Role.UE)

    def _start_if_gathered(self, now: float) -> None:
        if not self.gathering or not self.members <= set(self.ue_keys):
            self.node._end_turn(now)
            return
        self.gathering = False
        self.key += 1
        self.counters["joint_adaptations"] += 1
        self._decide(self.core.handle(loop.AdaptationRequested((0, self.key))), now)

    # --- the trials ------------------------------------------------------------------------------------

    def _feedback(self, request, now: float) -> None:
        i, msg = request.instance, request.message
        core = self.core
        if (core.phase is not ctl.Phase.ADAPTING or self.ue_keys.get(i) != (request.boot_id, msg.adaptation_id)
                or msg.trial != core.trial or i in self.bits):
            self.members.add(i)  # heard again (e.g. after it was dropped as silent): invited next time
            core.counters.stale_feedback += 1
            self.node.counters["rejected"] += 1
            self.node._answer(request, Nack(NackCode.STALE, "feedback for a trial that is not running"), now)
            return
        self.bits[i] = msg
        self.held[i] = request
        self.node._disarm_watchdog(i)  # its bit is in: it waits, silent, for the others'
        if len(self.bits) < len(self.ue_keys):
            self.node._end_turn(now)  # the others' bits are still to come
            return
        self._fold_and_decide(now)

    def _fold_and_decide(self, now: float) -> None:
        """Every UE still in the adaptation has sent this trial's bit: fold them into one by the
        rule, and carry out what the core decides on it."""
        core = self.core
        worse, above = joint_bit(self.rule, {j: self.bits[j] for j in self.ue_keys})
        self.bits = {}
        self._decide(core.handle(loop.BitReceived((0, self.key), core.trial, worse, above)), now)

    def _decide(self, actions, now: float) -> None:
        """Carry the core's actions out (the RIS first), then answer every UE held."""
        node = self.node
        todo = iter(actions)
        last = None

        def step(_result, error, t: float) -> None:
            nonlocal last
            if error is not None:
                self._failed(error, t)
                return
            for act in todo:
                if type(act) is loop.ShowConfiguration:
                    node._show(act.states, t, step)
                    return
                last = act
            self._answer_all(last, t)

        step(None, None, now)

    def _answer_all(self, action, now: float) -> None:
        node = self.node
        held, self.held = self.held, {}
        for i, request in held.items():
            boot, aid = self.ue_keys[i]
            node.link.send_reply(request, controller_reply(replace(action, adaptation=(boot, aid)),
                                                           self.core.num_states), now)
            if type(action) is loop.AnnounceTrial:
                node._arm_watchdog(now, i)  # its bit for this trial is due
        if type(action) is loop.EndAdaptation:
            node._disarm_watchdog()
            self._ended(now)
        node._end_turn(now)

    # --- a silent UE -----------------------------------------------------------------------------------

    def ue_silent(self, i: int, now: float) -> None:
        """UE ``i``'s watchdog expired: drop it from this adaptation (or from the gathering) only."""
        self.node._turn(lambda t: self._drop(i, t), now)

    def ue_lost(self, i: int, now: float) -> None:
        """UE ``i`` left the run (the shared virtual clock found it dead): counted out now, of this
        adaptation or of the gathering, and not invited again."""
        self.node._turn(lambda t: self._drop(i, t, lost=True), now)

    def _drop(self, i: int, now: float, *, lost: bool = False) -> None:
        node, core = self.node, self.core
        if i in node._watch and not lost:  # heard again meanwhile (its watchdog re-armed)
            node._end_turn(now)
            return
        awaited = self.gathering and i in self.members and i not in self.ue_keys
        if lost:
            self.counters["lost"] += 1
            self.members.discard(i)  # gone: not invited again
        if awaited:
            # promised to join and never did (or is gone): stop waiting for it
            self.members.discard(i)
            self.counters["left"] += 1
            self._start_if_gathered(now)
            return
        if core.phase is not ctl.Phase.ADAPTING or i not in self.ue_keys:
            node._end_turn(now)
            return
        self.counters["dropped"] += 1
        if lost:
            node.emit(Log("warning", "ue_lost_dropped_from_adaptation", {
                "instance": i, "trial": core.trial, "left": len(self.ue_keys) - 1}))
        else:
            node.counters["ue_timeouts"] += 1
            node.emit(Log("warning", "ue_silent_dropped_from_adaptation", {
                "instance": i, "after_s": node.ue_timeout_s, "trial": core.trial, "left": len(self.ue_keys) - 1}))
        del self.ue_keys[i]
        self.held.pop(i, None)
        self.bits.pop(i, None)
        self.members.discard(i)  # invited again once it is heard from
        if not self.ue_keys:  # no UE left in it: end it, the kept configuration shown again
            self.bits, self.held = {}, {}
            node._abort(now, self._ended_empty)
            return
        if self.bits and len(self.bits) == len(self.ue_keys):  # the others' bits are all in: decide
            self._fold_and_decide(now)
            return
        node._end_turn(now)

    def _ended_empty(self, now: float) -> None:
        self._ended(now)
        self.node._end_turn(now)

    def _ended(self, now: float) -> None:
        """An adaptation is over: save what it keeps, and the Triggers that came meanwhile start
        the next one, each in a turn of its own."""
        self.ue_keys = {}
        self.node.save_kept()
        queued, self.next_up = self.next_up, []
        for request in queued:
            self.node._turn(lambda t, r=request: self._trigger(r, t), now)

    def _failed(self, error: BaseException, now: float) -> None:
        node = self.node
        if not isinstance(error, DeviceError):
            error = DeviceError(f"{type(error).__name__}: {error}")
        node._device_error(error)
        node.emit(Log("error", "joint_adaptation_failed", {"error": str(error)[:200]}))
        held, self.held = self.held, {}
        self.ue_keys, self.bits, self.gathering = {}, {}, False
        if self.core.phase is ctl.Phase.ADAPTING:
            self.core.handle(loop.Abort())
        for request in held.values():
            node.link.send_reply(request, Nack(NackCode.DEVICE_ERROR, str(error)[:200]), now)
        node._end_turn(now)
