"""EndpointCore without sockets and with a hand-stepped clock, the way aioquic tests its connection.

Cores are wired by :class:`Net`, a few lines that move each core's ``datagrams_to_send()`` into the
addressed core's ``receive_datagram(data, source, now)`` and keep a copy of everything moved (what
a listener on the link would have recorded). Time only moves when a test says so.
"""

from __future__ import annotations

import heapq
import itertools
import random
from collections import Counter
from collections.abc import Callable

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ris_core.net.endpoint import (
    DatagramDropped, EndpointCore, FailureReason, NotificationReceived, PeerRestarted, PeerSilent, ReplyReceived,
    RequestFailed, RequestReceived,
)
from ris_core.net.protocol import (
    SENDERS, Applied, Apply, Arrived, Feedback, Hello, HelloReply, Measure, Move, MsgType, Nack, NackCode, Readings, Role,
    Telemetry, TrialReady, Trigger, decode, encode,
)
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


# --- request / reply and first contact -------------------------------------------------------------


def test_request_reply_with_first_contact_resent_at_once_and_served_once():
    ue, emu, net = ue_and_emulator()
    served = net.serve(EMU)
    txn = ue.send_request(EMU, Measure(4, 2, 3), 0.0, peer_role=Role.EMULATOR)
    net.pump(0.0)
    [reply] = net.take(UE, ReplyReceived)
    assert reply.txn_id == txn and reply.message == Readings(4, 2, (-60.0,) * 3)
    assert reply.peer_role is Role.EMULATOR and reply.boot_id == 300 and reply.rtt_s == 0.0
    assert len(served) == 1 and served[0].txn_id == txn and served[0].peer_role is Role.UE
    assert served[0].boot_id == 100 and not served[0].authenticated
    # on the wire: the request for boot 0, the Nack naming boot 300, the same txn again for 300, the reply
    wire = [decode(d) for d, _, _ in net.log]
    assert [type(d.message) for d in wire] == [Measure, Nack, Measure, Readings]
    assert wire[0].peer_boot_id == 0 and wire[1].message.code is NackCode.WRONG_BOOT and wire[1].boot_id == 300
    assert wire[2].peer_boot_id == 300 and wire[0].txn_id == wire[2].txn_id == txn
    assert wire[3].peer_boot_id == 100
    assert emu.counters["unknown_boot"] == 1 and ue.counters["boot_syncs"] == 1
    assert ue.counters["retransmissions"] == 0  # the resend was no timer's doing
    assert ue.pending() == 0 and ue.get_timer() is None
    assert ue.peer_boot_ids == {Role.EMULATOR: 300} and emu.peer_boot_ids == {Role.UE: 100}
    assert ue.rtt_estimate(EMU, MsgType.MEASURE).samples == 0  # sent twice: no sample (Karn)
    # once the boot is known, a request is two datagrams
    n = len(net.log)
    ue.send_request(EMU, Measure(5, 0), 0.01)
    net.pump(0.01)
    assert len(net.log) == n + 2 and len(served) == 2
    assert ue.rtt_estimate(EMU, MsgType.MEASURE).samples == 1


def test_hello_is_answered_by_any_boot_and_never_reaches_the_handler():
    ue, emu, net = ue_and_emulator()
    served = net.serve(EMU)
    ue.send_request(EMU, Hello(), 0.0)
    net.pump(0.0)
    [reply] = net.take(UE, ReplyReceived)
    assert reply.message == HelloReply() and reply.boot_id == 300
    assert served == [] and len(net.log) == 2 and emu.counters["unknown_boot"] == 0


def test_request_validation_leaves_no_state():
    ue = core(Role.UE, 1)
    with pytest.raises(ValueError):
        ue.send_request(EMU, Readings(0, 0, (1.0,)), 0.0)  # a reply
    with pytest.raises(ValueError):
        ue.send_request(EMU, Telemetry({"x": 1}), 0.0)  # a notification
    with pytest.raises(ValueError):
        ue.send_request(EMU, Measure(0, 0), 0.0, max_tries=0)
    with pytest.raises(ValueError):
        ue.send_request(EMU, Measure(0, 0), 0.0, timeout_s=0.0)
    with pytest.raises(ValueError, match="timeout_s"):
        ue.send_request(EMU, Measure(0, 0), 0.0, persist=True)
    with pytest.raises(ValueError):
        ue.send_notification(EMU, Measure(0, 0))
    assert ue.pending() == 0 and ue.datagrams_to_send() == [] and ue.get_timer() is None


# --- retransmission timing --------------------------------------------------------------------------


def test_first_ladder_waits_one_initial_rto_three_times_then_doubles_to_four_rto():
    ue = core(Role.UE, 1)
    txn = ue.send_request(EMU, Measure(0, 0), 10.0)
    sends, events = ladder(ue, 10.0)
    # three steady tries of one RTO (independent losses), then 0.1, then backoff_cap x RTO = 0.2
    assert len(sends) == 8 and gaps(sends) == pytest.approx([0.05, 0.05, 0.05, 0.1, 0.2, 0.2, 0.2])
    [failed] = of(RequestFailed, events)
    assert failed.txn_id == txn and failed.reason == FailureReason.TRIES and failed.request_type is MsgType.MEASURE
    assert "8 tries" in failed.detail
    assert ue.counters["retransmissions"] == 7 and ue.counters["timeouts"] == 1 and ue.pending() == 0


