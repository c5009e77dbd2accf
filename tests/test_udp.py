"""The asyncio shell around EndpointCore: real UDP on 127.0.0.1, ephemeral ports."""

from __future__ import annotations

import asyncio
import socket
import time

import numpy as np
import pytest

from ris_core.errors import DeviceError, ProtocolError
from ris_core.net.protocol import (
    HEADER_SIZE,
    MAX_DATAGRAM, MAX_READINGS, Applied, Apply, Feedback, Finished, FinishReason, HelloReply, Measure, Nack,
    NackCode, Readings, Role, Telemetry, TrialReady, Trigger, decode, encode,
)
from ris_core.net.transaction import RetransmissionPolicy
from ris_core.shell.udp import ANSWER_LATER, EndpointClosed, PeerTimeout, ReplyReceived, RequestReceived, UdpEndpoint

KEY = bytes(range(32))
# Real sockets on a virtual clock (tests/conftest.py): a loopback datagram is readable as soon as it
# is sent, so the loop jumps from timer to timer and every RTO, Ack delay and timeout below happens
# at the same virtual instant however loaded the machine is (on the wall clock, a 10 ms RTO beside
# a busy core could expire before the Ack was read: a resend by chance).
pytestmark = pytest.mark.virtual_clock

FAST = RetransmissionPolicy(initial_rto_s=0.02, min_rto_s=0.002, max_rto_s=0.05, max_tries=4)


def assert_internal_nack(reply: ReplyReceived, ep: UdpEndpoint, text: str) -> None:
    """``reply`` is Nack(INTERNAL) naming ``text``, the one handler error ``ep`` counted."""
    assert isinstance(reply.message, Nack) and reply.message.code is NackCode.INTERNAL
    assert text in reply.message.text and ep.counters["handler_errors"] == 1


@pytest.fixture
async def make():
    """Factory of endpoints on 127.0.0.1:0; every one is closed at teardown."""
    made: list[UdpEndpoint] = []

    async def _make(role: Role, **kw) -> UdpEndpoint:
        kw.setdefault("policy", FAST)
        ep = await UdpEndpoint.create("127.0.0.1", 0, role, **kw)
        made.append(ep)
        return ep

    yield _make
    for ep in made:
        await ep.close()


@pytest.fixture
def raw_socket():
    socks = []

    def _raw() -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.settimeout(2.0)
        socks.append(s)
        return s

    yield _raw
    for s in socks:
        s.close()


async def recv(sock: socket.socket, size: int = 65536) -> bytes:
    return await asyncio.to_thread(sock.recv, size)


