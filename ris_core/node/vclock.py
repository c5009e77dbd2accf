"""One virtual time for the daemons of several UEs on the emulated clock (issue 30): ``simulate``'s
schedule, carried over UDP.

``simulate`` runs every node on one :class:`~ris_core.node.local.LocalNet`: a node runs when a
message reached it, in the order the messages were sent (first in, first out), and when none
has anything to do the clock jumps to the earliest timer, whose nodes fire in the net's order.
Over UDP each daemon ran on its own clock (the emulator's lanes each their own emulated time,
the controller's slots its wall clock), so the rows differed. Here the daemons run that same
schedule: conservative synchronisation by token passing.

- :class:`Schedule` (sans-IO, kept by the channel emulator, the owner of emulated time) is
  ``LocalNet.run`` with the nodes in other processes: it knows each node's next timer, whether
  it stopped and how many messages of the run were sent to it; it grants one node at a time a
  *turn* (:class:`~ris_core.net.protocol.ClockGrant`: start, fire its timers, or process its
  messages, at a virtual instant, once ``expect`` messages have reached it).
- :class:`ClockedLink` is a node's endpoint under that clock: the messages of the run that
  arrive are held until the node's turn (exactly as many as the grant expects, so nothing sent
  later is seen earlier, and in the order the grant names their senders: the order they were
  sent, which two cores delivering two senders' datagrams need not keep), it counts what the
  node sends to whom, in order, and it hides the endpoint's timers (on one host nothing is lost;
  a silent daemon is the schedule's watchdog's).
  When the turn is done the daemon says so with a :class:`~ris_core.net.protocol.ClockAsk` (its
  next timer, whether it stopped, what it sent), held by the emulator until its next turn.

Why token passing and not a barrier per instant (every node runs, the clock moves when all are
idle and the message counts balance): a barrier leaves the order of the events at one instant to
the race of the datagrams, and nothing in the nodes makes them indifferent to it (the controller
serves a Trigger and another UE's Feedback of one instant in the order they come). Measured on
deploy/multi-ue.yaml, full paths and cut ones: serving ``LocalNet``'s ready queue last in first
out, or in a seeded random order, changes no UE's rows in either sharing mode (only how the UEs'
rows interleave in simulate's one timeline), so the nodes happen not to be order-sensitive there;
one turn at a time gives ``LocalNet(ordered=True)``'s order by construction, whatever a later node
does, and needs no change to ``simulate``. The price is a round trip per turn (3,016 turns for that
config's full paths under joint: the five daemons, started one after another, took 5.9 s of wall
time and 3.7 s of CPU on the shared 2-core machine, simulate 1.1 s; turns of a node with no
message and no timer due are skipped, as ``LocalNet``'s would do nothing).
"""

from __future__ import annotations

import math
from collections import deque

from ris_core.net.endpoint import ReplyReceived, RequestFailed, RequestReceived
from ris_core.net.events import FailureReason, PeerLost
from ris_core.net.protocol import ClockAsk, ClockGrant, ClockStep, HelloReply, Role

__all__ = ["Schedule", "ClockedLink", "participant", "EMULATOR_INDEX", "CONTROLLER_INDEX", "NO_PEER"]

EMULATOR_INDEX, CONTROLLER_INDEX = 0, 1  # then UE i is 2 + i: LocalNet's order in simulate
NO_PEER = 255  # a ClockGrant's peer when it names none
_MAX_RUNS = 255  # a ClockGrant's order holds at most this many runs (each of one sender)
_CLOCK = (ClockAsk, ClockGrant)
_ROUTED = (ClockAsk, ClockGrant, HelloReply)  # a HelloReply: the emulator alive, to a daemon waiting for its turn


def participant(role: Role, instance: int) -> int | None:
    """A peer's index in the schedule (None: not a node of the run, e.g. a tool or a monitor)."""
    if role is Role.EMULATOR:
        return EMULATOR_INDEX
    if role is Role.CONTROLLER:
        return CONTROLLER_INDEX
    if role is Role.UE:
        return 2 + instance
    return None


