"""A stalled server raises its requesters' RTO floor; a lossy link does not (docs/protocol.md §7).

Two endpoint cores on a hand-stepped clock, the daemons' default policy (2 ms floor; 20 ms for
10 s after a needless resend, where the round trip is below 2 ms; 1 ms ack delay). A stall is a
server that reads nothing for a while and then both copies of a request at once, as a daemon
does when the scheduler runs it again on a loaded host: the requester's resend was needless, and
the server's two answers (or its Ack of the copy that found the request in progress) say so. A
lost first copy leaves the server one copy and no such sign."""

from __future__ import annotations

import pytest

from ris_core.net.endpoint import EndpointCore, ReplyReceived, RequestReceived
from ris_core.net.protocol import Hello, Measure, MsgType, Readings, Role
from ris_core.net.transaction import RetransmissionPolicy

UE = ("192.0.2.2", 4002)
EMU = ("192.0.2.3", 4003)
POLICY = RetransmissionPolicy()
ONE_WAY_S = 0.00005


def readings(m: Measure) -> Readings:
    return Readings(m.position_index, m.measurement_index, (-60.0,) * m.n_readings)


class Pair:
    def __init__(self, policy: RetransmissionPolicy = POLICY, one_way_s: float = ONE_WAY_S) -> None:
        self.one_way = one_way_s
        self.ue = EndpointCore(Role.UE, boot_id=100, policy=policy)
        self.emu = EndpointCore(Role.EMULATOR, boot_id=300, reply_address={Role.UE: UE}, policy=policy)
        self.i = 0
        self.ue.send_request(EMU, Hello(), 0.0)
        self.to_emu(self.from_ue(0.0), self.one_way)
        self.to_ue(self.from_emu(self.one_way), 2 * self.one_way)
        self.now = 1.0

    def from_ue(self, now):
        return [d for d, _ in self.ue.datagrams_to_send(now)]

    def from_emu(self, now):
        return [d for d, _ in self.emu.datagrams_to_send(now)]

    def to_emu(self, datagrams, now, answer: bool = True) -> None:
        """Deliver, then answer every new request at once (with ``answer``)."""
        for d in datagrams:
            self.emu.receive_datagram(d, UE, now)
        while (ev := self.emu.next_event()) is not None:
            if isinstance(ev, RequestReceived) and answer:
                self.emu.send_reply(ev, readings(ev.message), now)

    def to_ue(self, datagrams, now) -> list:
        for d in datagrams:
            self.ue.receive_datagram(d, EMU, now)
        out = []
        while (ev := self.ue.next_event()) is not None:
            out.append(ev)
        return out

    def start(self) -> float:
        self.i += 1
        self.now += 1.0
        self.ue.send_request(EMU, Measure(self.i, 0), self.now, peer_role=Role.EMULATOR)
        return self.now

    def quiet(self) -> None:
        """One request answered at once."""
        t = self.start()
        self.to_emu(self.from_ue(t), t + self.one_way)
        [reply] = [e for e in self.to_ue(self.from_emu(t + self.one_way), t + 2 * self.one_way)
                   if isinstance(e, ReplyReceived)]

    def stalled(self, stall_s: float, *, together: bool = False) -> None:
        """The server reads nothing for ``stall_s``, then every copy sent meanwhile. ``together``:
        both copies in one read, so the second finds the first in progress (and is acknowledged);
        else the first is answered before the second is read (which gets the cached reply)."""
        t = self.start()
        copies = self.from_ue(t)
        while (due := self.ue.get_timer()) is not None and due < t + stall_s:
            self.ue.handle_timer(due)
            copies += self.from_ue(due)
        wake = t + stall_s
        if together:
            for d in copies:
                self.emu.receive_datagram(d, UE, wake)
            self.to_emu([], wake)
        else:
            for d in copies:
                self.to_emu([d], wake)
        events = self.to_ue(self.from_emu(wake), wake + self.one_way)
        assert [type(e) for e in events if isinstance(e, ReplyReceived)] == [ReplyReceived]

    @property
    def rto(self) -> float:
        return self.ue.rto_s(EMU, MsgType.MEASURE, self.now)