async def until(predicate, timeout_s: float = 2.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached")
        await asyncio.sleep(0.005)


def sounder_handler(calls: list):
    async def handler(request: RequestReceived):
        calls.append(request)
        m = request.message
        assert isinstance(m, Measure)
        return Readings(m.position_index, m.measurement_index, (-60.0,) * m.n_readings, -59.5)

    return handler


async def test_request_response(make):
    emu = await make(Role.EMULATOR)
    ue = await make(Role.UE)
    calls: list[RequestReceived] = []
    emu.serve(sounder_handler(calls), {Role.UE: ue.local_address})
    reply = await ue.request(emu.local_address, Measure(4, 2, 3), peer_role=Role.EMULATOR)
    assert reply.message == Readings(4, 2, (-60.0, -60.0, -60.0), -59.5)
    assert reply.peer_role is Role.EMULATOR and reply.boot_id == emu.boot_id and reply.rtt_s >= 0
    assert len(calls) == 1 and calls[0].peer_role is Role.UE and calls[0].boot_id == ue.boot_id
    assert calls[0].txn_id == reply.txn_id
    # first contact: request for boot 0, Nack(WRONG_BOOT), the request again, the reply
    assert ue.counters["datagrams_out"] == 2 and ue.counters["datagrams_in"] == 2
    assert emu.counters["unknown_boot"] == 1 and ue.counters["boot_syncs"] == 1
    assert ue.peer_boot_ids == {Role.EMULATOR: emu.boot_id}
    assert emu.peer_boot_ids == {Role.UE: ue.boot_id}
    # the next request is one datagram each way
    await ue.request(emu.local_address, Measure(5, 0))
    assert ue.counters["datagrams_out"] == 3 and emu.counters["datagrams_out"] == 3


async def test_authenticated_request_response_and_hello(make):
    ctl = await make(Role.CONTROLLER, key=KEY, require_auth=True)
    ue = await make(Role.UE, key=KEY, require_auth=True)
    seen = []

    def handler(request):
        seen.append(request)
        return TrialReady(request.message.adaptation_id, 1, "G1_1")

    ctl.serve(handler, lambda role: ue.local_address if role is Role.UE else None)
    reply = await ue.request(ctl.local_address, Trigger(17))
    assert reply.message == TrialReady(17, 1, "G1_1") and seen[0].authenticated
    pong = await ue.ping(ctl.local_address)  # answered by the endpoint core itself
    assert pong.message == HelloReply() and pong.boot_id == ctl.boot_id and len(seen) == 1


async def test_a_plain_function_handler_is_answered_in_the_callback(make):
    emu = await make(Role.EMULATOR)
    ue = await make(Role.UE)
    tasks = []

    def handler(request):
        tasks.append(asyncio.current_task())  # None: called from the datagram callback
        m = request.message
        return Readings(m.position_index, m.measurement_index, (-50.0,))

    emu.serve(handler, {Role.UE: ue.local_address})
    reply = await ue.request(emu.local_address, Measure(3, 4, 1))
    assert reply.message == Readings(3, 4, (-50.0,)) and tasks == [None]


async def test_an_async_handler_is_answered_from_a_task(make):
    ctl = await make(Role.CONTROLLER)
    ue = await make(Role.UE)
    tasks = []

    async def handler(request):
        tasks.append(asyncio.current_task())
        await asyncio.sleep(0.01)
        return TrialReady(request.message.adaptation_id, 1)

    ctl.serve(handler, {Role.UE: ue.local_address})
    reply = await ue.request(ctl.local_address, Trigger(5))
    assert reply.message == TrialReady(5, 1) and len(tasks) == 1 and tasks[0] is not None


async def test_answer_later_replies_by_request_once_the_ris_has_acknowledged(make):
    ris = await make(Role.EMULATOR)
    ctl = await make(Role.CONTROLLER)
    ue = await make(Role.UE)
    ris.serve(lambda r: Applied.echo(r.message), {Role.CONTROLLER: ctl.local_address})

    def on_trigger(request):
        # the controller's pattern: ask the RIS, answer the UE when it has acknowledged
        fut = ctl.request(ris.local_address, Apply(request.message.adaptation_id, np.ones(8, np.uint8)))
        fut.add_done_callback(lambda f: ctl.reply(request, TrialReady(request.message.adaptation_id, 1)
                                                  if isinstance(f.result().message, Applied) else None))
        return ANSWER_LATER

    ctl.serve(on_trigger, {Role.UE: ue.local_address})
    reply = await ue.request(ctl.local_address, Trigger(9))
    assert reply.message == TrialReady(9, 1) and ris.counters["datagrams_in"] >= 1


async def test_answer_later_with_none_declines_and_the_retransmission_is_served_afresh(make):
    emu = await make(Role.EMULATOR)
    ue = await make(Role.UE)
    seen: list[RequestReceived] = []

    def lossy(request):
        seen.append(request)
        if len(seen) == 1:
            emu.reply(request, None)  # as if the first datagram had been lost
        else:
            emu.reply(request, Readings(0, 0, (-70.0,)))
        return ANSWER_LATER

    emu.serve(lossy, {Role.UE: ue.local_address})
    await ue.ping(emu.local_address)  # the boots are known: no first-contact resend below
    reply = await ue.request(emu.local_address, Measure(0, 0))
    assert reply.message == Readings(0, 0, (-70.0,))
    assert len(seen) == 2 and seen[0].txn_id == seen[1].txn_id
    assert ue.counters["retransmissions"] == 1 and ue.counters["timeouts"] == 0


async def test_duplicate_request_answered_from_cache(make, raw_socket):
    emu = await make(Role.EMULATOR)
    sock = raw_socket()
    calls: list[RequestReceived] = []
    emu.serve(sounder_handler(calls), {Role.UE: sock.getsockname()})
    head = dict(role=Role.UE, boot_id=77, txn_id=500, peer_boot_id=emu.boot_id)
    sock.sendto(encode(Measure(1, 1), seq=1, **head), emu.local_address)
    r1 = decode(await recv(sock))
    sock.sendto(encode(Measure(1, 1), seq=2, **head), emu.local_address)  # a retransmission
    r2 = decode(await recv(sock))
    assert len(calls) == 1  # executed once
    assert r1.message == r2.message and r1.txn_id == r2.txn_id == 500
    assert r2.seq == r1.seq + 1  # the same reply, sent as a new datagram
    assert emu.counters["duplicates"] == 1


async def test_duplicate_while_in_progress_is_acknowledged_and_not_resent(make):
    ris = await make(Role.EMULATOR)
    ctl = await make(Role.CONTROLLER, policy=RetransmissionPolicy(initial_rto_s=0.01, max_rto_s=0.02,
                                                                   max_tries=20))
    release = asyncio.Event()
    calls: list[RequestReceived] = []

    async def slow_apply(request):
        calls.append(request)
        await release.wait()  # the board takes its time; the controller is told so and re-asks
        return Applied.echo(request.message)

    ris.serve(slow_apply, {Role.CONTROLLER: ctl.local_address})
    fut = ctl.request(ris.local_address, Apply(3, [1, 0, 1]))
    await until(lambda: ris.counters["duplicates"] >= 2)
    release.set()
    reply = await fut
    assert len(calls) == 1
    assert reply.message.config_id == 3 and list(reply.message.states) == [1, 0, 1]
    # acknowledged within the ack delay, long before the RTO: nothing was resent for loss
    assert ctl.counters["retransmissions"] == 0 and ctl.counters["ack_waits"] == 1
    assert ctl.counters["reasks"] == ris.counters["duplicates"] >= 2 and ris.counters["acks_sent"] >= 3


async def test_timeout_after_max_tries(make):
    silent = await make(Role.EMULATOR)  # serves nobody: requests are counted and dropped
    ue = await make(Role.UE, policy=RetransmissionPolicy(initial_rto_s=0.01, max_tries=3))
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    with pytest.raises(PeerTimeout) as err:
        await ue.request(silent.local_address, Measure(0, 0))
    elapsed = loop.time() - t0
    assert isinstance(err.value, DeviceError) and err.value.addr == silent.local_address
    assert elapsed == pytest.approx(0.03, abs=1e-6)  # three waits of one RTO (the first three tries do not back off)
    await until(lambda: silent.counters["datagrams_in"] == 3)
    assert silent.counters["dropped_unknown_peer"] == 3
    assert ue.counters["timeouts"] == 1 and ue.counters["retransmissions"] == 2
    assert ue.counters["datagrams_out"] == 3


async def test_overall_timeout(make):
    silent = await make(Role.EMULATOR)
    ue = await make(Role.UE, policy=RetransmissionPolicy(initial_rto_s=0.01, max_rto_s=0.01))
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    with pytest.raises(PeerTimeout, match="0.1 s"):
        await ue.request(silent.local_address, Measure(0, 0), max_tries=1000, timeout_s=0.1)
    assert loop.time() - t0 == pytest.approx(0.1, abs=1e-6)  # the overall timeout, not a try more


async def test_persistent_request_calls_on_silent_and_fails_at_its_deadline(make):
    silent = await make(Role.EMULATOR)
    ue = await make(Role.UE, policy=RetransmissionPolicy(initial_rto_s=0.01, max_rto_s=0.02))
    waits = []
    with pytest.raises(PeerTimeout):
        await ue.request(silent.local_address, Measure(0, 0), max_tries=2, timeout_s=0.3, persist=True,
                         on_silent=waits.append)
    assert len(waits) >= 2 and waits == sorted(waits) and all(0 < w < 0.3 for w in waits)
    assert ue.counters["silences"] == len(waits) and ue.counters["timeouts"] == 1


async def test_malformed_and_unauthenticated_counted(make, raw_socket):
    ctl = await make(Role.CONTROLLER, key=KEY, require_auth=True)
    calls = []

    def handler(request):
        calls.append(request)
        return Finished(1, 0, FinishReason.ABORTED)

    sock = raw_socket()
    ctl.serve(handler, {Role.UE: sock.getsockname()})
    head = dict(role=Role.UE, boot_id=1, txn_id=1, peer_boot_id=ctl.boot_id)
    sock.sendto(b"garbage", ctl.local_address)
    sock.sendto(b"RT\x03" + bytes(30), ctl.local_address)
    sock.sendto(encode(Trigger(1), seq=1, **head), ctl.local_address)
    sock.sendto(encode(Trigger(1), seq=2, key=bytes(32), **head), ctl.local_address)
    await until(lambda: ctl.counters["datagrams_in"] == 4)
    assert ctl.counters["malformed"] == 2 and ctl.counters["unauthenticated"] == 2
    assert calls == [] and ctl.counters["datagrams_out"] == 0
    # the endpoint still works after all that
    sock.sendto(encode(Trigger(1), seq=3, key=KEY, **head), ctl.local_address)
    answer = decode(await recv(sock), key=KEY)
    assert answer.message == Finished(1, 0, FinishReason.ABORTED) and answer.authenticated


async def test_wrong_key_drops_and_times_out(make):
    ctl = await make(Role.CONTROLLER, key=KEY, require_auth=True)
    ue = await make(Role.UE, key=bytes(32), require_auth=True)
    calls = []
    ctl.serve(lambda r: calls.append(r) or TrialReady(1, 1), {Role.UE: ue.local_address})
    with pytest.raises(PeerTimeout):
        await ue.request(ctl.local_address, Trigger(1), max_tries=2)
    await until(lambda: ctl.counters["unauthenticated"] == 2)
    assert calls == []


async def test_replayed_datagram_dropped(make, raw_socket):
    ctl = await make(Role.CONTROLLER, key=KEY, require_auth=True)
    calls = []

    def handler(request):
        calls.append(request)
        return TrialReady(request.message.adaptation_id, request.message.trial + 1)

    sock = raw_socket()
    ctl.serve(handler, {Role.UE: sock.getsockname()})
    fb = encode(Feedback(1, 1, True), role=Role.UE, boot_id=10, seq=5, txn_id=9, peer_boot_id=ctl.boot_id, key=KEY)
    sock.sendto(fb, ctl.local_address)
    await recv(sock)
    sock.sendto(fb, ctl.local_address)  # byte-identical copy: replay
    old_boot = encode(Feedback(1, 1, True), role=Role.UE, boot_id=9, seq=50, txn_id=10, peer_boot_id=ctl.boot_id,
                      key=KEY)
    sock.sendto(old_boot, ctl.local_address)
    await until(lambda: ctl.counters["replayed"] == 2)
    assert len(calls) == 1 and ctl.counters["duplicates"] == 0


async def test_unknown_peer_dropped_not_answered(make):
    emu = await make(Role.EMULATOR)
    tool = await make(Role.TOOL)
    calls = []
    emu.serve(sounder_handler(calls), {Role.UE: ("127.0.0.1", 9)})  # no address for TOOL
    with pytest.raises(PeerTimeout):
        await tool.request(emu.local_address, Measure(0, 0), max_tries=2)
    await until(lambda: emu.counters["dropped_unknown_peer"] == 2)
    assert calls == [] and emu.counters["datagrams_out"] == 0


async def test_reply_goes_to_configured_address_not_source(make, raw_socket):
    emu = await make(Role.EMULATOR)
    configured = raw_socket()
    source = raw_socket()
    emu.serve(sounder_handler([]), {Role.UE: configured.getsockname()})
    request = encode(Measure(0, 0), role=Role.UE, boot_id=3, seq=1, txn_id=4, peer_boot_id=emu.boot_id)
    source.sendto(request, emu.local_address)
    dg = decode(await recv(configured))
    assert dg.txn_id == 4 and isinstance(dg.message, Readings)
    source.settimeout(0.05)
    with pytest.raises(socket.timeout):
        source.recv(9000)


async def test_peer_restart_detected(make, raw_socket):
    restarts: list[tuple[Role, int]] = []
    ctl = await make(Role.CONTROLLER, key=KEY, on_peer_restart=lambda r, b: restarts.append((r, b)))
    sock = raw_socket()
    ctl.serve(lambda r: TrialReady(r.message.adaptation_id, 1), {Role.UE: sock.getsockname()})
    for boot, seq in ((100, 1), (100, 2), (250, 1)):
        trigger = encode(Trigger(seq), role=Role.UE, boot_id=boot, seq=seq, txn_id=seq, peer_boot_id=ctl.boot_id,
                         key=KEY)
        sock.sendto(trigger, ctl.local_address)
        assert isinstance(decode(await recv(sock), key=KEY).message, TrialReady)
    assert restarts == [(Role.UE, 250)]
    assert ctl.peer_boot_ids[Role.UE] == 250 and ctl.counters["peer_restarts"] == 1


@pytest.mark.parametrize("kind", ["async", "plain"])
async def test_handler_exception_becomes_internal_nack_counted_once(make, kind):
    ctl = await make(Role.CONTROLLER)
    ue = await make(Role.UE)

    async def broken_async(request):
        raise RuntimeError("boom")

    def broken_plain(request):
        raise RuntimeError("boom")

    ctl.serve(broken_async if kind == "async" else broken_plain, {Role.UE: ue.local_address})
    reply = await ue.request(ctl.local_address, Trigger(1))
    assert_internal_nack(reply, ctl, "boom")


@pytest.mark.parametrize("kind", ["async", "plain"])
async def test_wrong_reply_type_from_handler_becomes_nack(make, kind):
    ctl = await make(Role.CONTROLLER)
    ue = await make(Role.UE)

    async def confused_async(request):
        return Readings(0, 0, (1.0,))  # cannot answer a Trigger

    ctl.serve(confused_async if kind == "async" else (lambda r: "not a message"), {Role.UE: ue.local_address})
    reply = await ue.request(ctl.local_address, Trigger(1))
    assert_internal_nack(reply, ctl, "bad reply type")


async def test_request_validation(make):
    ue = await make(Role.UE)
    with pytest.raises(ValueError):
        ue.request(("127.0.0.1", 9), Readings(0, 0, (1.0,)))  # a reply, not a request
    with pytest.raises(ProtocolError):
        ue.request(("127.0.0.1", 9), Apply(1, np.zeros(60000, dtype=np.uint8), 4))
    assert ue.counters["datagrams_out"] == 0 and ue.core.pending() == 0


async def test_close_fails_pending_requests_and_cancels_handler_tasks(make):
    silent = await make(Role.EMULATOR)
    ctl = await make(Role.CONTROLLER)
    ue = await UdpEndpoint.create("127.0.0.1", 0, Role.UE, policy=RetransmissionPolicy(initial_rto_s=0.5))
    outcome = []

    async def handler(request):
        try:
            await asyncio.Event().wait()  # e.g. a device that never answers
        except asyncio.CancelledError:
            outcome.append("cancelled")
            raise

    ctl.serve(handler, {Role.UE: ue.local_address})
    to_ctl = ue.request(ctl.local_address, Trigger(1))
    to_silent = ue.request(silent.local_address, Measure(0, 0))
    await until(lambda: outcome == [] and ctl.counters["datagrams_in"] >= 2 and len(ctl._tasks) == 1)
    await ctl.close()
    assert outcome == ["cancelled"] and not ctl._tasks and ctl.closed
    await ue.close()
    for fut in (to_ctl, to_silent):
        with pytest.raises(EndpointClosed):
            await fut
    with pytest.raises(EndpointClosed):
        ue.request(silent.local_address, Measure(0, 0))
    assert ue.core.pending() == 0


async def test_cancelling_a_request_cancels_its_transaction(make):
    silent = await make(Role.EMULATOR)
    ue = await make(Role.UE, policy=RetransmissionPolicy(initial_rto_s=0.02, max_rto_s=0.02, max_tries=50))
    fut = ue.request(silent.local_address, Measure(0, 0))
    await until(lambda: ue.counters["datagrams_out"] >= 2)
    fut.cancel()
    await asyncio.sleep(0)
    assert ue.core.pending() == 0 and ue.core.get_timer() is None
    sent = ue.counters["datagrams_out"]
    await asyncio.sleep(0.1)
    assert ue.counters["datagrams_out"] == sent  # no more retransmissions
    assert ue.counters["timeouts"] == 0


async def test_port_in_use_raises_oserror(make):
    ep = await make(Role.EMULATOR)
    host, port = ep.local_address
    with pytest.raises(OSError):
        await UdpEndpoint.create(host, port, Role.EMULATOR)


async def test_concurrent_requests_share_one_endpoint(make):
    emu = await make(Role.EMULATOR)
    ue = await make(Role.UE)
    calls: list[RequestReceived] = []
    emu.serve(sounder_handler(calls), {Role.UE: ue.local_address})
    replies = await asyncio.gather(*(ue.request(emu.local_address, Measure(i, i)) for i in range(20)))
    assert [r.message.position_index for r in replies] == list(range(20))
    assert len({r.txn_id for r in replies}) == 20 and len(calls) == 20


async def test_notification_reaches_a_monitor_that_said_hello(make):
    ctl = await make(Role.CONTROLLER)
    mon = await make(Role.MONITOR)
    got = []
    mon.on_notification = got.append
    ctl.serve(lambda r: None, {Role.MONITOR: mon.local_address})
    await mon.ping(ctl.local_address)
    ctl.notify(mon.local_address, Telemetry({"trial": 2}))
    await until(lambda: got)
    assert got[0].message.json == {"trial": 2} and got[0].peer_role is Role.CONTROLLER
    await asyncio.sleep(0.02)
    assert ctl.counters["datagrams_in"] == 1  # the Hello only: a notification is never answered


async def test_oversized_datagram_is_malformed_and_a_maximal_one_is_served(make, raw_socket):
    emu = await make(Role.EMULATOR)
    sock = raw_socket()
    emu.serve(lambda r: Applied.echo(r.message), {Role.CONTROLLER: sock.getsockname()})
    biggest = encode(Apply(1, np.ones(2 * (MAX_DATAGRAM - HEADER_SIZE - 7), np.uint8) * 3, 4), role=Role.CONTROLLER, boot_id=77, seq=1, txn_id=9,
                     peer_boot_id=emu.boot_id)
    assert len(biggest) == MAX_DATAGRAM
    sock.sendto(b"\x00" * (MAX_DATAGRAM + 1), emu.local_address)
    sock.sendto(biggest, emu.local_address)
    answer = decode(await recv(sock))
    assert isinstance(answer.message, Applied) and answer.message.n_elements == 2 * (MAX_DATAGRAM - HEADER_SIZE - 7)
    assert np.all(answer.message.states == 3) and emu.counters["malformed"] == 1


async def test_largest_readings_reply_arrives_whole(make):
    emu = await make(Role.EMULATOR, key=KEY)
    ue = await make(Role.UE, key=KEY)
    emu.serve(lambda r: Readings(0, 0, (-70.0,) * MAX_READINGS), {Role.UE: ue.local_address})
    reply = await ue.request(emu.local_address, Measure(1, 2, MAX_READINGS))
    assert reply.message.readings_dbm == (-70.0,) * MAX_READINGS


async def test_a_handler_that_knows_its_service_time_acknowledges_at_once(make):
    ris = await make(Role.EMULATOR, policy=RetransmissionPolicy(ack_delay_s=10.0))  # no automatic Ack
    ctl = await make(Role.CONTROLLER, policy=RetransmissionPolicy(initial_rto_s=0.01, max_rto_s=0.02, max_tries=20))
    loop = asyncio.get_running_loop()

    def board(request):
        # the board needs 80 ms: reply then, and tell the controller so now
        loop.call_later(0.08, ris.reply, request, Applied.echo(request.message))
        assert ris.acknowledge(request, 0.08)
        return ANSWER_LATER

    ris.serve(board, {Role.CONTROLLER: ctl.local_address})
    reply = await ctl.request(ris.local_address, Apply(3, [1, 0, 1]))
    assert reply.message.config_id == 3 and reply.rtt_s == pytest.approx(0.08, abs=1e-6)
    assert ctl.counters["ack_waits"] == 1 and ris.counters["acks_sent"] >= 1
    assert ctl.counters["retransmissions"] == 0 and ris.counters["duplicates"] == ctl.counters["reasks"]


async def test_two_ue_instances_are_served_each_at_its_own_address(make):
    # authenticated, so each datagram passes a replay window: per (role, instance), the newer boot
    # of UE 1 neither locks out UE 0 (older boot) nor looks like UE 0 restarting
    emu = await make(Role.EMULATOR, key=KEY)
    ue0 = await make(Role.UE, key=KEY)
    ue1 = await make(Role.UE, key=KEY, instance=1, boot_id=ue0.boot_id + 1000)
    calls: list[RequestReceived] = []
    emu.serve(sounder_handler(calls), {Role.UE: ue0.local_address, (Role.UE, 1): ue1.local_address})
    r0 = await ue0.request(emu.local_address, Measure(1, 1))
    r1 = await ue1.request(emu.local_address, Measure(2, 1))
    assert r0.message.position_index == 1 and r1.message.position_index == 2
    assert await ue0.request(emu.local_address, Measure(3, 1))  # UE 0 still served after UE 1's newer boot
    assert sorted(c.instance for c in calls) == [0, 0, 1] and all(c.authenticated for c in calls)
    assert emu.counters["replayed"] == 0 and emu.counters["peer_restarts"] == 0