class Schedule:
    """``LocalNet.run`` of ``n`` nodes (index 0 the emulator, 1 the controller, 2.. the UEs) in
    other processes: :meth:`report` takes a node's :class:`ClockAsk` and returns the grants to
    send, ``(index, ClockGrant)``, one turn at a time (or every node's at the end)."""

    def __init__(self, n: int, starters: list[int], horizon_s: float = math.inf) -> None:
        self.n = n
        # a run whose clock passes this with UEs still running is stopped as stuck (in one line,
        # as a run with no event and no timer): a turn that never ends, with a timer that keeps the
        # clock going, would otherwise spin a core for ever (seen once: time_shared, a UE killed
        # while the controller adapted in its slot, the clock at 18,000 s)
        self.horizon_s = horizon_s
        self.now = 0.0
        self.turn = 0
        self.timers: list[float | None] = [None] * n
        self.stopped = [False] * n
        self.sent_to = [0] * n  # messages of the run sent to each node, in all
        self.sent_by = [[0] * n for _ in range(n)]  # ... by each sender to each node (for a LOST turn)
        self.consumed = [0] * n  # ... and handed to it by its turns so far
        # ... and who sent those not handed yet, in the order they were sent: runs [sender, count].
        # A grant hands them in that order (LocalNet's per-node first in first out), whatever
        # order the host's loopback delivered them in, two senders' datagrams racing on two cores
        self.pending: list[deque] = [deque() for _ in range(n)]
        self.joined: set[int] = set()
        self.dead: set[int] = set()  # UEs dropped as silent: out of the schedule for the rest of the run
        self.ready: dict[int, None] = {}  # nodes a message reached, first in first out (LocalNet's _Ready)
        # turns to grant before any message or timer: (index, step, peer); each UE's start, as simulate's
        self.steps: deque = deque((i, ClockStep.START, NO_PEER) for i in starters)
        self.active: int | None = None
        self.ended: ClockStep | None = None
        self.turns = 0  # granted, for the counters

    def report(self, index: int, ask: ClockAsk) -> list[tuple[int, ClockGrant]]:
        if self.ended is not None:
            return [(index, ClockGrant(ask.turn, self.ended, self.now, 0))]
        if ask.turn == 0 and self.turns and index >= 2:
            # a UE's agent started again mid-run: refused (ABORT naming itself, at turn 0). Taking
            # it back at the current instant works for the schedule, but the controller's answer to
            # a UE that returns under the shared clock was seen to leave the others' requests
            # unanswered (joint: the joint adaptation aborted, the run stuck), so not yet.
            return [(index, ClockGrant(0, ClockStep.ABORT, self.now, index))]
        if ask.turn == 0:  # joining
            self.joined.add(index)
            self._note(index, ask)
            if self.active is None and len(self.joined) == self.n:
                return self._next()
            return []
        if index in self.dead:  # dropped while it was slow, not dead: it is told (ABORT naming itself)
            return [(index, ClockGrant(ask.turn, ClockStep.ABORT, self.now, index))]
        if index != self.active or ask.turn != self.turn:
            return []  # not the turn granted (a daemon that restarted): its next ask is answered
        self._note(index, ask)
        self.active = None
        if ask.stopped == 2:  # stopped with an error (a refused StartRun): the run cannot go on
            return self.abort(index)
        return self._next()

    def abort(self, silent: int) -> list[tuple[int, ClockGrant]]:
        """A node did not ask in time: every other one is told (``expect``: the silent one)."""
        self.ended = ClockStep.ABORT
        return [(i, ClockGrant(self.turn, ClockStep.ABORT, self.now, silent)) for i in range(self.n) if i != silent]

    def drop(self, index: int) -> list[tuple[int, ClockGrant]]:
        """UE ``index`` is dead (silent for the wall-clock timeout): the run goes on without it, as
        ``simulate``'s with a UE that stopped answering. Its timers are gone and what is sent to it
        is owed to nobody. The emulator and the controller are told first, each in a LOST turn of
        its own: how many of the dead UE's messages count there (one it sent as it died, before
        its report, is discarded, not handed in place of a message the grants count), and that
        their requests to it fail now (under the clock nothing is retransmitted, so nothing else
        would fail them: an Invite to it would hold a joint adaptation for ever), and the
        controller counts it out at once (its slots, its place in a joint adaptation). The grants
        to send (the next turn, if it held this one)."""
        if self.ended is not None or index in self.dead:
            return []
        held = self._forget(index)
        self.steps.extendleft((i, ClockStep.LOST, index) for i in (CONTROLLER_INDEX, EMULATOR_INDEX))
        if not held and self.active is not None:
            return []  # the LOST turns come once the turn under way is reported
        return self._next()

    def _forget(self, index: int) -> bool:
        self.dead.add(index)
        self.timers[index] = None
        self.stopped[index] = True  # for the end of the run, which waits for the UEs alive only
        self.ready.pop(index, None)
        self.pending[index].clear()
        self.steps = deque(s for s in self.steps if s[0] != index)
        if self.active != index:
            return False
        self.active = None
        return True

    def _note(self, index: int, ask: ClockAsk) -> None:
        self.timers[index] = None if math.isnan(ask.timer_s) else ask.timer_s
        self.stopped[index] = bool(ask.stopped)
        for to, count in ask.sent:
            if 0 <= to < self.n and count and to not in self.dead:
                self.sent_to[to] += count
                self.sent_by[index][to] += count
                runs = self.pending[to]
                if runs and runs[-1][0] == index:
                    runs[-1][1] += count
                else:
                    runs.append([index, count])
                self.ready.setdefault(to, None)

    def _done(self) -> bool:
        ues = self.stopped[2:]
        return all(ues) or self.stopped[EMULATOR_INDEX] or self.stopped[CONTROLLER_INDEX]

    def _next(self) -> list[tuple[int, ClockGrant]]:
        while True:
            if self.steps:
                return self._grant(*self.steps.popleft())
            while self.ready:
                index = next(iter(self.ready))
                del self.ready[index]
                if self.sent_to[index] > self.consumed[index]:
                    return self._grant(index, ClockStep.PROCESS)
                # nothing reached it since its last turn: LocalNet's process() would do nothing
            if self._done():
                self.ended = ClockStep.END
                return [(i, ClockGrant(self.turn, ClockStep.END, self.now, self.sent_to[i])) for i in range(self.n)]
            due = [t for t in self.timers if t is not None]
            if not due or min(due) > self.horizon_s:
                self.ended = ClockStep.ABORT  # stuck, as LocalNet's RuntimeError: no event and no timer
                return [(i, ClockGrant(self.turn, ClockStep.ABORT, self.now, self.n)) for i in range(self.n)]
            self.now = max(self.now, min(due))
            # every node whose timer is due fires, in the net's order (each at its turn, then the
            # messages those turns sent are served first in first out)
            self.steps.extend((i, ClockStep.TIMER, NO_PEER) for i, t in enumerate(self.timers)
                              if t is not None and t <= self.now)

    def _grant(self, index: int, step: ClockStep, peer: int = NO_PEER) -> list[tuple[int, ClockGrant]]:
        self.turn += 1
        self.turns += 1
        self.active = index
        if step is ClockStep.LOST:  # no message is handed in it: what the dead one's count is, here
            return [(index, ClockGrant(self.turn, step, self.now, self.sent_by[peer][index], peer))]
        runs, order = self.pending[index], []
        while runs and len(order) < _MAX_RUNS:
            order.append(tuple(runs.popleft()))
        self.consumed[index] += sum(n for _, n in order)
        if runs:  # more senders in turn than a grant names: the rest at its next turn
            self.ready.setdefault(index, None)
        return [(index, ClockGrant(self.turn, step, self.now, self.consumed[index], NO_PEER, tuple(order)))]


