"""UdpEndpoint.serve_raw: requests served from their bytes, and every case left to the general path."""

from __future__ import annotations

import asyncio
import socket

import pytest

from ris_core.protocol import (
    HEADER_SIZE, Measure, MsgType, Nack, NackCode, Readings, Role, decode, encode,
)
from ris_core.udp import UdpEndpoint

KEY = bytes(range(32))
READINGS = (-61.0, -62.5)


class Server:
    """An endpoint serving Measure through a raw handler and a general handler, counting both."""

    def __init__(self, ep: UdpEndpoint, raw_result=None) -> None:
        self.ep = ep
        self.raw_calls: list[tuple[Role, bytes]] = []
        self.general_calls: list = []
        self.raw_result = raw_result  # None: answer; a callable: what the raw handler does instead

    def raw(self, role, payload):
        self.raw_calls.append((role, payload))
        if self.raw_result is not None:
            return self.raw_result(role, payload)
        m = Measure.decode_payload(payload)
        return MsgType.READINGS, Readings.pack_payload(m.position_index, m.measurement_index, READINGS, -60.0)

    def general(self, dg, addr):
        self.general_calls.append(dg)
        m = dg.message
        return Readings(m.position_index, m.measurement_index, READINGS, -60.0)


@pytest.fixture
async def server():
    eps: list[UdpEndpoint] = []
    socks: list[socket.socket] = []

    async def _make(*, raw_result=None, key=None, client_role=Role.UE):
        client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        client.bind(("127.0.0.1", 0))
        client.setblocking(False)
        socks.append(client)
        ep = await UdpEndpoint.create("127.0.0.1", 0, Role.EMULATOR, key=key)
        eps.append(ep)
        s = Server(ep, raw_result)
        ep.serve(s.general, {client_role: client.getsockname()})
        ep.serve_raw(MsgType.MEASURE, s.raw)
        return s, client

    yield _make
    for ep in eps:
        await ep.close()
    for c in socks:
        c.close()


async def ask(client: socket.socket, ep: UdpEndpoint, msg, *, txn_id: int, seq: int, boot_id: int = 9,
              role: Role = Role.UE, key=None, data: bytes | None = None):
    """Send one request (or ``data``) and return the decoded reply, or None after 0.3 s."""
    loop = asyncio.get_running_loop()
    if data is None:
        data = encode(msg, role=role, boot_id=boot_id, seq=seq, txn_id=txn_id, key=key)
    await loop.sock_sendto(client, data, ep.local_address)
    try:
        reply = await asyncio.wait_for(loop.sock_recv(client, 9000), 0.3)
    except asyncio.TimeoutError:
        return None
    return decode(reply, key=key)


async def test_a_known_peers_request_is_served_raw_and_cached(server):
    s, client = await server()
    # the first datagram of a peer boot takes the general path, which learns the boot
    first = await ask(client, s.ep, Measure(1, 1, 2), txn_id=1, seq=1)
    assert len(s.general_calls) == 1 and s.raw_calls == [] and type(first.message) is Readings
    reply = await ask(client, s.ep, Measure(1, 2, 2), txn_id=2, seq=2)
    assert len(s.raw_calls) == 1 and len(s.general_calls) == 1
    assert reply.message == Readings(1, 2, READINGS, -60.0) and reply.txn_id == 2
    assert reply.sender_role is Role.EMULATOR and reply.boot_id == s.ep.boot_id
    # a retransmission is answered from the reply cache: neither handler runs again
    again = await ask(client, s.ep, Measure(1, 2, 2), txn_id=2, seq=3)
    assert again.message == reply.message and again.seq > reply.seq
    assert len(s.raw_calls) == 1 and len(s.general_calls) == 1
    assert s.ep.counters["duplicates"] == 1 and s.ep.counters["datagrams_out"] == 3


