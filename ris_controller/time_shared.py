"""``controller.sharing: time_shared``: a slot of ``controller.slot_s`` per UE, in turn.

Each UE has a core of its own (its kept configuration, its candidate generator, its seeded
start; UE 0's is the one-UE controller's). The frame starts when the run's first configuration
shows (UE 0's kept one) and gives each UE, in the order of their instances, one slot. At a slot's
start the controller makes that UE's core the node's core and shows what that core last asked
for (its kept configuration, or the candidate of a trial it has not answered yet): the switch,
charged on the clock as the RIS's switching time. In a UE's slot only that UE's adaptation runs,
through the node's one-UE logic (ris_controller/node.py ``_adapt``); a Trigger or Feedback of a
UE outside its slot waits for its slot. A trial announced near the end of a slot is measured in
the UE's next slot: its sounder measures only in its own slots (channel_emulator/lanes.py), when
the RIS shows that UE's candidate again.

A UE silent mid-adaptation (its watchdog, ``controller.ue_timeout_s``: longer than a frame, as a
UE waits up to a frame for its next slot) ends its own adaptation only and has its slots
released: at its slot's start nothing switches (the RIS keeps what it shows, no switching time is
charged for a UE that is not there) until it is heard again; then its slots are its own again,
from the next request it sends (a stale Feedback, answered ``Nack(STALE)``, ends its adaptation
on its side, and it resumes).

On the wall clock a holding UE says nothing to the controller, so at its slot's start one quiet
for ``controller.ue_timeout_s`` is asked a Hello (``_probe``); unanswered, its slots are released
as a silent adapting UE's are. Under the shared virtual clock the controller is told when a UE
dies (a LOST turn, ris_core/node/vclock.py): its slots are released at once, adapting or holding
(``ue_lost``), and never given back (a request of it that was on its way is declined).

Counters: slots begun, switches (slots whose configuration differed from the one shown) and the
time they took (``switching_s``: from the switch's Apply to the RIS's answer); ``released``
(UEs timed out, unanswered or lost), ``released_slots`` (slots not switched to), ``returned``,
``lost`` (told by the shared clock) and ``probes`` (Hellos to quiet UEs; ``probes_of`` per UE).
"""

from __future__ import annotations

from collections import deque

import numpy as np

from ris_core.net.protocol import Hello, Role
from ris_core.node import loop
from ris_core.node.commands import Log

from . import core as ctl

__all__ = ["TimeShared"]

_SLOT = "time-shared slot"
_SERVED_KEPT = 10_000