class ClockedLink:
    """A node's :class:`~ris_core.net.endpoint.EndpointCore` under the shared virtual clock (see
    the module docstring): what the node calls, as the endpoint's, except that the run's messages
    reach it only at its turns, its sends are counted per peer, and the endpoint's timers are
    not the node's (the virtual clock would fire retransmissions nothing needs on one host)."""

    def __init__(self, inner, addresses: dict | None = None) -> None:
        self._inner = inner
        self.addresses = {tuple(a): i for a, i in (addresses or {}).items()}  # peer address -> index
        self.held: deque = deque()  # events waiting for the node's turn
        self.released: deque = deque()  # what the node's next process() reads
        self.clock: deque = deque()  # ClockAsk requests (at the emulator) and ClockGrant replies
        self.received = 0  # messages of the run pulled from the endpoint, in all
        self.handed = 0  # ... and released to the node
        self.sent: dict[int, int] = {}  # this turn's: peer index -> messages, in first-send order
        self.outside = False  # an event to serve at once (a tool's StatusRequest)
        self.schedule: Schedule | None = None  # at the emulator: the run's, shown in its status
        self.received_from: dict[int, int] = {}  # messages of the run pulled, per sender
        self.lost: dict[int, int] = {}  # UEs that left the run -> how many of their messages count
        self.discarded = 0  # messages of a lost UE beyond its count: sent as it died, never handed
        self._asked: dict[int, tuple[int, object]] = {}  # txn_id -> (UE index, request type), unanswered

    @property
    def counters(self) -> dict:
        """The endpoint's counters; once a UE was lost, the messages of its discarded here; at the
        emulator with the schedule's: its turns, the daemon holding the turn (-1: none) and the UEs
        dropped as dead."""
        s, counters = self.schedule, self._inner.counters
        if self.lost:
            counters = {**counters, "clock_discarded": self.discarded}
        if s is None:
            return counters
        return {**counters, "clock_turns": s.turns, "clock_active": -1 if s.active is None else s.active,
                "clock_dropped": len(s.dead)}

    def __getattr__(self, name):
        return getattr(self._inner, name)

    # --- the endpoint's events, sorted ---------------------------------------------------------

    def pull(self) -> None:
        inner = self._inner
        while (ev := inner.next_event()) is not None:
            kind = type(ev)
            if kind is RequestReceived or kind is ReplyReceived:
                if type(ev.message) in _ROUTED:
                    self.clock.append(ev)
                    continue
                index = participant(ev.peer_role, ev.instance)
                if index is None:  # a tool or a monitor: served at once, outside the run's turns
                    self.released.append(ev)
                    self.outside = True
                    continue
                got = self.received_from.get(index, 0)
                if index in self.lost and got >= self.lost[index]:
                    self.discarded += 1  # a lost UE's last message, which no report of its counted
                    continue
                if kind is RequestReceived:
                    self.addresses.setdefault(tuple(ev.addr), index)
                else:
                    self._asked.pop(ev.txn_id, None)
                self.received += 1
                self.received_from[index] = got + 1
                self.held.append((True, ev, index))
            else:
                self.held.append((False, ev, None))  # a log line's event: with the turn's messages

    def release(self, expect: int, order: tuple = ()) -> bool:
        """Hand the node the run's messages up to ``expect`` in all (and the events among them),
        in ``order``: the grant's runs of (sender, count), the order they were sent in (without
        one, the order they arrived in); False while fewer have arrived."""
        if self.received < expect:
            return False
        held, released = self.held, self.released
        if not order:
            while held and (self.handed < expect or not held[0][0]):
                counted, ev, _ = held.popleft()
                self.handed += counted
                released.append(ev)
            return True
        have: dict[int, int] = {}
        for counted, _, sender in held:
            if counted:
                have[sender] = have.get(sender, 0) + 1
        want: dict[int, int] = {}
        for sender, n in order:
            want[sender] = want.get(sender, 0) + n
        if any(have.get(sender, 0) < n for sender, n in want.items()):
            return False  # one sender's message is still on its way, though another's came first
        for sender, n in order:  # each sender's in its own order, the senders in the grant's
            rest: deque = deque()
            while held:
                entry = held.popleft()
                if n and entry[0] and entry[2] == sender:
                    released.append(entry[1])
                    self.handed += 1
                    n -= 1
                elif not entry[0]:
                    released.append(entry[1])  # a log line's event: handed as it comes
                else:
                    rest.append(entry)
            held.extend(rest)
        return True

    def release_all(self) -> None:
        """The clock stopped: every event goes to the node as it comes."""
        self.pull()
        while self.held:
            counted, ev, _ = self.held.popleft()
            self.handed += counted
            self.released.append(ev)

    def lose(self, index: int, counted: int) -> None:
        """UE ``index`` left the run (a LOST turn): ``counted`` of its messages count here, and what
        it sent beyond them (as it died, before its report) is discarded, held or still to come.
        The node's requests to it fail now, with RequestFailed (``FailureReason.LOST``), as the
        endpoint's would after its retries on the wall clock; so do the ones it sends it later."""
        self.lost[index] = counted
        excess = self.received_from.get(index, 0) - counted
        if excess > 0:
            kept: deque = deque()
            for entry in reversed(self.held):
                if excess and entry[2] == index:
                    excess -= 1
                    self.received -= 1
                    self.received_from[index] -= 1
                    self.discarded += 1
                    continue
                kept.appendleft(entry)
            self.held = kept
        for txn, (i, request_type) in list(self._asked.items()):
            if i == index:
                del self._asked[txn]
                self._inner.cancel_request(txn)
                self.released.append(_lost(txn, request_type, index))
        self.released.append(PeerLost(Role.UE, index - 2))  # the node's own say (a controller's slots)

    def take_sent(self) -> tuple:
        sent, self.sent = tuple(self.sent.items()), {}
        return sent

    # --- what a node calls -----------------------------------------------------------------------

    def next_event(self):
        return self.released.popleft() if self.released else None

    def get_timer(self) -> None:
        return None

    def handle_timer(self, now: float) -> None:
        pass

    def _count(self, index: int | None) -> None:
        if index is not None:
            self.sent[index] = self.sent.get(index, 0) + 1

    def send_request(self, addr, message, now: float, *, peer_role: Role | None = None, **kwargs) -> int:
        index = self.addresses.get(tuple(addr))
        if index is None and peer_role is not None and peer_role is not Role.UE:
            index = participant(peer_role, 0)
        txn = self._inner.send_request(addr, message, now, peer_role=peer_role, **kwargs)
        if index in self.lost:  # it left the run: nothing will answer, and nothing is owed to it
            self._inner.cancel_request(txn)
            self.released.append(_lost(txn, message.MSG_TYPE, index))
            return txn
        if type(message).__name__ != "Hello":  # answered by the endpoint: no event at the peer's node
            self._count(index)
        if index is not None and index >= 2:
            self._asked[txn] = (index, message.MSG_TYPE)
        return txn

    def send_reply(self, request, message, now: float | None = None) -> None:
        if type(message) not in _CLOCK:
            self._count(participant(request.peer_role, request.instance))
        self._inner.send_reply(request, message, now)

    def cancel_request(self, txn_id: int) -> bool:
        self._asked.pop(txn_id, None)
        return self._inner.cancel_request(txn_id)

    def acknowledge(self, request, expected_s, now: float) -> bool:
        return False  # nothing is resent under the clock: nothing needs to be told to wait


def _lost(txn: int, request_type, index: int) -> RequestFailed:
    return RequestFailed(txn, request_type, FailureReason.LOST,
                         f"UE {index - 2} left the run (the shared virtual clock)")
