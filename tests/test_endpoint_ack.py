"""Acknowledgement of work in progress (docs/protocol.md §7) on a virtual clock.

A small discrete-event link: each datagram arrives ``LATENCY_S`` after it was sent (unless the test
drops it); the server answers each request ``service_s`` after it arrived. The requester's policy is
the daemons' default (2 ms RTO floor, 1 ms ack delay), so a 50 ms service outlasts its RTO many
times over: without Acks it is resent (the control test shows it), with them it must not be.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Callable

import pytest

from ris_core.net.endpoint import (
    DatagramDropped, EndpointCore, ReplyReceived, RequestAcknowledged, RequestFailed, RequestReceived,
)
from ris_core.net.protocol import MAX_SERVICE_S, Ack, Hello, Measure, MsgType, Readings, Role, decode, encode
from ris_core.net.transaction import RetransmissionPolicy

UE = ("192.0.2.2", 4002)
EMU = ("192.0.2.3", 4003)
SPOOFED = ("203.0.113.66", 666)
LATENCY_S = 0.001  # one way
SERVICE_S = 0.050
KEY = bytes(range(32))
POLICY = RetransmissionPolicy(initial_rto_s=0.05, min_rto_s=0.002, max_rto_s=1.0, max_tries=8)


def readings(m: Measure) -> Readings:
    return Readings(m.position_index, m.measurement_index, (-60.0,) * m.n_readings)


class Link:
    """Two cores and a clock. ``drop(data, src, dst)`` True loses a datagram."""

    def __init__(self, server_policy: RetransmissionPolicy = POLICY, service_s: float = SERVICE_S,
                 answer: bool = True) -> None:
        self.ue = EndpointCore(Role.UE, boot_id=100, reply_address={Role.EMULATOR: EMU}, policy=POLICY)
        self.emu = EndpointCore(Role.EMULATOR, boot_id=300, reply_address={Role.UE: UE}, policy=server_policy)
        self.nodes = {UE: self.ue, EMU: self.emu}
        self.service_s, self.answer = service_s, answer
        self.now = 0.0
        self.drop: Callable[[bytes, tuple, tuple], bool] = lambda data, src, dst: False
        self.sent: list[tuple[float, tuple, MsgType]] = []  # (when, source, type) of every datagram
        self.ue_events: list = []
        self.served: list[RequestReceived] = []
        self._queue: list = []
        self._order = itertools.count()

    def at(self, when: float, action: Callable[[], None]) -> None:
        heapq.heappush(self._queue, (when, next(self._order), action))

    def _flush(self) -> None:
        for addr, core in self.nodes.items():
            while (ev := core.next_event()) is not None:
                if core is self.emu and isinstance(ev, RequestReceived):
                    self.served.append(ev)
                    if self.answer:
                        self.at(ev.received_at + self.service_s,
                                lambda ev=ev: self.emu.send_reply(ev, readings(ev.message), self.now))
                elif core is self.ue:
                    self.ue_events.append(ev)
            for data, dst in core.datagrams_to_send(self.now):
                self.sent.append((self.now, addr, decode(data).msg_type))
                if not self.drop(data, addr, dst):
                    self.at(self.now + LATENCY_S,
                            lambda d=data, s=addr, t=dst: self.nodes[t].receive_datagram(d, s, self.now))

    def run(self, until: float) -> None:
        """Advance the clock from event to event (datagrams, services, core timers) up to ``until``."""
        self._flush()
        while True:
            due = [t for c in self.nodes.values() if (t := c.get_timer()) is not None]
            nxt = min(due + ([self._queue[0][0]] if self._queue else []), default=None)
            if nxt is None or nxt > until:
                self.now = until
                return
            self.now = nxt
            while self._queue and self._queue[0][0] <= self.now:
                heapq.heappop(self._queue)[2]()
            for c in self.nodes.values():
                t = c.get_timer()
                if t is not None and t <= self.now:
                    c.handle_timer(self.now)
            self._flush()

    def measure(self, i: int) -> tuple[int, float]:
        """One Measure from the UE, run to its end: (txn_id, when its reply arrived)."""
        start = self.now
        txn = self.ue.send_request(EMU, Measure(i, 0), start, peer_role=Role.EMULATOR)
        self.run(start + 5.0)
        [reply] = [e for e in self.ue_events if isinstance(e, ReplyReceived) and e.txn_id == txn]
        return txn, start + reply.rtt_s

    def sends(self, src, kind: MsgType) -> list[float]:
        return [t for t, s, k in self.sent if s == src and k is kind]


N_SYNC = 20


def sync(link: Link) -> None:
    """First contact (the WRONG_BOOT exchange) and some requests, so the RTO is the link's, not
    the 50 ms initial one, and the emulator's estimate of its service time (mean + 2 deviations)
    has settled near the 50 ms it takes."""
    for i in range(N_SYNC):
        link.measure(i)


def test_a_50_ms_service_is_resent_zero_times_on_a_perfect_link():
    link = Link()
    sync(link)
    rto = link.ue.rto_s(EMU, MsgType.MEASURE)
    assert rto < SERVICE_S / 10  # the RTO is the link's: a 50 ms wait is many RTOs
    before = dict(link.ue.counters)
    for i in range(N_SYNC, N_SYNC + 20):
        _, done = link.measure(i)
    c = {k: v - before[k] for k, v in link.ue.counters.items()}
    assert link.ue.counters["retransmissions"] == 0 and c["reasks"] == 0 and c["bad_acks"] == 0
    assert c["acks_received"] == c["ack_waits"] == 20 and link.emu.counters["duplicates"] == 0
    assert len(link.sends(UE, MsgType.MEASURE)) == N_SYNC + 20 + 1  # one each, plus the first contact's resend
    # and the last one took the service time and one round trip, nothing more
    assert done - link.sends(UE, MsgType.MEASURE)[-1] == pytest.approx(SERVICE_S + 2 * LATENCY_S)


def test_without_a_timely_ack_the_same_requests_are_resent():
    """The control: a server whose ack delay (10 s) outlasts the requester's RTO acknowledges only
    the copies it is sent, so every request costs one resend: the test above measures the Acks'
    timing, not a lenient clock."""
    link = Link(server_policy=RetransmissionPolicy(initial_rto_s=0.05, min_rto_s=0.002, max_rto_s=1.0,
                                                   max_tries=8, ack_delay_s=10.0))
    for i in range(N_SYNC):
        link.measure(i)
    assert link.ue.counters["retransmissions"] >= N_SYNC  # every one resent at least once


def test_a_reply_dropped_once_completes_within_the_service_time_plus_two_rtos():
    link = Link()
    sync(link)
    rto = link.ue.rto_s(EMU, MsgType.MEASURE)
    dropped = []

    def drop_first_reply(data, src, dst):
        if src == EMU and decode(data).msg_type is MsgType.READINGS and not dropped:
            dropped.append(data)
            return True
        return False

    link.drop = drop_first_reply
    start = link.now
    _, done = link.measure(99)
    assert dropped and done - start <= SERVICE_S + 2 * rto
    assert link.ue.counters["retransmissions"] == 0 and link.ue.counters["reasks"] == 1
    assert len(link.served) == N_SYNC + 1  # the re-ask was answered from the reply cache, not served again
    assert link.emu.counters["duplicates"] == 1


def test_a_lost_request_is_still_recovered_within_about_one_rto():
    link = Link()
    sync(link)
    rto = link.ue.rto_s(EMU, MsgType.MEASURE)
    lost = []

    def drop_first_request(data, src, dst):
        if src == UE and not lost:
            lost.append(data)
            return True
        return False

    link.drop = drop_first_request
    start = link.now
    _, done = link.measure(99)
    resent = link.sends(UE, MsgType.MEASURE)[-1]
    assert resent - start <= rto + POLICY.ack_delay_s + 1e-9  # nothing acknowledged it: one RTO
    assert done - start == pytest.approx(resent - start + SERVICE_S + 2 * LATENCY_S)
    assert link.ue.counters["retransmissions"] == 1  # a real loss is still counted as one


def test_a_lost_ack_is_recovered_by_the_next_copy_being_acknowledged_again():
    link = Link()
    sync(link)
    lost = []

    def drop_first_ack(data, src, dst):
        if src == EMU and decode(data).msg_type is MsgType.ACK and not lost:
            lost.append(data)
            return True
        return False

    link.drop = drop_first_ack
    before = link.emu.counters["acks_sent"]
    link.measure(99)
    assert link.ue.counters["retransmissions"] == 1 and link.emu.counters["acks_sent"] == before + 2
    assert len(link.served) == N_SYNC + 1  # the resend was acknowledged, never served twice


def test_the_server_can_announce_its_own_service_time():
    link = Link(server_policy=RetransmissionPolicy(ack_delay_s=10.0), service_s=0.2)
    link.ue.send_request(EMU, Measure(0, 0), 0.0, peer_role=Role.EMULATOR)
    link.run(0.01)
    [request] = link.served
    assert link.emu.acknowledge(request, 0.2, link.now)
    link.run(5.0)
    [acked] = [e for e in link.ue_events if isinstance(e, RequestAcknowledged)]
    assert acked.expected_s == pytest.approx(0.2) and acked.request_type is MsgType.MEASURE
    assert [e for e in link.ue_events if isinstance(e, ReplyReceived)]
    assert not link.emu.acknowledge(request, 0.2, link.now)  # answered: nothing to acknowledge
    with pytest.raises(ValueError):
        link.emu.acknowledge(request, float("nan"), link.now)


# --- hostile acknowledgements ---------------------------------------------------------------------


def forged(txn_id: int, *, role: Role = Role.EMULATOR, boot: int = 300, expected_us: int = 10_000, hold_us: int = 0,
           seq: int = 1) -> bytes:
    return encode(Ack(expected_us), role=role, boot_id=boot, seq=seq, txn_id=txn_id, peer_boot_id=100,
                  hold_us=hold_us)


def silent_server() -> tuple[Link, int]:
    """A UE with one Measure pending at a server that is heard no more after the first contact."""
    link = Link(answer=False)
    link.ue.send_request(EMU, Hello(), 0.0)  # first contact: the UE learns the emulator's boot
    link.run(0.01)
    link.ue_events.clear()
    link.drop = lambda data, src, dst: src == EMU
    txn = link.ue.send_request(EMU, Measure(0, 0), link.now, peer_role=Role.EMULATOR, max_tries=3)
    link.run(link.now)
    return link, txn


@pytest.mark.parametrize("what, datagram", [
    ("for a request never sent", lambda txn: forged(txn + 1000)),
    ("from a role that does not serve Measure", lambda txn: forged(txn, role=Role.CONTROLLER)),
    ("from an older boot of the server", lambda txn: forged(txn, boot=299)),
    ("announcing more than the bound", lambda txn: forged(txn, expected_us=int(MAX_SERVICE_S[MsgType.MEASURE] * 1e6) + 1)),
    ("held longer than the bound", lambda txn: forged(txn, hold_us=int(MAX_SERVICE_S[MsgType.MEASURE] * 1e6) + 1)),
])
def test_a_hostile_ack_is_dropped_counted_and_changes_nothing(what, datagram):
    link, txn = silent_server()
    honest, _ = silent_server()
    link.ue.receive_datagram(datagram(txn), SPOOFED, link.now + 0.001)
    assert link.ue.counters["bad_acks"] == 1 and link.ue.counters["acks_received"] == 0
    [drop] = [e for e in iter(link.ue.next_event, None)]
    assert isinstance(drop, DatagramDropped) and drop.reason == "bad_acks" and drop.addr == SPOOFED
    link.run(10.0)
    honest.run(10.0)
    # the request was resent and failed exactly as if the Ack had never come
    assert link.sends(UE, MsgType.MEASURE) == honest.sends(UE, MsgType.MEASURE)
    assert [e for e in link.ue_events if isinstance(e, RequestFailed)]


def test_acks_never_stretch_a_wait_beyond_the_request_types_bound():
    """A forger that keeps acknowledging (each Ack plausible on its own) holds a request at most
    MAX_SERVICE_S of its type plus one RTO; later Acks are refused and the ladder resumes."""
    link, txn = silent_server()
    bound = MAX_SERVICE_S[MsgType.MEASURE]
    started = link.now
    t, seq, times = started + 0.001, 1, []
    while t < started + bound + 5.0:
        link.run(t)
        link.ue.receive_datagram(forged(txn, expected_us=int((bound - 1) * 1e6), seq=seq), SPOOFED, t)
        times.append(t)
        t, seq = t + 1.0, seq + 1
    link.run(bound + 20.0)
    [failed] = [e for e in link.ue_events if isinstance(e, RequestFailed)]
    rto = link.ue.rto_s(EMU, MsgType.MEASURE)
    sends = link.sends(UE, MsgType.MEASURE)
    assert sends[1] - sends[0] <= bound + rto + 1e-6  # the first ask after the bound (a re-ask) comes by then
    c = link.ue.counters
    late = sum(1 for t in times if t >= started + bound)
    assert c["acks_received"] == len(times) - late and late >= 4
    assert c["bad_acks"] == 1 and c["late_replies"] == late - 1  # refused, then for a request given up
    assert c["ack_waits"] == 1 and failed.txn_id == txn and failed.request_type is MsgType.MEASURE


# --- instances: several UEs are one role ------------------------------------------------------------


def test_two_ue_instances_have_their_own_boots_replay_windows_and_reply_addresses():
    ue2_addr = ("192.0.2.12", 4012)
    emu = EndpointCore(Role.EMULATOR, boot_id=300, reply_address={Role.UE: UE, (Role.UE, 1): ue2_addr}, key=KEY)
    ues = {UE: EndpointCore(Role.UE, boot_id=500, key=KEY),  # instance 0: the newer boot
           ue2_addr: EndpointCore(Role.UE, boot_id=100, instance=1, key=KEY)}
    assert emu.reply_address[Role.UE] == UE and (Role.UE, 1) in emu.reply_address and Role.UE in emu.reply_address
    for addr, ue in ues.items():
        ue.reply_address[Role.EMULATOR] = EMU  # the v2 way of adding a peer still works
        ue.send_request(EMU, Hello(), 0.0)
        for data, _ in ue.datagrams_to_send(0.0):
            emu.receive_datagram(data, addr, 0.0)
        for data, dst in emu.datagrams_to_send(0.0):
            assert dst == addr  # each instance's answer goes to its own address
            ue.receive_datagram(data, EMU, 0.0)
    # the older boot of instance 1 is no replay of instance 0's newer one, nor a restart of it
    assert emu.peer_boots == {(Role.UE, 0): 500, (Role.UE, 1): 100} and emu.counters["replayed"] == 0
    assert emu.counters["peer_restarts"] == 0 and emu.peer_boot_ids == {Role.UE: 500}
    third = EndpointCore(Role.UE, boot_id=700, instance=2, key=KEY)
    third.send_request(EMU, Hello(), 0.0)
    for data, _ in third.datagrams_to_send(0.0):
        emu.receive_datagram(data, ("192.0.2.13", 4013), 0.0)
    # a UE instance the emulator was not configured with is no peer: not even its Hello is answered
    assert emu.counters["dropped_unknown_peer"] == 1 and emu.datagrams_to_send(0.0) == []


def test_a_version_2_peer_is_refused_with_one_line_naming_both_versions():
    from ris_core.net.endpoint import VersionMismatch

    emu = EndpointCore(Role.EMULATOR, boot_id=300, reply_address={Role.UE: UE})
    # a v2 Measure (36-byte header: no instance), as a v2 ue-agent sends it
    v2 = bytes.fromhex("5254022002000000000000000064000000000000012c000000010000000500000000000a"
                       "00000000000000000005")
    for addr in (UE, UE, SPOOFED):
        emu.receive_datagram(v2, addr, 0.0)
    events = list(iter(emu.next_event, None))
    lines = [e.detail for e in events if isinstance(e, VersionMismatch)]
    assert lines == ["peer at 192.0.2.2:4002 speaks protocol v2, this is v3",
                     "peer at 203.0.113.66:666 speaks protocol v2, this is v3"]  # once per source
    assert emu.counters["wrong_version"] == 3 and emu.counters["malformed"] == 0
    assert emu.datagrams_to_send(0.0) == []  # nothing a v2 peer could read is sent back


def test_a_service_that_overruns_its_announced_time_costs_a_few_re_asks_not_one_per_rto():
    link = Link(server_policy=RetransmissionPolicy(ack_delay_s=10.0), service_s=0.5)
    link.ue.send_request(EMU, Hello(), 0.0)  # first contact
    link.run(0.01)
    link.ue.send_request(EMU, Measure(0, 0), link.now, peer_role=Role.EMULATOR)
    link.run(link.now + 0.002)
    [request] = link.served
    link.emu.acknowledge(request, 0.05, link.now)  # announces 50 ms, takes 500 ms
    link.run(2.0)
    assert [e for e in link.ue_events if isinstance(e, ReplyReceived) and e.message.MSG_TYPE is MsgType.READINGS]
    rto = link.ue.rto_s(EMU, MsgType.MEASURE)
    assert 0.45 / rto > 40  # one re-ask per RTO would be dozens
    assert 1 <= link.ue.counters["reasks"] <= 10 and link.ue.counters["retransmissions"] == 0
