"""The shared virtual clock's schedule and link (ris_core/node/vclock.py), sans-IO: LocalNet.run's
order (the UEs' starts, then first in first out, then the timers in the net's order), the turns of
nodes with nothing to do skipped, and a node's messages held until its turn."""

from __future__ import annotations

import math
from collections import deque

from ris_core.net.endpoint import ReplyReceived, RequestReceived
from ris_core.net.protocol import ClockAsk, ClockGrant, ClockStep, Measure, Readings, Role, StatusRequest
from ris_core.node.vclock import ClockedLink, Schedule, participant

NAN = math.nan


def ask(turn, timer=NAN, stopped=0, sent=()):
    return ClockAsk(turn, timer, stopped, tuple(sent))


def joined(n=5):
    """A schedule of the emulator, the controller and three UEs, every one joined (no timers)."""
    s = Schedule(n, list(range(2, n)))
    grants = []
    for i in range(n):
        grants += s.report(i, ask(0))
    return s, grants


def steps(grants):
    return [(i, g.step, g.now_s, g.expect) for i, g in grants]


def test_the_run_begins_when_every_daemon_joined_with_the_ues_starts_in_instance_order():
    s = Schedule(5, [2, 3, 4])
    for i in range(4):
        assert s.report(i, ask(0)) == []  # UE 2 has not joined yet
    first = s.report(4, ask(0))
    assert steps(first) == [(2, ClockStep.START, 0.0, 0)]
    # UE 0 asks the emulator to start its run: the next UE starts before any message is served
    nxt = s.report(2, ask(first[0][1].turn, sent=[(0, 1)]))
    assert steps(nxt) == [(3, ClockStep.START, 0.0, 0)]


def test_messages_are_served_first_in_first_out_and_idle_turns_are_skipped():
    s, grants = joined()
    for ue in (2, 3, 4):  # each UE's start sends one StartRun to the emulator
        (i, g), = grants
        assert i == ue and g.step is ClockStep.START
        grants = s.report(ue, ask(g.turn, sent=[(0, 1)]))
    assert steps(grants) == [(0, ClockStep.PROCESS, 0.0, 3)]  # the emulator: all three StartRuns
    # it answers UE 4, then UE 2 (first sends in that order): those two, in that order, not UE 3
    grants = s.report(0, ask(grants[0][1].turn, sent=[(4, 1), (2, 1)]))
    assert steps(grants) == [(4, ClockStep.PROCESS, 0.0, 1)]
    grants = s.report(4, ask(grants[0][1].turn, timer=0.02))
    assert steps(grants) == [(2, ClockStep.PROCESS, 0.0, 1)]
    grants = s.report(2, ask(grants[0][1].turn, timer=0.01))
    # nothing left to serve: the clock jumps to the earliest timer, and only UE 2's is due
    assert steps(grants) == [(2, ClockStep.TIMER, 0.01, 1)] and s.now == 0.01


def test_every_node_whose_timer_is_due_fires_in_the_nets_order_before_the_messages_they_send():
    s = Schedule(5, [2, 3, 4])
    for i in range(5):  # the controller joins with a timer at 0.5 s (a watchdog)
        grants = s.report(i, ask(0, timer=0.5 if i == 1 else NAN))
    timers = {2: 0.5, 3: 0.5, 4: 0.7}
    for ue in (2, 3, 4):
        (i, g), = grants
        grants = s.report(ue, ask(g.turn, timer=timers[ue]))
    # due at 0.5: the controller, UE 0 and UE 1, in the net's order (UE 2's 0.7 is not due)
    assert steps(grants) == [(1, ClockStep.TIMER, 0.5, 0)]
    grants = s.report(1, ask(grants[0][1].turn))
    assert steps(grants) == [(2, ClockStep.TIMER, 0.5, 0)]
    grants = s.report(2, ask(grants[0][1].turn, timer=0.6, sent=[(1, 1)]))  # UE 0 sends the controller a bit
    assert steps(grants) == [(3, ClockStep.TIMER, 0.5, 0)]  # the timers first, then the messages
    grants = s.report(3, ask(grants[0][1].turn, timer=0.6))
    assert steps(grants) == [(1, ClockStep.PROCESS, 0.5, 1)]
    grants = s.report(1, ask(grants[0][1].turn))
    assert steps(grants) == [(2, ClockStep.TIMER, 0.6, 0)] and s.now == 0.6


