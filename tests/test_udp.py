"""asyncio UDP endpoint on 127.0.0.1 with ephemeral ports."""

from __future__ import annotations

import asyncio
import socket
import time

import numpy as np
import pytest

from ris_core.errors import DeviceError, ProtocolError
from ris_core.protocol import (
    Applied,
    Apply,
    Datagram,
    Feedback,
    Finished,
    FinishReason,
    HelloReply,
    Measure,
    Nack,
    NackCode,
    Readings,
    Role,
    TrialReady,
    Trigger,
    decode,
    encode,
)
from ris_core.udp import EndpointClosed, PeerTimeout, UdpEndpoint

KEY = bytes(range(32))
FAST = dict(rto_s=0.02, max_tries=4, max_rto_s=0.05)


def assert_internal_nack(dg, ep, text: str) -> None:
    """``dg`` answers with Nack(INTERNAL) naming ``text``, the one handler error ``ep`` counted."""
    assert isinstance(dg.message, Nack) and dg.message.code is NackCode.INTERNAL
    assert text in dg.message.text and ep.counters["handler_errors"] == 1


@pytest.fixture
async def make():
    """Factory of endpoints on 127.0.0.1:0; every one is closed at teardown."""
    made: list[UdpEndpoint] = []

    async def _make(role: Role, **kw) -> UdpEndpoint:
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