class TimeShared:
    def __init__(self, node, ues, cores: dict, slot_s: float) -> None:
        if slot_s <= 0:
            raise ValueError("controller.slot_s must be > 0")
        self.node = node
        self.order = sorted(ues)
        missing = [i for i in self.order if i not in cores]
        if missing:
            raise ValueError(f"time_shared needs a core per UE (none for {missing})")
        self.cores = cores
        self.slot_s = float(slot_s)
        self.current = self.order[0]
        self.origin: float | None = None
        self.slot = 0  # slots begun since the origin
        self.waiting: dict[int, deque] = {i: deque() for i in self.order}
        self.released: set[int] = set()  # UEs timed out mid-adaptation: their slots are not switched to
        self.probing: set[int] = set()  # holding UEs asked a Hello, not answered yet
        self.counters = {"slots": 0, "switches": 0, "switching_s": 0.0, "deferred": 0, "released": 0,
                         "released_slots": 0, "returned": 0, "lost": 0, "probes": 0,
                         "slots_of": {str(i): 0 for i in self.order}, "served_of": {str(i): 0 for i in self.order},
                         "probes_of": {str(i): 0 for i in self.order}}
        # when the last UE requests were served, (instance, now): the slot accounting a test reads;
        # bounded, since a daemon serves two requests a trial for as long as it runs
        self.served: deque[tuple[int, float]] = deque(maxlen=_SERVED_KEPT)

    def run_states(self, instance: int):
        return self.cores[instance].kept

    def run_started(self, now: float) -> None:
        """The run's first configuration (UE 0's) shows: the frame starts."""
        if self.origin is not None:
            return
        self.origin = now
        self.counters["slots"] = 1
        self.counters["slots_of"][str(self.current)] += 1
        self.node.set_timer(_SLOT, now + self.slot_s, self._boundary)

    def on_request(self, request, now: float) -> None:
        i = request.instance
        if i not in self.waiting:
            self.node.link.decline(request)
            return
        if i in self.released:  # back: its slots are its own again
            self.released.discard(i)
            self.counters["returned"] += 1
            if i == self.current:  # in its own slot, which was not switched to: switch now
                self.node._turn(lambda t: self._switch(i, t), now)
        if i == self.current:
            self._serve(request, now)
        else:
            self.counters["deferred"] += 1
            self.waiting[i].append(request)

    def _serve(self, request, now: float) -> None:
        node = self.node

        def begin(t: float) -> None:
            self.served.append((request.instance, t))
            self.counters["served_of"][str(request.instance)] += 1
            node._adapt(request, t)

        node._turn(begin, now)

    def _boundary(self, now: float) -> None:
        """A slot begins: the next UE's (anchored to the origin, so slots never drift)."""
        self.slot += 1
        j = self.order[self.slot % len(self.order)]
        self.counters["slots"] += 1
        self.counters["slots_of"][str(j)] += 1
        self.node.set_timer(_SLOT, self.origin + (self.slot + 1) * self.slot_s, self._boundary)
        self.current = j
        if j in self.released:
            self.counters["released_slots"] += 1  # nobody to switch to: the RIS keeps what it shows
            return
        self._probe(j, now)
        self.node._turn(lambda t: self._switch(j, t), now)
        queued, self.waiting[j] = self.waiting[j], deque()
        for request in queued:
            self._serve(request, now)

    def ue_silent(self, i: int, now: float) -> None:
        """UE ``i``'s watchdog expired: end its adaptation (its own core's) and release its slots."""
        self.node._turn(lambda t: self._release(i, t), now)

    def _probe(self, j: int, now: float) -> None:
        """At the start of UE ``j``'s slot, on the wall clock: a holding UE says nothing to the
        controller (it measures with the sounder), so one not heard for ``controller.ue_timeout_s``
        is asked a Hello, which its endpoint answers even mid-measurement. No answer after the
        endpoint's retries: it is gone, and its slots are released as a silent adapting UE's are
        (given back by its next request). An adapting UE is its watchdog's. Only the daemons on
        the wall clock probe (``node.probe_quiet_ues``): under the shared clock the emulator tells
        of a dead UE (a LOST turn), and in process nothing is lost."""
        node = self.node
        if (not node.probe_quiet_ues or j in self.probing or self.cores[j].phase is ctl.Phase.ADAPTING
                or j not in node.ue_addresses):
            return
        heard = node.link.heard.get((Role.UE, j))
        if heard is not None and now - heard < node.ue_timeout_s:
            return
        self.probing.add(j)
        self.counters["probes"] += 1
        self.counters["probes_of"][str(j)] += 1

        def answered(_reply, failure, t: float) -> None:
            self.probing.discard(j)
            if failure is not None:
                node._turn(lambda t2: self._release(j, t2, unanswered=True), t)

        node.request(node.ue_addresses[j], Hello(), now, answered, peer_role=Role.UE)

    def ue_lost(self, i: int, now: float) -> None:
        """UE ``i`` left the run (the shared virtual clock found it dead): its slots are released
        now, adapting or not, and its adaptation, if one runs, ends."""
        self.node._turn(lambda t: self._release(i, t, lost=True), now)

    def _release(self, i: int, now: float, *, lost: bool = False, unanswered: bool = False) -> None:
        node = self.node
        core = self.cores.get(i)
        if lost:
            self.counters["lost"] += 1
        elif unanswered:
            if core is None or core.phase is ctl.Phase.ADAPTING:  # it spoke meanwhile: its watchdog's now
                node._end_turn(now)
                return
        elif i in node._watch or core is None or core.phase is not ctl.Phase.ADAPTING:
            node._end_turn(now)  # heard again meanwhile, or nothing of it to end
            return
        if core is None or i in self.released:
            node._end_turn(now)  # released already (its watchdog ran out first)
            return
        self.counters["released"] += 1
        self.released.add(i)
        if lost:
            node.emit(Log("warning", "ue_lost_slots_released", {"instance": i, "trial": core.trial}))
        elif unanswered:
            node.counters["ue_timeouts"] += 1
            node.emit(Log("warning", "ue_unanswered_slots_released", {"instance": i, "quiet_s": node.ue_timeout_s}))
        else:
            node.counters["ue_timeouts"] += 1
            node.emit(Log("warning", "ue_silent_slots_released", {"instance": i, "after_s": node.ue_timeout_s,
                                                                   "trial": core.trial}))
        if core.phase is not ctl.Phase.ADAPTING:  # holding: nothing to end, its slots are not switched to
            node._end_turn(now)
        elif node.core is core:  # in its slot: show its kept configuration again, as one UE's controller
            node._abort(now, node._end_turn)
        else:  # its next slot would show what it keeps: nothing to show now
            core.handle(loop.Abort())
            node._end_turn(now)

    def _switch(self, j: int, now: float) -> None:
        node = self.node
        core = self.cores[j]
        node.core = core
        shown = node.shown
        if shown is not None and np.array_equal(shown, core.applied):
            node._end_turn(now)
            return
        self.counters["switches"] += 1

        def done(_r, error, t: float) -> None:
            self.counters["switching_s"] += t - now
            if error is not None:
                node._device_error(error)
            node._end_turn(t)

        node._show(core.applied, now, done)