@pytest.mark.parametrize("cap, expected", [(1.0, [0.05] * 5), (2.0, [0.05, 0.05, 0.05, 0.1, 0.1]),
                                           (8.0, [0.05, 0.05, 0.05, 0.1, 0.2])])
def test_the_backoff_cap_comes_from_the_policy(cap, expected):
    ue = core(Role.UE, 1, policy=RetransmissionPolicy(initial_rto_s=0.05, max_rto_s=10.0, max_tries=6,
                                                      backoff_cap=cap, ack_delay_s=0.0))
    ue.send_request(EMU, Measure(0, 0), 0.0)
    sends, _ = ladder(ue, 0.0)
    assert gaps(sends) == pytest.approx(expected)


def test_every_wait_is_clamped_to_max_rto():
    ue = core(Role.UE, 1, policy=RetransmissionPolicy(initial_rto_s=0.05, max_rto_s=0.08, max_tries=6,
                                                      ack_delay_s=0.0))
    ue.send_request(EMU, Measure(0, 0), 0.0)
    sends, _ = ladder(ue, 0.0)
    assert gaps(sends) == pytest.approx([0.05, 0.05, 0.05, 0.08, 0.08])


def test_max_tries_per_request_overrides_the_policy():
    ue = core(Role.UE, 1)
    ue.send_request(EMU, Measure(0, 0), 0.0, max_tries=3)
    sends, events = ladder(ue, 0.0)
    assert sends == pytest.approx([0.0, 0.05, 0.10])
    assert of(RequestFailed, events)[0].reason == FailureReason.TRIES


def sample(net: Net, ue: EndpointCore, emu_addr, message, rtt_s: float, start: float) -> None:
    """One request answered after ``rtt_s`` of virtual time, sent once: one RTT sample."""
    net.handlers[emu_addr] = None  # keep the request, answer it by hand
    served = net.served[emu_addr]
    before = len(served)
    ue.send_request(emu_addr, message, start)
    net.pump(start)
    assert len(served) == before + 1
    net.nodes[emu_addr].send_reply(served[-1], sounder(message) if isinstance(message, Measure)
                                   else Arrived(message.position_index, message.position_m))
    net.pump(start + rtt_s)
    assert len(net.take(UE, ReplyReceived)) == 1


def test_rto_follows_rfc6298_after_samples():
    ue, emu, net = ue_and_emulator()
    net.serve(EMU, None)
    sync(net, UE, EMU)
    sample(net, ue, EMU, Measure(0, 0), 0.1, start=1.0)
    est = ue.rtt_estimate(EMU, MsgType.MEASURE)
    assert est.samples == 1 and est.srtt_s == pytest.approx(0.1) and est.rttvar_s == pytest.approx(0.05)
    assert est.rto_s(POLICY) == pytest.approx(0.3)  # SRTT + max(G, 4 RTTVAR)
    sample(net, ue, EMU, Measure(1, 0), 0.2, start=2.0)
    assert est.samples == 2 and est.rto_s(POLICY) == pytest.approx(0.1125 + 4 * 0.0625)
    # the next request's ladder starts from that RTO: x1 three times, x2, then clamped to max_rto_s
    ue.send_request(EMU, Measure(2, 0), 3.0, max_tries=6)
    sends, events = ladder(ue, 3.0)
    assert gaps(sends) == pytest.approx([0.3625, 0.3625, 0.3625, 0.725, 1.0])
    assert of(RequestFailed, events)


def test_rto_is_clamped_to_min_rto_on_a_fast_link():
    ue, emu, net = ue_and_emulator()
    net.serve(EMU, None)
    sync(net, UE, EMU)
    sample(net, ue, EMU, Measure(0, 0), 0.0001, start=1.0)
    ue.send_request(EMU, Measure(1, 0), 2.0, max_tries=3)
    sends, _ = ladder(ue, 2.0)
    assert gaps(sends) == pytest.approx([0.002, 0.002])  # 0.0001 + 0.001 is below min_rto_s


def test_karn_a_retransmitted_request_gives_no_rtt_sample():
    ue, emu, net = ue_and_emulator()
    served = net.serve(EMU, None)
    sync(net, UE, EMU)
    net.drop = lambda data, src, dst: dst == EMU and len(served) == 0 and decode(data).msg_type is MsgType.MEASURE
    ue.send_request(EMU, Measure(0, 0), 1.0)
    net.pump(1.0)
    net.drop = None
    net.run(until=1.05)  # the retransmission at 1.05 gets through
    assert len(served) == 1 and ue.counters["retransmissions"] == 1
    emu.send_reply(served[0], sounder(served[0].message))
    net.pump(1.06)
    [reply] = net.take(UE, ReplyReceived)
    assert reply.rtt_s == pytest.approx(0.06)  # measured from the first transmission...
    est = ue.rtt_estimate(EMU, MsgType.MEASURE)
    assert est.samples == 0 and est.srtt_s is None  # ...but no sample: which copy was answered?