def test_a_stalled_server_raises_the_floor_for_the_hold_time_then_a_quiet_host_has_its_low_rto():
    p = Pair()
    for _ in range(5):
        p.quiet()
    assert p.rto == POLICY.min_rto_s  # a quiet loopback: 0.1 ms round trips, the 2 ms floor
    p.stalled(0.003)  # longer than the 2 ms RTO: resent, needlessly
    c = p.ue.counters
    assert c["retransmissions"] == 1 and c["spurious_retransmissions"] == 1 and c["late_replies"] == 1
    assert p.rto == POLICY.stall_rto_s
    p.stalled(0.015)  # a stall of this host's size is now waited out
    assert c["retransmissions"] == 1
    start = p.now
    while p.now + 1.0 < start + POLICY.stall_hold_s:  # a request a second, answered at once
        p.quiet()
        assert p.rto == POLICY.stall_rto_s
    for _ in range(20):  # (the 15 ms round trip was a valid sample: RTTVAR forgets it too)
        p.quiet()
    assert p.rto == POLICY.min_rto_s  # no needless resend for the hold time: the quiet host's RTO
    assert c["retransmissions"] == 1 and c["spurious_retransmissions"] == 1


def test_without_a_stall_floor_the_same_stalls_are_resent():
    """The control: with ``stall_rto_s`` 0 the 7 ms stall above is resent too."""
    p = Pair(RetransmissionPolicy(stall_rto_s=0.0))
    for _ in range(5):
        p.quiet()
    p.stalled(0.003)
    p.stalled(0.007)
    assert p.ue.counters["retransmissions"] >= 3 and p.ue.counters["spurious_retransmissions"] == 2


def test_where_the_round_trip_is_milliseconds_its_variance_is_the_rto_not_the_stall_floor():
    """A link whose own round trip is above min_rto_s (here 3 ms) keeps RFC 6298's RTO after a
    needless resend: its jitter is in RTTVAR, and a floor above that RTO would only delay every
    loss recovery (the virtual testbed's lossy link: docs/reliability.md §1)."""
    p = Pair(one_way_s=0.0015)
    for _ in range(20):
        p.quiet()
    before = p.rto
    assert POLICY.min_rto_s < before < POLICY.stall_rto_s
    p.stalled(before + 0.002)
    assert p.ue.counters["spurious_retransmissions"] == 1 and p.rto < POLICY.stall_rto_s


def test_the_ack_of_a_copy_found_in_progress_shows_the_stall_too():
    p = Pair()
    for _ in range(5):
        p.quiet()
    p.stalled(0.003, together=True)
    c = p.ue.counters
    assert p.emu.counters["acks_sent"] == 1 and c["acks_received"] == 1
    assert c["retransmissions"] == 1 and c["spurious_retransmissions"] == 1 and p.rto == POLICY.stall_rto_s


def test_a_lost_request_and_a_duplicated_reply_raise_nothing():
    p = Pair()
    for _ in range(5):
        p.quiet()
    # the first copy lost, the resend answered, its reply duplicated by the network
    t = p.start()
    p.from_ue(t)
    due = p.ue.get_timer()
    p.ue.handle_timer(due)
    p.to_emu(p.from_ue(due), due + ONE_WAY_S)
    [reply] = p.from_emu(due + ONE_WAY_S)
    p.to_ue([reply, reply], due + 2 * ONE_WAY_S)
    # the first copy lost, the resend served slowly: acknowledged after the ack delay
    t = p.start()
    p.from_ue(t)
    due = p.ue.get_timer()
    p.ue.handle_timer(due)
    p.to_emu(p.from_ue(due), due + ONE_WAY_S, answer=False)
    p.emu.handle_timer(p.emu.get_timer())
    p.to_ue(p.from_emu(due + ONE_WAY_S + POLICY.ack_delay_s), due + 2 * ONE_WAY_S + POLICY.ack_delay_s)
    c = p.ue.counters
    assert c["retransmissions"] == 2 and c["acks_received"] == 1 and c["late_replies"] == 1
    assert c["spurious_retransmissions"] == 0 and p.rto == POLICY.min_rto_s


def test_the_stall_policy_is_checked():
    for bad in (dict(stall_rto_s=-0.001), dict(stall_hold_s=-1.0), dict(stall_hold_s=float("nan"))):
        with pytest.raises(ValueError):
            RetransmissionPolicy(**bad)