def test_a_report_out_of_turn_is_ignored_and_the_end_and_an_error_reach_everyone():
    s, grants = joined()
    (i, g), = grants
    assert s.report(3, ask(g.turn)) == []  # UE 1 was not granted this turn
    assert s.report(2, ask(g.turn + 1)) == []  # nor is this turn number the one granted
    assert s.active == 2
    grants = s.report(2, ask(g.turn, stopped=2))  # UE 0 was refused (its StartRun): the run stops
    assert {i for i, _ in grants} == {0, 1, 3, 4}
    assert all(g.step is ClockStep.ABORT and g.expect == 2 for _, g in grants)
    late = s.report(3, ask(0))  # a daemon that asks afterwards is told at once
    assert steps(late) == [(3, ClockStep.ABORT, 0.0, 0)]

    s, grants = joined(3)  # one UE: it stops, so the run is over for everyone
    (i, g), = grants
    grants = s.report(2, ask(g.turn, stopped=1))
    assert sorted(i for i, _ in grants) == [0, 1, 2] and all(g.step is ClockStep.END for _, g in grants)


def test_no_timer_and_no_message_is_a_stuck_run_not_a_hang():
    s, grants = joined(3)
    (i, g), = grants
    grants = s.report(2, ask(g.turn))
    assert all(g.step is ClockStep.ABORT and g.expect == 3 for _, g in grants) and len(grants) == 3


def test_a_run_whose_clock_passes_its_horizon_is_stopped_as_stuck_not_left_spinning():
    s = Schedule(3, [2], horizon_s=100.0)
    for i in range(3):
        grants = s.report(i, ask(0))
    (i, g), = grants
    grants = s.report(2, ask(g.turn, timer=50.0))  # a timer before the horizon: it fires
    assert steps(grants) == [(2, ClockStep.TIMER, 50.0, 0)]
    (i, g), = grants
    grants = s.report(2, ask(g.turn, timer=150.0))  # the next one is past it: the run stops
    assert all(g.step is ClockStep.ABORT and g.expect == 3 and g.now_s == 50.0 for _, g in grants)
    assert len(grants) == 3 and s.ended is ClockStep.ABORT


def test_a_lost_ues_count_at_each_node_is_what_its_reports_said_it_sent_there():
    s, grants = joined()
    sends = {2: [(0, 1), (1, 2)], 3: [(1, 1)], 4: []}  # each UE's START: to the emulator, the controller
    for _ in range(3):
        (i, g), = grants
        grants = s.report(i, ask(g.turn, sent=sends[i]))
    assert steps(grants) == [(0, ClockStep.PROCESS, 0.0, 1)]
    s.drop(2)  # found dead while the emulator holds the turn: the LOST turns come after it
    grants = s.report(0, ask(grants[0][1].turn))
    assert [(i, g.step, g.expect, g.peer) for i, g in grants] == [(0, ClockStep.LOST, 1, 2)]
    grants = s.report(0, ask(grants[0][1].turn))
    assert [(i, g.step, g.expect, g.peer) for i, g in grants] == [(1, ClockStep.LOST, 2, 2)]
    grants = s.report(1, ask(grants[0][1].turn))
    assert steps(grants) == [(1, ClockStep.PROCESS, 0.0, 3)]  # then the messages as before: UE 3's too
    assert s.drop(2) == [] and s.active == 1  # dropped once


class _Inner:
    def __init__(self):
        self.events, self.sent, self.cancelled = deque(), [], []
        self._txn = 0

    def cancel_request(self, txn):
        self.cancelled.append(txn)
        return True

    def next_event(self):
        return self.events.popleft() if self.events else None

    def get_timer(self):
        return 1.0  # an endpoint's retransmission timer: not the node's under the clock

    def send_request(self, addr, message, now, **kw):
        self.sent.append((addr, message))
        self._txn += 1
        return self._txn

    def send_reply(self, request, message, now=None):
        self.sent.append((request.addr, message))


def _request(role, instance, message, addr):
    return RequestReceived(role, 7, 1, message, True, addr, 0.0, instance)