def test_estimators_are_kept_per_address_and_request_type():
    ue = core(Role.UE, 100)
    emu = core(Role.EMULATOR, 300, reply_address={Role.UE: UE})
    emu2 = core(Role.EMULATOR, 301, reply_address={Role.UE: UE})
    net = Net({UE: ue, EMU: emu, EMU2: emu2})
    net.serve(EMU, None)
    net.serve(EMU2, None)
    sync(net, UE, EMU)
    sync(net, UE, EMU2)
    sample(net, ue, EMU, Measure(0, 0), 0.1, start=1.0)
    sample(net, ue, EMU, Move(1, (0.0, 0.0, 0.0)), 0.004, start=2.0)
    measure, apply = ue.rtt_estimate(EMU, MsgType.MEASURE), ue.rtt_estimate(EMU, MsgType.MOVE)
    assert measure.srtt_s == pytest.approx(0.1) and apply.srtt_s == pytest.approx(0.004)
    assert ue.rtt_estimate(EMU2, MsgType.MEASURE) is None
    # a Move to EMU waits from its own RTO, a Measure to EMU2 from the initial one
    ue.send_request(EMU, Move(2, (0.0, 0.0, 0.0)), 3.0, max_tries=2)
    sends, _ = ladder(ue, 3.0)
    assert gaps(sends) == pytest.approx([apply.rto_s(POLICY)]) and apply.rto_s(POLICY) == pytest.approx(0.012)
    ue.send_request(EMU2, Measure(0, 0), 4.0, max_tries=2)
    sends, _ = ladder(ue, 4.0)
    assert gaps(sends) == pytest.approx([POLICY.initial_rto_s])


def test_timeout_s_cuts_the_ladder_short():
    ue = core(Role.UE, 1)
    txn = ue.send_request(EMU, Measure(0, 0), 0.0, max_tries=100, timeout_s=0.2)
    sends, events = ladder(ue, 0.0)
    assert sends == pytest.approx([0.0, 0.05, 0.10, 0.15])  # the next would be at 0.25
    [failed] = of(RequestFailed, events)
    assert failed.txn_id == txn and failed.reason == FailureReason.TIMEOUT and "0.2 s" in failed.detail
    assert ue.counters["timeouts"] == 1


def test_persistent_request_reports_each_silent_ladder_and_fails_at_the_deadline():
    ue = core(Role.UE, 1)
    txn = ue.send_request(EMU, Measure(0, 0), 0.0, max_tries=3, timeout_s=5.0, persist=True)
    times = [0.0] * len(ue.datagrams_to_send(0.0))
    log: list[tuple[float, object]] = []
    while (t := ue.get_timer()) is not None:
        ue.handle_timer(t)
        times += [t] * len(ue.datagrams_to_send(t))
        log += [(t, ev) for ev in drain(ue)]
    silent = [(t, ev) for t, ev in log if isinstance(ev, PeerSilent)]
    failed = [(t, ev) for t, ev in log if isinstance(ev, RequestFailed)]
    # a PeerSilent with every (3k+1)-th try, i.e. after each unanswered ladder of 3
    assert len(silent) >= 2
    assert [times.index(t) for t, _ in silent] == list(range(3, len(times), 3))[:len(silent)]
    assert all(ev.txn_id == txn and ev.waited_s == pytest.approx(t) for t, ev in silent)
    assert ue.counters["silences"] == len(silent)
    # first ladder from the initial RTO; after it never longer than max_rto_s between tries
    assert gaps(times[:6]) == pytest.approx([0.05, 0.05, 0.05, 0.1, 0.2])
    assert all(g <= POLICY.max_rto_s + 1e-9 for g in gaps(times))
    # silent for two whole ladders: down, not lossy; backed off to max_rto_s (no flood of datagrams)
    assert gaps(times)[5:8] == pytest.approx([0.2, 0.4, 0.8]) and gaps(times)[-2] == pytest.approx(POLICY.max_rto_s)
    # one failure, at the deadline, after the last silence
    assert len(failed) == 1 and failed[0][0] == pytest.approx(5.0) and failed[0][1].reason == FailureReason.TIMEOUT
    assert log[-1][1] is failed[0][1]
    assert ue.pending() == 0


def test_persistent_request_keeps_one_txn_id_and_completes_when_the_peer_returns():
    ue, emu, net = ue_and_emulator()
    served = net.serve(EMU)
    net.drop = lambda data, src, dst: True  # the emulator is away
    txn = ue.send_request(EMU, Measure(7, 0), 0.0, max_tries=2, timeout_s=30.0, persist=True)
    net.pump(0.0)
    net.run(until=3.0)
    assert len(net.take(UE, PeerSilent)) >= 2
    net.drop = None
    net.run(until=10.0)
    [reply] = net.take(UE, ReplyReceived)
    assert reply.txn_id == txn and reply.message.position_index == 7
    assert len(served) == 1 and {decode(d).txn_id for d, src, _ in net.log if src == UE} == {txn}
    assert net.take(UE, RequestFailed) == []


# --- the server side: reply cache, decline, reply address -------------------------------------------


