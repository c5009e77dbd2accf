"""WRONG_BOOT answers are rate-limited per source address (docs/protocol.md §5).

A genuine first contact is addressed to no boot (``peer_boot_id`` 0), so a recording of one stays
valid for every future boot of the receiver: without a bound each replay drew a ``Nack(WRONG_BOOT)``
(200 replays, 200 answers), sent to the genuine peer, which had to verify and drop every one. The
cores run on a hand-stepped clock, as in tests/test_endpoint_core.py; the last test floods a real
UDP endpoint.
"""

from __future__ import annotations

import asyncio
import socket
import time

from ris_core.net.endpoint import EndpointCore, RequestReceived
from ris_core.net.protocol import Apply, Measure, MsgType, NackCode, Readings, Role, decode, frame
from ris_core.net.ratelimit import (
    WRONG_BOOT_BURST, WRONG_BOOT_MAX_SOURCES, WRONG_BOOT_RATE_PER_S, WRONG_BOOT_SHARED_BURST,
    WRONG_BOOT_SHARED_RATE_PER_S, SourceLimiter,
)
from ris_core.shell.udp import UdpEndpoint

KEY = bytes(range(32))
CTL = ("192.0.2.1", 4001)
UE = ("192.0.2.2", 4002)
EMU = ("192.0.2.3", 4003)
SPOOFED = ("203.0.113.66", 666)


def emulator(boot: int = 300) -> EndpointCore:
    return EndpointCore(Role.EMULATOR, boot_id=boot, key=KEY, require_auth=True,
                        reply_address={Role.UE: UE, Role.CONTROLLER: CTL})


def first_contact(role: Role, message, boot: int) -> bytes:
    """What a genuine peer sends first (peer_boot_id 0), as a listener recorded it."""
    client = EndpointCore(role, boot_id=boot, key=KEY, require_auth=True)
    client.send_request(EMU, message, 0.0)
    [(data, dst)] = client.datagrams_to_send()
    assert dst == EMU and decode(data, key=KEY).peer_boot_id == 0
    return data


def wrong_boots(core: EndpointCore) -> list[tuple]:
    out = core.datagrams_to_send()
    assert all(decode(d, key=KEY).message.code is NackCode.WRONG_BOOT for d, _ in out)
    return out


def test_a_flood_of_replayed_first_contacts_draws_at_most_the_bound_of_answers():
    emu = emulator()
    recorded = first_contact(Role.UE, Measure(0, 0), 100)
    window_s = 1.0
    for i in range(200):  # within one second, from the source it was recorded from
        emu.receive_datagram(recorded, UE, i * window_s / 200)
    answered = wrong_boots(emu)
    bound = WRONG_BOOT_BURST + WRONG_BOOT_RATE_PER_S * window_s
    assert WRONG_BOOT_BURST <= len(answered) <= bound
    assert all(dst == UE for _, dst in answered)  # still to the configured address only
    c = emu.counters  # every one refused as a first contact; those unanswered counted apart
    assert c["unknown_boot"] == 200 and c["wrong_boot_limited"] == 200 - len(answered)


def test_replayed_requests_for_a_previous_boot_are_limited_the_same_way():
    emu = emulator(boot=300)
    old = frame(Measure(0, 0), Role.UE, 100, 299, 7, 42, 0, KEY)  # recorded before our restart
    for _ in range(100):
        emu.receive_datagram(old, UE, 0.0)
    assert len(wrong_boots(emu)) == WRONG_BOOT_BURST
    assert emu.counters["stale_boot"] == 100 and emu.counters["wrong_boot_limited"] == 100 - WRONG_BOOT_BURST


def test_a_genuine_peer_at_another_address_is_answered_at_once_during_a_flood():
    emu = emulator()
    recorded = first_contact(Role.UE, Measure(0, 0), 100)
    for source in (UE, SPOOFED):  # replays as from the UE itself and from a stranger
        for i in range(500):
            emu.receive_datagram(recorded, source, 0.001 * i)
    wrong_boots(emu)
    # the controller's first contact: told the boot at once, and its request is then served
    ctl = EndpointCore(Role.CONTROLLER, boot_id=200, key=KEY, require_auth=True)
    ctl.send_request(EMU, Apply(1, [0, 1]), 0.5)
    [(data, _)] = ctl.datagrams_to_send()
    emu.receive_datagram(data, CTL, 0.5)
    [(nack, dst)] = wrong_boots(emu)
    assert dst == CTL
    ctl.receive_datagram(nack, EMU, 0.5)
    [(again, _)] = ctl.datagrams_to_send()  # the same request, for boot 300, at once
    emu.receive_datagram(again, CTL, 0.5)
    served = [e for e in iter(emu.next_event, None) if isinstance(e, RequestReceived)]
    assert [e.message for e in served] == [Apply(1, [0, 1])]


