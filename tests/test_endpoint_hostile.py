"""EndpointCore on a hand-stepped clock (the harness of tests/endpoint_harness.py): hostile and stray
datagrams, peer restarts, and the property that loss, duplication and reordering never execute a request
twice."""


from __future__ import annotations

import heapq
import itertools
import random
from collections import Counter

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ris_core.net.endpoint import (
    DatagramDropped, EndpointCore, NotificationReceived, PeerRestarted, ReplyReceived, RequestFailed, RequestReceived,
)
from ris_core.net.protocol import (
    SENDERS, Applied, Apply, Feedback, Hello, Measure, MsgType, Nack, NackCode, Readings, Role, Telemetry, TrialReady, Trigger, decode, encode,
)
from ris_core.net.transaction import RetransmissionPolicy

from endpoint_harness import (  # noqa: F401 - the shared harness
    CTL, DROP_COUNTERS, EMU, EMU2, KEY, MON, Net, POLICY, SPOOFED, TOOL, UE, core, drain, gaps, ladder, of, sounder,
    sync, ue_and_emulator,
)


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