def test_duplicate_of_an_answered_request_is_answered_from_the_cache():
    ue, emu, net = ue_and_emulator()
    served = net.serve(EMU)
    sync(net, UE, EMU)
    readings = []

    def lose_first_reply(data, src, dst):
        if src == EMU and decode(data).msg_type is MsgType.READINGS:
            readings.append(decode(data))
            return len(readings) == 1
        return False

    net.drop = lose_first_reply
    txn = ue.send_request(EMU, Measure(3, 1), 1.0)
    net.pump(1.0)
    net.run(until=2.0)
    [reply] = net.take(UE, ReplyReceived)
    assert reply.txn_id == txn and reply.message == Readings(3, 1, (-60.0,))
    assert len(served) == 1 and emu.counters["duplicates"] == 1 and ue.counters["retransmissions"] == 1
    # the same reply, sent again as a new datagram (a fresh seq)
    assert readings[0].message == readings[1].message and readings[1].seq > readings[0].seq


def test_duplicate_while_in_progress_is_acknowledged_and_the_handler_sees_it_once():
    ue, emu, net = ue_and_emulator()
    served = net.serve(EMU, None)  # answered later, by hand
    sync(net, UE, EMU)
    ue.send_request(EMU, Measure(0, 0), 1.0)
    net.pump(1.0)
    net.run(until=1.2)  # acknowledged at once (ack delay 0 here); re-asks, each acknowledged again
    assert len(served) == 1 and emu.counters["duplicates"] == ue.counters["reasks"] > 0
    assert ue.counters["retransmissions"] == 0 and emu.counters["acks_sent"] == 1 + emu.counters["duplicates"]
    assert not [1 for d, src, _ in net.log if src == EMU and decode(d).msg_type is MsgType.READINGS]
    emu.send_reply(served[0], sounder(served[0].message))
    net.pump(1.2)
    assert len(net.take(UE, ReplyReceived)) == 1 and len(served) == 1


def test_decline_lets_a_retransmission_be_served_afresh():
    ue, emu, net = ue_and_emulator()
    served = net.serve(EMU, None)
    sync(net, UE, EMU)
    txn = ue.send_request(EMU, Measure(0, 0), 1.0)
    net.pump(1.0)
    emu.decline(served[0])
    net.run(until=1.06)
    assert len(served) == 2 and served[0].txn_id == served[1].txn_id == txn
    assert emu.counters["duplicates"] == 0
    emu.send_reply(served[1], sounder(served[1].message))
    net.pump(1.07)
    assert len(net.take(UE, ReplyReceived)) == 1


def test_request_from_a_role_without_reply_address_is_dropped_unanswered():
    ctl = core(Role.CONTROLLER, 50)
    emu = core(Role.EMULATOR, 300, reply_address={Role.UE: UE})
    net = Net({CTL: ctl, EMU: emu})
    served = net.serve(EMU)
    ctl.send_request(EMU, Apply(1, [1, 0]), 0.0, max_tries=2)
    net.pump(0.0)
    net.run(until=1.0)
    assert served == [] and emu.counters["dropped_unknown_peer"] == 2
    assert [e.reason for e in net.events[EMU]] == ["dropped_unknown_peer"] * 2
    assert [src for _, src, _ in net.log] == [CTL, CTL]  # the emulator sent nothing, not even a Nack
    assert of(RequestFailed, net.events[CTL])


def test_replies_go_to_the_configured_address_never_the_source():
    emu = core(Role.EMULATOR, 300, reply_address={Role.UE: UE})
    first = encode(Measure(0, 0), role=Role.UE, boot_id=100, seq=1, txn_id=7)  # first contact
    emu.receive_datagram(first, SPOOFED, 0.0)
    [(nack, dst)] = emu.datagrams_to_send()
    assert dst == UE and decode(nack).message.code is NackCode.WRONG_BOOT
    hello = encode(Hello(), role=Role.UE, boot_id=100, seq=2, txn_id=8)
    emu.receive_datagram(hello, SPOOFED, 0.0)
    [(pong, dst)] = emu.datagrams_to_send()
    assert dst == UE and decode(pong).message == HelloReply()
    request = encode(Measure(1, 0), role=Role.UE, boot_id=100, seq=3, txn_id=9, peer_boot_id=300)
    emu.receive_datagram(request, SPOOFED, 0.0)
    [ev] = of(RequestReceived, drain(emu))
    assert ev.addr == SPOOFED  # known, for logs
    emu.send_reply(ev, sounder(ev.message))
    [(reply, dst)] = emu.datagrams_to_send()
    assert dst == UE and decode(reply).txn_id == 9


def test_wrong_reply_type_becomes_internal_nack_counted_and_cached():
    ue, emu, net = ue_and_emulator()
    net.serve(EMU, lambda m: Applied(1, [1]))  # cannot answer a Measure
    sync(net, UE, EMU)
    ue.send_request(EMU, Measure(0, 0), 1.0)
    net.pump(1.0)
    [reply] = net.take(UE, ReplyReceived)
    assert isinstance(reply.message, Nack) and reply.message.code is NackCode.INTERNAL
    assert "Applied" in reply.message.text and emu.counters["handler_errors"] == 1
    # a retransmission gets the same Nack from the cache; the handler error is not counted again
    [(data, _, _)] = [e for e in net.log if e[1] == UE][-1:]
    again = decode(data)
    emu.receive_datagram(encode(again.message, role=Role.UE, boot_id=100, seq=99, txn_id=again.txn_id,
                                peer_boot_id=300), UE, 1.1)
    [(cached, _)] = emu.datagrams_to_send()
    assert decode(cached).message == reply.message and emu.counters["handler_errors"] == 1