def test_the_link_holds_the_runs_messages_until_the_grant_counts_them_and_counts_what_the_node_sends():
    inner = _Inner()
    link = ClockedLink(inner, {("127.0.0.1", 1): 0})
    ue1 = ("127.0.0.1", 5)
    inner.events.extend([
        ReplyReceived(9, Role.EMULATOR, 7, Readings(0, 0, (-60.0,), -60.0, 0.0), 0.0),
        _request(Role.TOOL, 0, StatusRequest(), ("127.0.0.1", 9)),  # a tool's: at once, not counted
        ReplyReceived(3, Role.EMULATOR, 7, ClockGrant(4, ClockStep.PROCESS, 0.25, 2), 0.0),
        _request(Role.UE, 1, Measure(0, 0, 1), ue1),
    ])
    link.pull()
    assert link.get_timer() is None and link.received == 2 and link.outside
    assert type(link.next_event().message) is StatusRequest and link.next_event() is None
    assert [type(e.message) for e in link.clock] == [ClockGrant]
    assert not link.release(3)  # a third message of the run is still on its way
    assert link.release(1) and type(link.next_event().message) is Readings and link.next_event() is None
    assert link.release(2) and type(link.next_event().message) is Measure
    link.send_request(("127.0.0.1", 1), Measure(1, 0, 1), 0.25)  # to the emulator (0)
    link.send_reply(_request(Role.UE, 1, Measure(0, 0, 1), ue1), Readings(0, 0, (-60.0,), -60.0, 0.0), 0.25)
    link.send_request(ue1, Measure(2, 0, 1), 0.25)  # UE 1's address was learned from its request
    link.send_reply(_request(Role.UE, 1, ClockAsk(1, NAN, 0, ()), ue1), ClockGrant(1, ClockStep.END, 0.25, 0), 0.25)
    assert link.take_sent() == ((0, 1), (3, 2)) and link.take_sent() == ()  # the clock's own: not counted
    assert len(inner.sent) == 4 and participant(Role.TOOL, 0) is None and participant(Role.UE, 2) == 4


def _started(s, grants):
    """Every UE's START taken, none sending anything: the grants that follow."""
    for _ in range(3):
        (i, g), = grants
        assert g.step is ClockStep.START
        grants = s.report(i, ask(g.turn, timer=1.0 if i == 4 else NAN))
    return grants


def test_a_dead_ue_is_dropped_and_the_run_goes_on_without_it_and_what_is_sent_to_it_is_owed_to_nobody():
    s, grants = joined()
    s.report(1, ask(0, timer=0.5))  # the controller's watchdog (it joined again: its timer noted)
    grants = _started(s, grants)
    assert steps(grants) == [(1, ClockStep.TIMER, 0.5, 0)]
    # the controller's turn sends UE 2 (instance 0) a reply; UE 2 then dies holding its turn
    grants = s.report(1, ask(grants[0][1].turn, sent=[(2, 1)]))
    assert steps(grants) == [(2, ClockStep.PROCESS, 0.5, 1)]
    grants = s.drop(2)
    # the emulator and the controller are told first, each in a LOST turn naming it, with how many
    # of its messages count there (it sent none)
    assert steps(grants) == [(0, ClockStep.LOST, 0.5, 0)] and grants[0][1].peer == 2
    grants = s.report(0, ask(grants[0][1].turn))
    assert steps(grants) == [(1, ClockStep.LOST, 0.5, 0)] and grants[0][1].peer == 2
    assert s.consumed[1] == 0  # a LOST turn hands no message
    grants = s.report(1, ask(grants[0][1].turn))
    assert steps(grants) == [(4, ClockStep.TIMER, 1.0, 0)]  # the next event, UE 4's timer: virtual time goes on
    grants = s.report(4, ask(grants[0][1].turn, sent=[(2, 1), (0, 1)]))  # a message to the dead UE ...
    assert steps(grants) == [(0, ClockStep.PROCESS, 1.0, 1)] and s.sent_to[2] == 1  # ... counts for nobody
    assert s.report(2, ask(grants[0][1].turn)) == [(2, ClockGrant(grants[0][1].turn, ClockStep.ABORT, 1.0, 2))]
    # a dead UE does not hold the end: the other UEs stopped, the run ends
    s.stopped[3] = s.stopped[4] = True
    grants = s.report(0, ask(grants[0][1].turn))
    assert {g.step for _, g in grants} == {ClockStep.END} and s.ended is ClockStep.END


def test_a_ue_started_again_mid_run_is_refused_and_the_run_goes_on():
    s, grants = joined()
    grants = _started(s, grants)
    assert steps(grants) == [(4, ClockStep.TIMER, 1.0, 0)]
    grants = s.report(4, ask(grants[0][1].turn, timer=2.0, sent=[(3, 2)]))
    assert steps(grants) == [(3, ClockStep.PROCESS, 1.0, 2)]
    grants = s.drop(3)  # UE 3 (instance 1) dies holding its turn: the LOST turns, then UE 4's timer
    for told in (0, 1):
        assert [(i, g.step, g.peer) for i, g in grants] == [(told, ClockStep.LOST, 3)]
        grants = s.report(told, ask(grants[0][1].turn))
    assert steps(grants) == [(4, ClockStep.TIMER, 2.0, 0)] and s.dead == {3}
    # its agent started again joins with turn 0: refused (ABORT naming itself, at turn 0) ...
    assert s.report(3, ask(0)) == [(3, ClockGrant(0, ClockStep.ABORT, 2.0, 3))]
    # ... and the run goes on without it, the turn UE 4's as before
    assert s.active == 4 and s.dead == {3} and s.ended is None
    grants = s.report(4, ask(grants[0][1].turn, timer=3.0))
    assert steps(grants) == [(4, ClockStep.TIMER, 3.0, 0)]
    # a new process before the old one was found dead: refused too, the old one's turn kept
    assert s.report(4, ask(0)) == [(4, ClockGrant(0, ClockStep.ABORT, 3.0, 4))] and s.active == 4