async def test_a_raw_handler_that_declines_leaves_the_request_to_the_general_handler(server):
    s, client = await server(raw_result=lambda role, payload: None)
    await ask(client, s.ep, Measure(1, 1, 2), txn_id=1, seq=1)
    reply = await ask(client, s.ep, Measure(1, 2, 2), txn_id=2, seq=2)
    assert len(s.raw_calls) == 1 and len(s.general_calls) == 2
    assert reply.message == Readings(1, 2, READINGS, -60.0)


async def test_what_the_general_path_must_see_never_reaches_the_raw_handler(server):
    s, client = await server()
    await ask(client, s.ep, Measure(1, 1, 2), txn_id=1, seq=1)
    # a restarted peer (a new boot): the general path tracks the boot and serves it
    await ask(client, s.ep, Measure(1, 2, 2), txn_id=1, seq=1, boot_id=10)
    assert s.ep.counters["peer_restarts"] == 1 and len(s.general_calls) == 2
    # a bad frame: counted as malformed, and nobody answers
    good = encode(Measure(1, 3, 2), role=Role.UE, boot_id=10, seq=2, txn_id=2)
    assert await ask(client, s.ep, None, txn_id=0, seq=0, data=good + b"\0") is None
    # a role with no configured address: dropped and counted by the general path
    assert await ask(client, s.ep, Measure(1, 4, 2), txn_id=3, seq=3, role=Role.TOOL) is None
    assert s.ep.counters["dropped_unknown_peer"] == 1
    assert s.raw_calls == [] and s.ep.counters["malformed"] == 1
    # a good frame whose payload does not decode: the raw handler's ProtocolError sends it to the
    # general path, which counts it as malformed and answers nothing
    short = good[:HEADER_SIZE - 2] + (7).to_bytes(2, "big") + good[HEADER_SIZE:HEADER_SIZE + 7]
    assert await ask(client, s.ep, None, txn_id=0, seq=0, data=short) is None
    assert len(s.raw_calls) == 1 and s.ep.counters["malformed"] == 2 and len(s.general_calls) == 2


async def test_no_raw_serving_with_a_key_or_a_datagram_watcher(server):
    s, client = await server(key=KEY)
    for i in range(1, 4):
        reply = await ask(client, s.ep, Measure(1, i, 2), txn_id=i, seq=i, key=KEY)
        assert reply.authenticated and type(reply.message) is Readings
    assert s.raw_calls == [] and len(s.general_calls) == 3
    s, client = await server()
    seen = []
    s.ep.on_peer_datagram = seen.append
    for i in range(1, 4):
        await ask(client, s.ep, Measure(1, i, 2), txn_id=i, seq=i)
    assert s.raw_calls == [] and len(seen) == 3


async def test_a_raw_handler_that_fails_or_answers_wrongly_gets_a_nack(server):
    def fails(role, payload):
        raise RuntimeError("sounder on fire")

    s, client = await server(raw_result=fails)
    await ask(client, s.ep, Measure(1, 1, 2), txn_id=1, seq=1)
    reply = await ask(client, s.ep, Measure(1, 2, 2), txn_id=2, seq=2)
    assert reply.message == Nack(NackCode.INTERNAL, "RuntimeError: sounder on fire")
    assert s.ep.counters["handler_errors"] == 1 and len(s.general_calls) == 1
    s, client = await server(raw_result=lambda role, payload: (MsgType.APPLIED, payload))
    await ask(client, s.ep, Measure(1, 1, 2), txn_id=1, seq=1)
    reply = await ask(client, s.ep, Measure(1, 2, 2), txn_id=2, seq=2)
    assert type(reply.message) is Nack and reply.message.code == NackCode.INTERNAL
    assert s.ep.counters["handler_errors"] == 1


async def test_only_requests_are_served_raw():
    ep = await UdpEndpoint.create("127.0.0.1", 0, Role.EMULATOR)
    try:
        with pytest.raises(ValueError, match="not a request"):
            ep.serve_raw(MsgType.READINGS, lambda role, payload: None)
    finally:
        await ep.close()