# --- hostile and stray datagrams --------------------------------------------------------------------


def test_malformed_unauthenticated_replayed_and_reflected_are_counted_and_dropped():
    emu = core(Role.EMULATOR, 300, key=KEY, require_auth=True, reply_address={Role.UE: UE})
    good = encode(Measure(0, 0), role=Role.UE, boot_id=100, seq=1, txn_id=5, peer_boot_id=300, key=KEY)
    feed = [
        (b"garbage", "malformed"),
        (b"RT\x01" + bytes(40), "wrong_version"),  # protocol version 1
        (good[:-1], "malformed"),
        (encode(Measure(0, 0), role=Role.UE, boot_id=100, seq=2, txn_id=6, peer_boot_id=300), "unauthenticated"),
        (encode(Measure(0, 0), role=Role.UE, boot_id=100, seq=3, txn_id=6, peer_boot_id=300, key=bytes(32)),
         "unauthenticated"),
        (good, None),
        (good, "replayed"),  # the same seq twice
    ]
    for data, _ in feed:
        emu.receive_datagram(data, UE, 0.0)
    events = drain(emu)
    assert [e.reason for e in of(DatagramDropped, events)] == [r for _, r in feed if r]
    [ev] = of(RequestReceived, events)
    assert ev.txn_id == 5 and ev.authenticated
    emu.send_reply(ev, sounder(ev.message))
    [(own, _)] = emu.datagrams_to_send()
    emu.receive_datagram(own, SPOOFED, 0.0)  # our own reply, reflected back at us
    [dropped] = drain(emu)
    assert isinstance(dropped, DatagramDropped) and dropped.reason == "replayed" and dropped.addr == SPOOFED
    c = emu.counters
    assert (c["malformed"], c["wrong_version"], c["unauthenticated"], c["replayed"], c["datagrams_in"]) == (2, 1, 2, 2, 8)
    assert emu.datagrams_to_send() == []


def test_replies_with_the_wrong_type_or_from_the_wrong_role_are_unmatched():
    ue = core(Role.UE, 100)
    txn = ue.send_request(EMU, Measure(0, 0), 0.0, peer_role=Role.EMULATOR)
    ue.datagrams_to_send()

    def reply(msg, role=Role.EMULATOR, seq=1, txn_id=txn):
        return encode(msg, role=role, boot_id=300, seq=seq, txn_id=txn_id, peer_boot_id=100)

    ue.receive_datagram(reply(Applied(1, [1])), EMU, 0.01)
    ue.receive_datagram(reply(Readings(0, 0, (1.0,)), role=Role.CONTROLLER, seq=2), EMU, 0.01)
    ue.receive_datagram(reply(Readings(0, 0, (1.0,)), seq=3, txn_id=txn + 1), EMU, 0.01)
    # a controller may not send Readings at all (SENDERS): dropped before it is matched
    assert ue.counters["unmatched_replies"] == 2 and ue.counters["wrong_role"] == 1 and ue.pending() == 1
    assert of(ReplyReceived, drain(ue)) == []
    ue.receive_datagram(reply(Readings(0, 0, (1.0,)), seq=4), EMU, 0.02)
    [got] = of(ReplyReceived, drain(ue))
    assert got.txn_id == txn and ue.pending() == 0


def test_a_message_its_role_may_not_send_is_dropped_and_counted_before_anything():
    # SENDERS, enforced once here: the emulator serves the UE and the controller, but an Apply from
    # the UE, a Measure or a Feedback from the controller, a TrialReady from the UE act on nothing,
    # get no answer (not even a WRONG_BOOT Nack) and go to `wrong_role`, as every drop
    emu = core(Role.EMULATOR, 300, reply_address={Role.UE: UE, Role.CONTROLLER: CTL})
    forged = [(Apply(1, [1, 0]), Role.UE), (Measure(0, 0), Role.CONTROLLER), (Feedback(1, 1, True), Role.CONTROLLER),
              (TrialReady(1, 1), Role.UE), (Telemetry({"a": 1}), Role.UE)]
    assert all(role not in SENDERS[msg.MSG_TYPE] for msg, role in forged[:4])
    for seq, (msg, role) in enumerate(forged, 1):
        peer_boot = 300 if seq % 2 else 299  # addressed to us, or to another boot of ours
        emu.receive_datagram(encode(msg, role=role, boot_id=100 + seq, seq=seq, txn_id=seq, peer_boot_id=peer_boot),
                             UE, 1.0)
    assert emu.counters["wrong_role"] == 4
    events = drain(emu)
    assert [e.reason for e in events if isinstance(e, DatagramDropped)] == ["wrong_role"] * 4
    assert of(RequestReceived, events) == [] and emu.datagrams_to_send() == []
    assert emu.peer_boot_ids == {Role.UE: 105}  # only the (allowed) Telemetry was heard
    # the same requests from their own roles are served
    emu.receive_datagram(encode(Apply(1, [1, 0]), role=Role.CONTROLLER, boot_id=7, seq=1, txn_id=9,
                                peer_boot_id=300), CTL, 2.0)
    emu.receive_datagram(encode(Measure(0, 0), role=Role.UE, boot_id=105, seq=6, txn_id=10, peer_boot_id=300), UE, 2.0)
    assert [type(e.message) for e in of(RequestReceived, drain(emu))] == [Apply, Measure]


