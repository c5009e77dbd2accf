"""EndpointCore without sockets and with a hand-stepped clock, the way aioquic tests its connection.

Cores are wired by :class:`Net`, a few lines that move each core's ``datagrams_to_send()`` into the
addressed core's ``receive_datagram(data, source, now)`` and keep a copy of everything moved (what
a listener on the link would have recorded). Time only moves when a test says so.
"""

from __future__ import annotations

import pytest

from ris_core.net.endpoint import (
    EndpointCore, FailureReason, PeerSilent, ReplyReceived, RequestFailed, RequestReceived,
)
from ris_core.net.protocol import (
    Applied, Apply, Arrived, Hello, HelloReply, Measure, Move, MsgType, Nack, NackCode, Readings, Role, Telemetry, decode,
    encode,
)
from ris_core.net.transaction import RetransmissionPolicy

from endpoint_harness import (  # noqa: F401 - the shared harness
    CTL, DROP_COUNTERS, EMU, EMU2, KEY, MON, Net, POLICY, SPOOFED, TOOL, UE, core, drain, gaps, ladder, of, sounder,
    sync, ue_and_emulator,
)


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