def test_a_lost_ues_last_unreported_message_is_discarded_and_requests_to_it_fail_at_once():
    from ris_core.net.endpoint import RequestFailed
    from ris_core.net.events import FailureReason, PeerLost
    from ris_core.net.protocol import Feedback, Invite, InviteReply

    inner = _Inner()
    ue0, ue1 = ("127.0.0.1", 5), ("127.0.0.1", 6)
    link = ClockedLink(inner, {ue0: 2, ue1: 3})
    invite = link.send_request(ue0, Invite(1), 0.5, peer_role=Role.UE)  # unanswered when UE 0 dies
    answered = link.send_request(ue1, Invite(1), 0.5, peer_role=Role.UE)
    assert link.take_sent() == ((2, 1), (3, 1))
    inner.events.extend([
        _request(Role.UE, 0, Feedback(1, 1, False, True), ue0),  # counted by its report
        ReplyReceived(answered, Role.UE, 7, InviteReply(1), 0.0, instance=1),
        _request(Role.UE, 0, Feedback(1, 2, False, True), ue0),  # sent as it died: no report counted it
    ])
    link.pull()
    assert link.received == 3 and link.received_from == {2: 2, 3: 1}
    link.lose(2, 1)  # LOST: one of UE 0's messages counts here
    assert link.received == 2 and link.discarded == 1 and inner.cancelled == [invite]
    failed, said = link.next_event(), link.next_event()
    assert type(failed) is RequestFailed and failed.txn_id == invite and failed.reason == FailureReason.LOST
    assert said == PeerLost(Role.UE, 0)  # and the node is told, for what it keeps for the UE (its slots)
    assert link.release(2)  # the two counted, in order; the discarded one never handed
    got = [link.next_event() for _ in range(3)]
    assert [type(e.message) for e in got[:2]] == [Feedback, InviteReply] and got[0].message.trial == 1
    assert got[2] is None
    # a request to it later fails at once, and is owed to nobody; a late datagram of its is discarded
    late = link.send_request(ue0, Invite(2), 1.0, peer_role=Role.UE)
    assert link.next_event().txn_id == late and link.take_sent() == () and late in inner.cancelled
    inner.events.append(_request(Role.UE, 0, Feedback(1, 3, False, True), ue0))
    link.pull()
    assert link.received == 2 and link.discarded == 2 and not link.release(3)


def test_a_grant_names_who_sent_what_it_hands_in_the_order_sent():
    s, grants = joined()
    sends = {2: [(1, 1)], 3: [(1, 2)], 4: [(0, 1), (1, 1)]}  # the UEs' starts: to the controller, mostly
    for _ in range(3):
        (i, g), = grants
        grants = s.report(i, ask(g.turn, sent=sends[i]))
    (i, g), = grants
    assert (i, g.step, g.expect, g.order) == (1, ClockStep.PROCESS, 4, ((2, 1), (3, 2), (4, 1)))
    # it answers UE 2 and UE 3; the emulator serves UE 4's StartRun; then UE 2's turn sends the
    # controller one more and UE 3's two: handed in that order, after the four before
    grants = s.report(1, ask(g.turn, sent=[(2, 1), (3, 1)]))
    for sender, sent in ((0, []), (2, [(1, 1)]), (3, [(1, 2)])):
        assert grants[0][0] == sender
        grants = s.report(sender, ask(grants[0][1].turn, sent=sent))
    assert steps(grants) == [(1, ClockStep.PROCESS, 0.0, 7)] and grants[0][1].order == ((2, 1), (3, 2))


def test_the_link_hands_two_senders_messages_in_the_grants_order_not_as_they_arrived():
    inner = _Inner()
    link = ClockedLink(inner, {})
    ue0, ue1 = ("127.0.0.1", 5), ("127.0.0.1", 6)
    inner.events.extend([  # UE 1's reached the host first, though UE 0 sent first
        _request(Role.UE, 1, Measure(7, 0, 1), ue1),
        _request(Role.UE, 0, Measure(1, 0, 1), ue0),
    ])
    link.pull()
    assert not link.release(3, ((2, 1), (3, 2)))  # UE 1's second is still on its way
    assert link.release(2, ((2, 1), (3, 1)))
    got = [link.next_event().message.position_index for _ in range(2)]
    assert got == [1, 7] and link.next_event() is None  # UE 0's first, as sent