def test_late_replies_are_counted():
    ue, emu, net = ue_and_emulator()
    served = net.serve(EMU, None)
    sync(net, UE, EMU)
    ue.send_request(EMU, Measure(0, 0), 1.0)
    net.pump(1.0)
    emu.send_reply(served[0], sounder(served[0].message))
    net.pump(1.01)
    [reply_data] = [d for d, src, _ in net.log if src == EMU and decode(d).msg_type is MsgType.READINGS]
    ue.receive_datagram(reply_data, EMU, 1.02)  # a duplicate of the reply, after it completed
    assert ue.counters["late_replies"] == 1 and len(net.take(UE, ReplyReceived)) == 1
    # a cancelled request's reply is late too, and completes nothing
    txn = ue.send_request(EMU, Measure(1, 0), 2.0)
    net.pump(2.0)
    assert ue.cancel_request(txn) and not ue.cancel_request(txn) and ue.get_timer() is None
    emu.send_reply(served[1], sounder(served[1].message))
    net.pump(2.01)
    assert ue.counters["late_replies"] == 2 and net.take(UE, ReplyReceived) == []


def test_notifications_are_delivered_and_never_answered():
    ctl = core(Role.CONTROLLER, 50, reply_address={Role.MONITOR: MON})
    mon = core(Role.MONITOR, 70)
    net = Net({CTL: ctl, MON: mon})
    sync(net, MON, CTL)  # the monitor says hello first: the controller learns its boot
    n = len(net.log)
    ctl.send_notification(MON, Telemetry({"trial": 3, "power_dbm": -61.5}))
    net.pump(1.0)
    [note] = of(NotificationReceived, net.events[MON])
    assert note.peer_role is Role.CONTROLLER and note.boot_id == 50 and note.message.json["trial"] == 3
    assert len(net.log) == n + 1 and mon.counters["notifications"] == 1  # nothing came back
    assert mon.get_timer() is None and ctl.get_timer() is None


def test_notification_to_a_boot_never_heard_from_is_dropped():
    ctl = core(Role.CONTROLLER, 50)
    mon = core(Role.MONITOR, 70)
    ctl.send_notification(MON, Telemetry({"trial": 1}))
    [(data, _)] = ctl.datagrams_to_send()
    mon.receive_datagram(data, CTL, 0.0)
    assert of(NotificationReceived, drain(mon)) == [] and mon.counters["unknown_boot"] == 1
    assert mon.datagrams_to_send() == []  # a notification is never answered, not even with a Nack


# --- restarts ---------------------------------------------------------------------------------------


def test_peer_restart_is_reported_on_a_larger_boot_and_forgets_the_old_boots_replies():
    emu = core(Role.EMULATOR, 300, reply_address={Role.UE: UE})
    net = Net({EMU: emu, UE: core(Role.UE, 100)})
    net.serve(EMU)
    net.nodes[UE].send_request(EMU, Measure(0, 0), 0.0)
    net.pump(0.0)
    old_key = net.served[EMU][0].key
    assert old_key in emu._cache  # the reply is cached for the old boot's retransmissions
    assert len(net.take(UE, ReplyReceived)) == 1
    net.nodes[UE] = core(Role.UE, 200)  # the UE restarts at the same address
    net.nodes[UE].send_request(EMU, Measure(1, 0), 1.0)
    net.pump(1.0)
    [restart] = of(PeerRestarted, net.events[EMU])
    assert restart.peer_role is Role.UE and restart.boot_id == 200
    assert emu.counters["peer_restarts"] == 1 and emu.peer_boot_ids[Role.UE] == 200
    assert old_key not in emu._cache and net.served[EMU][1].key in emu._cache
    assert len(net.take(UE, ReplyReceived)) == 1


def test_a_new_boot_of_a_tool_is_no_peer_restart():
    emu = core(Role.EMULATOR, 300, reply_address={Role.TOOL: TOOL})
    net = Net({EMU: emu})
    for boot in (10, 20, 30):  # three runs of `ris-testbed status`
        net.nodes[TOOL] = core(Role.TOOL, boot)
        net.events[TOOL] = []
        net.nodes[TOOL].send_request(EMU, Hello(), float(boot))
        net.pump(float(boot))
        assert len(net.take(TOOL, ReplyReceived)) == 1
    assert of(PeerRestarted, net.events[EMU]) == [] and emu.counters["peer_restarts"] == 0
    assert emu.peer_boot_ids[Role.TOOL] == 30


