"""``UdpEndpoint.request(persist=True)``: one transaction however long the peer seems silent."""

from __future__ import annotations

import asyncio

import pytest

from ris_core.net.protocol import Feedback, Role, TrialReady
from ris_core.net.transaction import RetransmissionPolicy
from ris_core.shell.udp import PeerTimeout, UdpEndpoint
from ris_testbed.chaos import ChaosRelay, FaultPolicy


# Real loopback sockets (and the chaos relay's) on a virtual clock (tests/conftest.py): the RTOs and
# timeouts fall at the same virtual instants however loaded the machine is.
pytestmark = pytest.mark.virtual_clock


class DropFirst(FaultPolicy):
    """Passes ``skip`` datagrams, loses the next ``n``, then passes everything."""

    def __init__(self, n: int, skip: int = 0) -> None:
        super().__init__()
        self.n = n
        self.skip = skip

    def decide(self, now, datagram):
        if self.skip > 0:
            self.skip -= 1
        elif self.n > 0:
            self.n -= 1
            self.stats.received += 1
            self.stats.dropped += 1
            return []
        return super().decide(now, datagram)


async def test_a_reply_lost_for_a_whole_ladder_is_answered_from_the_cache_not_executed_again():
    fast = RetransmissionPolicy(initial_rto_s=0.01, max_rto_s=0.05)
    controller = await UdpEndpoint.create("127.0.0.1", 0, Role.CONTROLLER, policy=fast)
    ue = await UdpEndpoint.create("127.0.0.1", 0, Role.UE, policy=fast)
    # past the greeting (the UE learns the controller's boot), every reply of the first ladder
    # (3 tries) and of the next try is lost
    relay = ChaosRelay(ue.local_address, controller.local_address, a_to_b=FaultPolicy(), b_to_a=DropFirst(4, skip=1))
    await relay.start()
    calls = []

    async def handler(request):
        calls.append(request.message)
        return TrialReady(request.message.adaptation_id, request.message.trial + 1)

    try:
        controller.serve(handler, {Role.UE: relay.listen_b_addr})
        await ue.ping(relay.listen_a_addr)
        silent = []
        reply = await ue.request(relay.listen_a_addr, Feedback(7, 3, True), persist=True, timeout_s=10.0,
                                 max_tries=3, peer_role=Role.CONTROLLER, on_silent=silent.append)
        assert reply.message == TrialReady(7, 4)
        assert calls == [Feedback(7, 3, True)]  # the bit was credited once
        assert len(silent) >= 1  # the caller heard about the silence (to warn)
        assert controller.counters["duplicates"] >= 4  # the copies were answered from the cache
    finally:
        await relay.close()
        await ue.close()
        await controller.close()


async def test_a_silent_peer_ends_in_peer_timeout_after_timeout_s():
    ue = await UdpEndpoint.create("127.0.0.1", 0, Role.UE, policy=RetransmissionPolicy(initial_rto_s=0.01, max_rto_s=0.1))
    nobody = await UdpEndpoint.create("127.0.0.1", 0, Role.CONTROLLER)  # bound, never serves
    try:
        loop = asyncio.get_running_loop()
        started = loop.time()
        warned = []
        with pytest.raises(PeerTimeout, match="no reply for 0.6 s"):
            await ue.request(nobody.local_address, Feedback(1, 1, False), persist=True, timeout_s=0.6,
                             max_tries=3, on_silent=warned.append)
        elapsed = loop.time() - started
        assert elapsed == pytest.approx(0.6, abs=1e-6)  # timeout_s of silence, in virtual time
        assert warned and all(0 < w < 0.6 for w in warned) and warned == sorted(warned)
        assert ue.counters["retransmissions"] >= 4
        # each unanswered ladder is counted, the request gave up once
        assert ue.counters["silences"] == len(warned) and ue.counters["timeouts"] == 1
    finally:
        await ue.close()
        await nobody.close()