async def until(predicate, timeout_s: float = 2.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached")
        await asyncio.sleep(0.005)


def sounder_handler(calls: list):
    async def handler(dg: Datagram, addr):
        calls.append(dg)
        m = dg.message
        assert isinstance(m, Measure)
        return Readings(m.position_index, m.measurement_index, (-60.0,) * m.n_readings, -59.5)

    return handler


async def test_request_response(make):
    emu = await make(Role.EMULATOR)
    ue = await make(Role.UE)
    calls: list[Datagram] = []
    emu.serve(sounder_handler(calls), {Role.UE: ue.local_address})
    dg = await ue.request(emu.local_address, Measure(4, 2, 3), peer_role=Role.EMULATOR, **FAST)
    assert dg.message == Readings(4, 2, (-60.0, -60.0, -60.0), -59.5)
    assert dg.sender_role is Role.EMULATOR and dg.boot_id == emu.boot_id
    assert len(calls) == 1 and calls[0].sender_role is Role.UE
    assert ue.counters["datagrams_out"] == 1 and ue.counters["datagrams_in"] == 1
    assert emu.counters["datagrams_in"] == 1 and emu.counters["datagrams_out"] == 1
    assert ue.peer_boot_ids == {Role.EMULATOR: emu.boot_id}
    assert emu.peer_boot_ids == {Role.UE: ue.boot_id}


async def test_authenticated_request_response_and_hello(make):
    ctl = await make(Role.CONTROLLER, key=KEY, require_auth=True)
    ue = await make(Role.UE, key=KEY, require_auth=True)

    async def handler(dg, addr):
        return TrialReady(dg.message.adaptation_id, 1, "G1_1")

    ctl.serve(handler, lambda role: ue.local_address if role is Role.UE else None)
    dg = await ue.request(ctl.local_address, Trigger(17), **FAST)
    assert dg.authenticated and dg.message == TrialReady(17, 1, "G1_1")
    pong = await ue.ping(ctl.local_address, **FAST)  # answered by the endpoint itself
    assert pong.message == HelloReply() and pong.boot_id == ctl.boot_id


async def test_retransmission_when_first_copy_is_ignored(make):
    emu = await make(Role.EMULATOR)
    ue = await make(Role.UE)
    seen: list[Datagram] = []

    async def lossy(dg, addr):
        seen.append(dg)
        if len(seen) == 1:
            return None  # as if the first datagram had been lost
        return Readings(0, 0, (-70.0,))

    emu.serve(lossy, {Role.UE: ue.local_address})
    dg = await ue.request(emu.local_address, Measure(0, 0), **FAST)
    assert dg.message == Readings(0, 0, (-70.0,))
    assert len(seen) == 2
    assert seen[0].txn_id == seen[1].txn_id and seen[1].seq > seen[0].seq  # same txn, new seq
    assert ue.counters["retransmissions"] == 1 and ue.counters["timeouts"] == 0


async def test_duplicate_request_answered_from_cache(make, raw_socket):
    emu = await make(Role.EMULATOR)
    sock = raw_socket()
    calls: list[Datagram] = []
    emu.serve(sounder_handler(calls), {Role.UE: sock.getsockname()})
    first = encode(Measure(1, 1), role=Role.UE, boot_id=77, seq=1, txn_id=500)
    again = encode(Measure(1, 1), role=Role.UE, boot_id=77, seq=2, txn_id=500)  # retransmission
    sock.sendto(first, emu.local_address)
    r1 = decode(await asyncio.to_thread(sock.recv, 9000))
    sock.sendto(again, emu.local_address)
    r2 = decode(await asyncio.to_thread(sock.recv, 9000))
    assert len(calls) == 1  # executed once
    assert r1.message == r2.message and r1.txn_id == r2.txn_id == 500
    assert r2.seq == r1.seq + 1  # the same reply, sent as a new datagram
    assert emu.counters["duplicates"] == 1


async def test_duplicate_while_in_progress_is_dropped(make):
    ris = await make(Role.EMULATOR)
    ctl = await make(Role.CONTROLLER)
    release = asyncio.Event()
    calls: list[Datagram] = []

    async def slow_apply(dg, addr):
        calls.append(dg)
        await release.wait()  # the board takes its time; the controller retransmits meanwhile
        m = dg.message
        return Applied(m.config_id, m.states, m.bits_per_element)

    ris.serve(slow_apply, {Role.CONTROLLER: ctl.local_address})
    task = asyncio.create_task(
        ctl.request(
            ris.local_address, Apply(3, [1, 0, 1]), rto_s=0.01, max_tries=20, max_rto_s=0.02
        )
    )
    await until(lambda: ris.counters["duplicates"] >= 2)
    release.set()
    dg = await task
    assert len(calls) == 1
    assert dg.message.config_id == 3 and list(dg.message.states) == [1, 0, 1]
    assert ctl.counters["retransmissions"] >= 2


async def test_timeout_after_max_tries(make):
    silent = await make(Role.EMULATOR)  # never serves: requests are counted and dropped
    ue = await make(Role.UE)
    t0 = time.monotonic()
    with pytest.raises(PeerTimeout) as err:
        await ue.request(silent.local_address, Measure(0, 0), rto_s=0.01, max_tries=3, backoff=2.0)
    elapsed = time.monotonic() - t0
    assert isinstance(err.value, DeviceError) and err.value.addr == silent.local_address
    assert 0.06 <= elapsed < 1.0  # 0.01 + 0.02 + 0.04 after the first send
    await until(lambda: silent.counters["datagrams_in"] == 3)
    assert silent.counters["unhandled"] == 3
    assert ue.counters["timeouts"] == 1 and ue.counters["retransmissions"] == 2
    assert ue.counters["datagrams_out"] == 3


async def test_overall_timeout(make):
    silent = await make(Role.EMULATOR)
    ue = await make(Role.UE)
    t0 = time.monotonic()
    with pytest.raises(PeerTimeout):
        await ue.request(
            silent.local_address,
            Measure(0, 0),
            rto_s=0.01,
            max_tries=1000,
            backoff=1.0,
            timeout_s=0.1,
        )
    assert time.monotonic() - t0 < 0.5


async def test_malformed_and_unauthenticated_counted(make, raw_socket):
    ctl = await make(Role.CONTROLLER, key=KEY, require_auth=True)
    calls = []

    async def handler(dg, addr):
        calls.append(dg)
        return Finished(1, 0, FinishReason.ABORTED)

    sock = raw_socket()
    ctl.serve(handler, {Role.UE: sock.getsockname()})
    sock.sendto(b"garbage", ctl.local_address)
    sock.sendto(b"RT\x01" + bytes(30), ctl.local_address)
    sock.sendto(encode(Trigger(1), role=Role.UE, boot_id=1, seq=1, txn_id=1), ctl.local_address)
    wrong_key = encode(Trigger(1), role=Role.UE, boot_id=1, seq=2, txn_id=1, key=bytes(32))
    sock.sendto(wrong_key, ctl.local_address)
    await until(lambda: ctl.counters["datagrams_in"] == 4)
    assert ctl.counters["malformed"] == 2 and ctl.counters["unauthenticated"] == 2
    assert calls == [] and ctl.counters["datagrams_out"] == 0
    # the endpoint still works after all that
    good = encode(Trigger(1), role=Role.UE, boot_id=1, seq=3, txn_id=1, key=KEY)
    sock.sendto(good, ctl.local_address)
    answer = decode(await asyncio.to_thread(sock.recv, 9000), key=KEY)
    assert answer.message == Finished(1, 0, FinishReason.ABORTED)


async def test_wrong_key_drops_and_times_out(make):
    ctl = await make(Role.CONTROLLER, key=KEY, require_auth=True)
    ue = await make(Role.UE, key=bytes(32), require_auth=True)
    calls = []

    async def handler(dg, addr):
        calls.append(dg)
        return TrialReady(1, 1)

    ctl.serve(handler, {Role.UE: ue.local_address})
    with pytest.raises(PeerTimeout):
        await ue.request(ctl.local_address, Trigger(1), rto_s=0.01, max_tries=2)
    await until(lambda: ctl.counters["unauthenticated"] == 2)
    assert calls == []


async def test_replayed_datagram_dropped(make, raw_socket):
    ctl = await make(Role.CONTROLLER, key=KEY, require_auth=True)
    calls = []

    async def handler(dg, addr):
        calls.append(dg)
        return TrialReady(dg.message.adaptation_id, dg.message.trial + 1)

    sock = raw_socket()
    ctl.serve(handler, {Role.UE: sock.getsockname()})
    fb = encode(Feedback(1, 1, True), role=Role.UE, boot_id=10, seq=5, txn_id=9, key=KEY)
    sock.sendto(fb, ctl.local_address)
    await asyncio.to_thread(sock.recv, 9000)
    sock.sendto(fb, ctl.local_address)  # byte-identical copy: replay
    old_boot = encode(Feedback(1, 1, True), role=Role.UE, boot_id=9, seq=50, txn_id=10, key=KEY)
    sock.sendto(old_boot, ctl.local_address)
    await until(lambda: ctl.counters["replayed"] == 2)
    assert len(calls) == 1 and ctl.counters["duplicates"] == 0


async def test_unknown_peer_dropped_not_answered(make):
    emu = await make(Role.EMULATOR)
    tool = await make(Role.TOOL)
    calls = []
    emu.serve(sounder_handler(calls), {Role.UE: ("127.0.0.1", 9)})  # no address for TOOL
    with pytest.raises(PeerTimeout):
        await tool.request(emu.local_address, Measure(0, 0), rto_s=0.01, max_tries=2)
    await until(lambda: emu.counters["dropped_unknown_peer"] == 2)
    assert calls == [] and emu.counters["datagrams_out"] == 0


async def test_reply_goes_to_configured_address_not_source(make, raw_socket):
    emu = await make(Role.EMULATOR)
    configured = raw_socket()
    source = raw_socket()
    emu.serve(sounder_handler([]), {Role.UE: configured.getsockname()})
    request = encode(Measure(0, 0), role=Role.UE, boot_id=3, seq=1, txn_id=4)
    source.sendto(request, emu.local_address)
    dg = decode(await asyncio.to_thread(configured.recv, 9000))
    assert dg.txn_id == 4
    source.settimeout(0.05)
    with pytest.raises(socket.timeout):
        source.recv(9000)


async def test_peer_restart_detected(make, raw_socket):
    restarts: list[tuple[Role, int]] = []
    ctl = await make(Role.CONTROLLER, key=KEY, on_peer_restart=lambda r, b: restarts.append((r, b)))
    sock = raw_socket()

    async def handler(dg, addr):
        return TrialReady(dg.message.adaptation_id, 1)

    ctl.serve(handler, {Role.UE: sock.getsockname()})
    for boot, seq in ((100, 1), (100, 2), (250, 1)):
        trigger = encode(Trigger(seq), role=Role.UE, boot_id=boot, seq=seq, txn_id=seq, key=KEY)
        sock.sendto(trigger, ctl.local_address)
        await asyncio.to_thread(sock.recv, 9000)
    assert restarts == [(Role.UE, 250)]
    assert ctl.peer_boot_ids[Role.UE] == 250 and ctl.counters["peer_restarts"] == 1


async def test_handler_exception_becomes_internal_nack(make):
    ctl = await make(Role.CONTROLLER)
    ue = await make(Role.UE)

    async def broken(dg, addr):
        raise RuntimeError("boom")

    ctl.serve(broken, {Role.UE: ue.local_address})
    dg = await ue.request(ctl.local_address, Trigger(1), **FAST)
    assert_internal_nack(dg, ctl, "boom")


async def test_wrong_reply_type_from_handler_becomes_nack(make):
    ctl = await make(Role.CONTROLLER)
    ue = await make(Role.UE)

    async def confused(dg, addr):
        return Readings(0, 0, (1.0,))  # cannot answer a Trigger

    ctl.serve(confused, {Role.UE: ue.local_address})
    dg = await ue.request(ctl.local_address, Trigger(1), **FAST)
    assert isinstance(dg.message, Nack) and dg.message.code is NackCode.INTERNAL


async def test_request_validation(make):
    ue = await make(Role.UE)
    with pytest.raises(ValueError):
        await ue.request(("127.0.0.1", 9), Readings(0, 0, (1.0,)))  # a reply, not a request
    with pytest.raises(ProtocolError):
        await ue.request(("127.0.0.1", 9), Apply(1, np.zeros(60000, dtype=np.uint8), 4))
    assert ue.counters["datagrams_out"] == 0


async def test_close_fails_pending_requests(make):
    silent = await make(Role.EMULATOR)
    ue = await UdpEndpoint.create("127.0.0.1", 0, Role.UE)
    task = asyncio.create_task(ue.request(silent.local_address, Measure(0, 0), rto_s=0.5))
    await until(lambda: ue.counters["datagrams_out"] == 1)
    await ue.close()
    with pytest.raises(EndpointClosed):
        await task
    with pytest.raises(EndpointClosed):
        await ue.request(silent.local_address, Measure(0, 0))


async def test_cancelled_request_is_forgotten(make):
    silent = await make(Role.EMULATOR)
    ue = await make(Role.UE)
    pending = ue.request(silent.local_address, Measure(0, 0), rto_s=0.02, max_tries=50)
    task = asyncio.create_task(pending)
    await until(lambda: ue.counters["datagrams_out"] >= 2)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    sent = ue.counters["datagrams_out"]
    await asyncio.sleep(0.1)
    assert ue.counters["datagrams_out"] == sent  # no more retransmissions
    assert len(ue._table) == 0 and ue._timer is None


async def test_port_in_use_raises_oserror(make):
    ep = await make(Role.EMULATOR)
    host, port = ep.local_address
    with pytest.raises(OSError):
        await UdpEndpoint.create(host, port, Role.EMULATOR)


async def test_concurrent_requests_share_one_endpoint(make):
    emu = await make(Role.EMULATOR)
    ue = await make(Role.UE)
    calls: list[Datagram] = []
    emu.serve(sounder_handler(calls), {Role.UE: ue.local_address})
    requests = (ue.request(emu.local_address, Measure(i, i), **FAST) for i in range(20))
    replies = await asyncio.gather(*requests)
    assert [r.message.position_index for r in replies] == list(range(20))
    assert len({r.txn_id for r in replies}) == 20


# --- how handlers run: at once, on a reply of their own without a task, otherwise in a task ----


async def test_a_plain_function_handler_is_answered_without_a_task(make):
    emu = await make(Role.EMULATOR)
    ue = await make(Role.UE)
    emu.serve(lambda dg, addr: Readings(dg.message.position_index, dg.message.measurement_index, (-50.0,)),
              {Role.UE: ue.local_address})
    dg = await ue.request(emu.local_address, Measure(3, 4, 1), **FAST)
    assert dg.message == Readings(3, 4, (-50.0,)) and not emu._tasks and not emu._inline


async def test_a_handler_waiting_on_its_own_request_resumes_without_a_task_and_its_failure_is_a_nack(make):
    ris = await make(Role.EMULATOR)
    ctl = await make(Role.CONTROLLER)
    ue = await make(Role.UE)
    ris.serve(lambda dg, addr: Applied(dg.message.config_id, dg.message.states), {Role.CONTROLLER: ctl.local_address})
    seen = []

    async def handler(dg, addr):
        reply = await ctl.request(ris.local_address, Apply(dg.message.adaptation_id, np.zeros(8, np.uint8)), **FAST)
        seen.append((type(reply.message).__name__, asyncio.current_task()))
        if dg.message.adaptation_id == 2:
            raise RuntimeError("after the RIS answered")
        return TrialReady(dg.message.adaptation_id, 1)

    ctl.serve(handler, {Role.UE: ue.local_address})
    dg = await ue.request(ctl.local_address, Trigger(1), **FAST)
    assert dg.message == TrialReady(1, 1)
    # it resumed in the callback that read Applied: no task was running it
    assert seen == [("Applied", None)] and not ctl._tasks and not ctl._inline
    dg = await ue.request(ctl.local_address, Trigger(2), **FAST)
    assert_internal_nack(dg, ctl, "after the RIS answered")


async def test_a_handler_waiting_on_anything_else_goes_on_in_a_task(make):
    ctl = await make(Role.CONTROLLER)
    ue = await make(Role.UE)
    lock = asyncio.Lock()
    tasks = []

    async def handler(dg, addr):
        async with lock:  # held below: the handler suspends on the lock's future
            tasks.append(asyncio.current_task())
            await asyncio.sleep(0)
        return TrialReady(dg.message.adaptation_id, 1)

    ctl.serve(handler, {Role.UE: ue.local_address})
    await lock.acquire()
    asyncio.get_running_loop().call_later(0.05, lock.release)
    dg = await ue.request(ctl.local_address, Trigger(5), **FAST)
    assert dg.message == TrialReady(5, 1) and tasks and tasks[0] is not None


async def test_close_cancels_a_handler_waiting_on_a_reply(make):
    ctl = await make(Role.CONTROLLER)
    silent_ris = await make(Role.EMULATOR)  # bound, never answers
    ue = await make(Role.UE)
    outcome = []

    async def handler(dg, addr):
        try:
            await ctl.request(silent_ris.local_address, Apply(1, np.zeros(8, np.uint8)), rto_s=1.0, max_tries=2)
        except asyncio.CancelledError:
            outcome.append("cancelled")
            raise
        return TrialReady(1, 1)

    ctl.serve(handler, {Role.UE: ue.local_address})
    pending = asyncio.ensure_future(ue.request(ctl.local_address, Trigger(1), rto_s=1.0, max_tries=2))
    for _ in range(100):
        if ctl._inline:
            break
        await asyncio.sleep(0.01)
    assert len(ctl._inline) == 1
    await ctl.close()
    assert outcome == ["cancelled"] and not ctl._inline and len(ctl._table) == 0
    pending.cancel()
    await asyncio.gather(pending, return_exceptions=True)


async def test_reads_with_a_buffer_one_byte_over_the_largest_datagram(make, raw_socket):
    """The endpoint reads with RECEIVE_SIZE, not asyncio's 256 KiB (an mmap per read in some
    processes): a datagram of MAX_DATAGRAM bytes still arrives whole, a longer one is cut to
    MAX_DATAGRAM + 1 bytes and dropped as malformed, and the endpoint goes on serving."""
    from ris_core.protocol import MAX_DATAGRAM, MAX_READINGS
    from ris_core.udp import RECEIVE_SIZE

    assert RECEIVE_SIZE == MAX_DATAGRAM + 1
    emu = await make(Role.EMULATOR)
    if hasattr(emu._transport, "max_size"):  # asyncio's selector transport (not uvloop's)
        assert emu._transport.max_size == RECEIVE_SIZE
    sock = raw_socket()
    emu.serve(lambda dg, addr: Readings(0, 0, (-70.0,) * MAX_READINGS), {Role.UE: sock.getsockname()})
    sock.sendto(b"\x00" * (MAX_DATAGRAM + 500), emu.local_address)
    sock.sendto(encode(Measure(1, 1, MAX_READINGS), role=Role.UE, boot_id=77, seq=1, txn_id=9), emu.local_address)
    data = await asyncio.to_thread(sock.recv, 65536)
    assert decode(data).message.readings_dbm == (-70.0,) * MAX_READINGS
    assert emu.counters["malformed"] == 1
    # the largest reply the protocol allows is read whole by an endpoint too
    ue = await make(Role.UE)
    emu.serve(lambda dg, addr: Readings(0, 0, (-70.0,) * MAX_READINGS), {Role.UE: ue.local_address})
    reply = await ue.request(emu.local_address, Measure(1, 2, MAX_READINGS), **FAST)
    assert len(reply.message.readings_dbm) == MAX_READINGS