def three_daemons(boots: dict) -> tuple[dict, Net]:
    """Controller, UE and emulator with a key, wired as the testbed is."""
    kw = dict(key=KEY, require_auth=True)
    cores = {
        CTL: core(Role.CONTROLLER, boots[Role.CONTROLLER], reply_address={Role.UE: UE}, **kw),
        UE: core(Role.UE, boots[Role.UE], reply_address={Role.CONTROLLER: CTL}, **kw),
        EMU: core(Role.EMULATOR, boots[Role.EMULATOR], reply_address={Role.UE: UE, Role.CONTROLLER: CTL}, **kw),
    }
    net = Net(cores)
    net.serve(CTL, lambda m: TrialReady(m.adaptation_id, 1, "G1_1"))
    net.serve(EMU, lambda m: sounder(m) if isinstance(m, Measure) else Applied(m.config_id, m.states))
    return cores, net


def exchange(net: Net, now: float, i: int) -> None:
    """One trial's worth of traffic: Trigger to the controller, Apply and Measure to the emulator."""
    net.nodes[UE].send_request(CTL, Trigger(i), now)
    net.nodes[CTL].send_request(EMU, Apply(i, [i % 2, 1]), now)
    net.nodes[UE].send_request(EMU, Measure(i, 0), now)
    net.pump(now)


ADDR_OF = {Role.CONTROLLER: CTL, Role.UE: UE, Role.EMULATOR: EMU}


@pytest.mark.parametrize("restarted", [Role.EMULATOR, Role.CONTROLLER, Role.UE], ids=lambda r: r.name)
@pytest.mark.parametrize("peers_heard_of_it", [False, True], ids=["unannounced", "announced"])
def test_datagrams_recorded_before_a_restart_are_all_refused_after_it(restarted, peers_heard_of_it):
    boots = {Role.CONTROLLER: 1000, Role.UE: 2000, Role.EMULATOR: 3000}
    cores, net = three_daemons(boots)
    for i in range(3):  # first contacts included
        exchange(net, 0.01 * i, i)
    assert sum(len(v) for v in net.served.values()) == 9
    recorded = list(net.log)
    assert {decode(d, key=KEY).msg_type for d, _, _ in recorded} >= {MsgType.TRIGGER, MsgType.APPLY,
                                                                     MsgType.MEASURE, MsgType.NACK}
    # the daemon restarts: a new core, a larger boot, the same address and key
    addr = ADDR_OF[restarted]
    old = cores[addr]
    new = core(restarted, boots[restarted] + 1, key=KEY, require_auth=True, reply_address=old.reply_address)
    net.nodes[addr] = new
    if peers_heard_of_it:
        exchange(net, 1.0, 10)
        assert sum(len(v) for v in net.served.values()) == 12
    for c in net.nodes.values():
        drain(c)
        c.datagrams_to_send()
    served_before = {a: len(v) for a, v in net.served.items()}
    before = {a: {k: c.counters[k] for k in DROP_COUNTERS} for a, c in net.nodes.items()}
    # the listener sends every recorded datagram again, to where it went
    for data, src, dst in recorded:
        net.nodes[dst].receive_datagram(data, src, 2.0)
    refused = 0
    for a, c in net.nodes.items():
        events = drain(c)
        assert all(isinstance(e, DatagramDropped) and e.reason in DROP_COUNTERS for e in events), events
        refused += sum(c.counters[k] - before[a][k] for k in DROP_COUNTERS)
        # a refused request may be told the current boot (Nack WRONG_BOOT), nothing else
        for data, _ in c.datagrams_to_send():
            assert decode(data, key=KEY).message.code is NackCode.WRONG_BOOT
    assert refused == len(recorded)
    assert {a: len(v) for a, v in net.served.items()} == served_before  # nothing executed again
    # the restarted daemon refused what was addressed to its previous life
    if restarted is Role.EMULATOR:
        assert new.counters["stale_boot"] > 0
    # and the testbed goes on working
    exchange(net, 3.0, 20)
    replies = of(ReplyReceived, net.events[UE]) + of(ReplyReceived, net.events[CTL])
    assert len([r for r in replies if not isinstance(r.message, Nack)]) >= 3


def test_a_client_learns_of_a_server_restart_from_its_wrong_boot_nack():
    ue, emu, net = ue_and_emulator()
    net.serve(EMU)
    sync(net, UE, EMU)
    ue.send_request(EMU, Measure(0, 0), 0.1)
    net.pump(0.1)
    net.nodes[EMU] = emu2 = core(Role.EMULATOR, 301, reply_address={Role.UE: UE})
    served2 = net.serve(EMU)
    ue.send_request(EMU, Measure(1, 0), 1.0)  # addressed to boot 300: refused, resent for 301
    net.pump(1.0)
    assert emu2.counters["stale_boot"] == 1 and len(served2) == 1
    [restart] = net.take(UE, PeerRestarted)
    assert restart.peer_role is Role.EMULATOR and restart.boot_id == 301
    assert len(net.take(UE, ReplyReceived)) == 2


def test_seq_exhaustion_starts_a_new_boot():
    ue = core(Role.UE, 100)
    ue._seq = 0xFFFF_FFFF - 1  # 4 billion datagrams later
    ue.send_request(EMU, Measure(0, 0), 0.0)
    ue.send_request(EMU, Measure(1, 0), 0.0)
    last, first = (decode(d) for d, _ in ue.datagrams_to_send())
    assert (last.boot_id, last.seq) == (100, 0xFFFF_FFFF)
    assert first.boot_id > 100 and first.seq == 1 and ue.boot_id == first.boot_id