def test_a_source_is_answered_again_as_its_bucket_refills():
    emu = emulator()
    recorded = first_contact(Role.UE, Measure(0, 0), 100)
    for _ in range(WRONG_BOOT_BURST + 5):
        emu.receive_datagram(recorded, UE, 0.0)
    assert len(wrong_boots(emu)) == WRONG_BOOT_BURST and emu.counters["wrong_boot_limited"] == 5
    later = 0.5  # half a second refills rate * 0.5 tokens
    for _ in range(20):
        emu.receive_datagram(recorded, UE, later)
    assert len(wrong_boots(emu)) == int(WRONG_BOOT_RATE_PER_S * later)


def test_spraying_source_addresses_neither_grows_the_table_nor_multiplies_the_answers():
    emu = emulator()
    recorded = first_contact(Role.UE, Measure(0, 0), 100)
    n = 20 * WRONG_BOOT_MAX_SOURCES
    for i in range(n):  # every datagram from a new address, all within one second
        emu.receive_datagram(recorded, (f"198.51.{i // 250}.{i % 250}", 1000 + i), i / n)
    answered = wrong_boots(emu)
    assert len(answered) <= WRONG_BOOT_SHARED_BURST + WRONG_BOOT_SHARED_RATE_PER_S * 1.0
    assert len(emu._wrong_boot_limiter) <= WRONG_BOOT_MAX_SOURCES
    assert emu.counters["wrong_boot_limited"] == n - len(answered) and emu.counters["unknown_boot"] == n
    # the configured peers keep their own budget: the UE's genuine first contact is answered
    emu.receive_datagram(first_contact(Role.UE, Measure(1, 0), 101), UE, 1.0)
    assert [dst for _, dst in wrong_boots(emu)] == [UE]


def test_the_limiter_spends_nothing_on_a_refusal_and_survives_a_clock_step_back():
    lim = SourceLimiter(rate_per_s=1.0, burst=2, shared_rate_per_s=1.0, shared_burst=3, max_sources=2)
    assert [lim.allow("a", 0.0) for _ in range(3)] == [True, True, False]
    assert lim.allow("b", 0.0) and not lim.allow("c", 0.0)  # the shared bucket ran out first
    assert lim.allow("c", 0.0, shared=False)  # a configured peer's address: its own bucket only
    assert len(lim) == 2  # "a" was forgotten (least recently used)
    assert lim.allow("c", -5.0, shared=False) and not lim.allow("c", -5.0, shared=False)
    # the step back refilled nothing and left the stamp: one second later, one token, not six
    assert lim.allow("c", 1.0, shared=False) and not lim.allow("c", 1.0, shared=False)


async def test_a_udp_flood_is_counted_in_status_and_the_peer_receives_the_bound():
    """Over real UDP: the shell passes each source address to the core, and the configured peer
    gets at most the bound of WRONG_BOOT datagrams while the rest are counted."""
    emu = await UdpEndpoint.create("127.0.0.1", 0, Role.EMULATOR, key=KEY, require_auth=True)
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the configured UE address
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        peer.bind(("127.0.0.1", 0))
        peer.setblocking(False)
        attacker.bind(("127.0.0.1", 0))
        emu.serve(lambda r: Readings(0, 0, (-60.0,)), {Role.UE: peer.getsockname()})
        recorded = first_contact(Role.UE, Measure(0, 0), 100)
        n = 300
        start = time.monotonic()
        deadline = time.monotonic() + 5.0
        for i in range(n):
            attacker.sendto(recorded, emu.local_address)
            if i % 50 == 49:  # let the endpoint read them (one a loop turn): far below a receive buffer
                while emu.counters["datagrams_in"] <= i:
                    assert time.monotonic() < deadline, emu.counters
                    await asyncio.sleep(0)
        while emu.counters["datagrams_in"] < n:
            assert time.monotonic() < deadline, emu.counters
            await asyncio.sleep(0.005)
        elapsed = time.monotonic() - start
        got = 0
        while True:
            try:
                data = peer.recv(65536)
            except BlockingIOError:
                break
            assert decode(data, key=KEY).msg_type is MsgType.NACK
            got += 1
        c = emu.counters
        assert got <= WRONG_BOOT_BURST + WRONG_BOOT_RATE_PER_S * elapsed + 1
        assert c["unknown_boot"] == n and c["wrong_boot_limited"] == n - got > 0
    finally:
        peer.close()
        attacker.close()
        await emu.close()