def test_a_reply_to_a_request_sent_before_the_seq_ran_out_still_completes_it():
    ue, emu, net = ue_and_emulator()
    served = net.serve(EMU, None)
    sync(net, UE, EMU)
    ue._seq = 0xFFFF_FFFF - 1
    txn = ue.send_request(EMU, Measure(0, 0), 1.0)  # the last seq of boot 100
    net.pump(1.0)
    ue.send_request(EMU, Measure(1, 0), 1.0)  # the first of the next boot
    net.pump(1.0)
    assert ue.boot_id > 100 and [r.boot_id for r in served] == [100, ue.boot_id]
    emu.send_reply(served[0], sounder(served[0].message))  # addressed to boot 100
    net.pump(1.01)
    [reply] = net.take(UE, ReplyReceived)
    assert reply.txn_id == txn and ue.counters["stale_boot"] == 0
    assert [r.message.position_index for r in served] == [0, 1]  # nothing executed twice
    # a reply a stranger addresses to some other boot is still refused
    ue.receive_datagram(encode(Readings(1, 0, (1.0,)), role=Role.EMULATOR, boot_id=300, seq=99,
                               txn_id=served[1].txn_id, peer_boot_id=99), EMU, 1.02)
    assert ue.counters["stale_boot"] == 1 and net.take(UE, ReplyReceived) == [] and ue.pending() == 1


# --- property: loss, duplication and reordering never execute a request twice -----------------------


def lossy_run(seed: int, loss: float, dup: float, jitter_s: float, n_requests: int, keyed: bool) -> Counter:
    rnd = random.Random(seed)
    kw = dict(key=KEY, require_auth=True) if keyed else {}
    policy = RetransmissionPolicy(initial_rto_s=0.01, min_rto_s=0.002, max_rto_s=0.1, max_tries=6)
    ue = core(Role.UE, 100, policy=policy, **kw)
    emu = core(Role.EMULATOR, 300, policy=policy, reply_address={Role.UE: UE}, **kw)
    nodes = {UE: ue, EMU: emu}
    flights: list = []
    tie = itertools.count()
    starts = sorted(rnd.uniform(0.0, 0.05) for _ in range(n_requests))
    index_of: dict[int, int] = {}
    executed, completed, failed = Counter(), Counter(), Counter()

    def transmit(now: float) -> None:
        for src, c in nodes.items():
            for data, dst in c.datagrams_to_send(now):
                copies = (rnd.random() >= loss) + (rnd.random() < dup)
                for _ in range(copies):  # each copy its own delay: reordering
                    heapq.heappush(flights, (now + 0.0005 + rnd.uniform(0.0, jitter_s), next(tie), data, src, dst))

    def events() -> None:
        for ev in drain(emu):
            if isinstance(ev, RequestReceived):
                executed[ev.message.position_index] += 1
                emu.send_reply(ev, sounder(ev.message))
        for ev in drain(ue):
            if isinstance(ev, ReplyReceived):
                assert ev.message.position_index == index_of[ev.txn_id]
                completed[index_of[ev.txn_id]] += 1
            elif isinstance(ev, RequestFailed):
                failed[index_of[ev.txn_id]] += 1

    for _ in range(200_000):
        candidates = [t for t in (starts[0] if starts else None, flights[0][0] if flights else None,
                                  ue.get_timer(), emu.get_timer()) if t is not None]
        if not candidates:
            break
        now = min(candidates)
        while starts and starts[0] <= now:
            starts.pop(0)
            i = len(index_of)
            index_of[ue.send_request(EMU, Measure(i, 0), now)] = i
        while flights and flights[0][0] <= now:
            _, _, data, src, dst = heapq.heappop(flights)
            nodes[dst].receive_datagram(data, src, now)
        for c in nodes.values():
            if (t := c.get_timer()) is not None and t <= now:
                c.handle_timer(now)
        events()
        transmit(now)
    else:
        raise AssertionError("the simulation did not settle")
    assert len(index_of) == n_requests and ue.pending() == 0
    for i in range(n_requests):
        assert executed[i] <= 1, f"request {i} executed {executed[i]} times"
        assert completed[i] + failed[i] == 1, f"request {i}: {completed[i]} replies, {failed[i]} failures"
        if completed[i]:
            assert executed[i] == 1
    return completed


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), loss=st.floats(0.0, 0.6), dup=st.floats(0.0, 0.3),
       jitter_s=st.floats(0.0, 0.03), n_requests=st.integers(1, 6), keyed=st.booleans())
def test_loss_duplication_and_reordering_never_execute_a_request_twice(seed, loss, dup, jitter_s, n_requests,
                                                                       keyed):
    lossy_run(seed, loss, dup, jitter_s, n_requests, keyed)


def test_a_clean_link_completes_every_request():
    """Without loss every request completes: the harness of the property test really delivers."""
    completed = lossy_run(seed=1, loss=0.0, dup=0.2, jitter_s=0.02, n_requests=6, keyed=True)
    assert completed == Counter(range(6))
