"""Tests of the fault-injecting relay: the sans-IO policy, the asyncio relay, the network helper, the CLI."""

from __future__ import annotations

import argparse
import asyncio
import heapq
import math
import os
import select
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ris_core.errors import ConfigError
from ris_testbed.chaos import (
    ChaosNetwork,
    ChaosRelay,
    FaultPolicy,
    FaultSpec,
    derive_seed,
    format_hostport,
    parse_hostport,
    register,
    run,
)

N = 4000
STEP_S = 0.001  # arrival spacing in the policy tests; well below the default max hold of 50 ms


def feed(policy: FaultPolicy, n: int = N, step_s: float = STEP_S):
    """Feed n numbered datagrams; return per-datagram results and the final timeout flush."""
    results = [policy.decide(i * step_s, i.to_bytes(4, "big")) for i in range(n)]
    tail = policy.handle_timeout(math.inf)
    return results, tail


def delivery_order(results, tail) -> list[int]:
    """Datagram numbers in the order a shell would send them: by release time, ties in list order."""
    heap = []
    seq = 0
    for out in [*results, tail]:
        for release_time, data in out:
            heapq.heappush(heap, (release_time, seq, int.from_bytes(data, "big")))
            seq += 1
    return [heapq.heappop(heap)[2] for _ in range(len(heap))]


def within(count: int, n: int, p: float, sigmas: float = 4.0) -> bool:
    return abs(count - n * p) <= sigmas * math.sqrt(n * p * (1 - p))


# ------------------------------------------------------------------------------------------
# FaultPolicy (sans-IO)
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("p", [0.05, 0.25, 0.6])
def test_loss_rate_matches_probability(p):
    policy = FaultPolicy(loss=p, seed=11)
    results, tail = feed(policy)
    lost = sum(1 for out in results if not out)
    assert within(lost, N, p)
    assert policy.stats.dropped == lost and policy.stats.received == N
    assert tail == []
    # Survivors come out once, unchanged, with no delay configured.
    assert all(out == [(i * STEP_S, i.to_bytes(4, "big"))] for i, out in enumerate(results) if out)


def test_loss_extremes():
    assert all(out == [] for out in feed(FaultPolicy(loss=1.0, seed=1), 500)[0])
    assert all(len(out) == 1 for out in feed(FaultPolicy(loss=0.0, seed=1), 500)[0])


@pytest.mark.parametrize("p", [0.1, 0.5])
def test_duplicate_rate_matches_probability(p):
    policy = FaultPolicy(duplicate=p, seed=5)
    results, _ = feed(policy)
    doubled = [i for i, out in enumerate(results) if len(out) == 2]
    assert within(len(doubled), N, p)
    assert policy.stats.duplicated == len(doubled)
    for i in doubled:
        assert [d for _, d in results[i]] == [i.to_bytes(4, "big")] * 2


def test_reorder_swaps_with_the_next_datagram():
    p = 0.4
    policy = FaultPolicy(reorder=p, seed=3)
    results, tail = feed(policy)
    held = [i for i, out in enumerate(results) if not out]
    # One hold at a time: an arrival during a hold releases it and is never held itself, so the
    # held fraction q satisfies q = p * (1 - q), i.e. q = p / (1 + p).
    q = p / (1 + p)
    assert abs(len(held) - N * q) <= 5 * math.sqrt(N * q * (1 - q))
    assert policy.stats.reordered == len(held)
    assert all(b - a >= 2 for a, b in zip(held, held[1:]))

    order = delivery_order(results, tail)
    assert sorted(order) == list(range(N))  # nothing lost or invented
    assert order != list(range(N))
    # Each held datagram i comes out right after i + 1 (the last one after its timeout).
    expected = list(range(N))
    for i in held:
        if i + 1 < N:
            expected[i], expected[i + 1] = expected[i + 1], expected[i]
    assert order == expected


def test_reorder_hold_times_out_without_a_successor():
    policy = FaultPolicy(reorder=1.0, delay_s=0.002, seed=0, max_hold_s=0.05)
    assert policy.decide(10.0, b"x") == []
    assert policy.held == 1
    assert policy.next_deadline() == pytest.approx(10.05)
    assert policy.handle_timeout(10.049) == []
    assert policy.handle_timeout(10.06) == [(10.06, b"x")]
    assert policy.held == 0 and policy.next_deadline() is None


def test_expired_hold_leaves_before_a_late_arrival():
    # The caller never ran the timer: the next decide must still put the old datagram first.
    policy = FaultPolicy(reorder=1.0, seed=0, max_hold_s=0.05)
    policy.decide(0.0, b"first")
    out = policy.decide(1.0, b"second")
    assert [d for _, d in out][0] == b"first"
    assert out[0][0] <= 1.0


def test_lost_datagram_does_not_release_a_hold():
    # Find, by the policy's own generator, an arrival that is lost right after one is held.
    policy = FaultPolicy(loss=0.5, reorder=1.0, seed=7)
    t = 0.0
    saw_lost_while_holding = False
    for i in range(200):
        holding = policy.held > 0
        out = policy.decide(t, bytes([i]))
        t += STEP_S
        if holding and not out:
            saw_lost_while_holding = True
            assert policy.held > 0  # still waiting for a datagram it can follow
    assert saw_lost_while_holding


def test_delay_and_jitter_stay_in_bounds_and_fill_them():
    delay_s, jitter_s = 0.020, 0.010
    policy = FaultPolicy(duplicate=0.2, delay_s=delay_s, jitter_s=jitter_s, seed=9)
    lags = []
    for i in range(N):
        now = i * STEP_S
        lags += [r - now for r, _ in policy.decide(now, b"d")]
    assert len(lags) > N
    assert min(lags) >= delay_s - 1e-12 and max(lags) <= delay_s + jitter_s + 1e-12
    # Uniform over [delay, delay + jitter]: ends reached, mean in the middle, flat histogram.
    assert min(lags) < delay_s + 0.01 * jitter_s and max(lags) > delay_s + 0.99 * jitter_s
    n = len(lags)
    mean = sum(lags) / n
    assert abs(mean - (delay_s + jitter_s / 2)) < 4 * jitter_s / math.sqrt(12 * n)
    bins = [0] * 10
    for lag in lags:
        bins[min(int((lag - delay_s) / jitter_s * 10), 9)] += 1
    assert all(within(b, n, 0.1, sigmas=5) for b in bins)


def test_zero_jitter_is_exact_delay():
    policy = FaultPolicy(delay_s=0.005, seed=1)
    assert policy.decide(2.0, b"a") == [(2.005, b"a")]


def test_same_seed_same_decisions_other_seed_differs():
    kw = dict(loss=0.2, duplicate=0.2, reorder=0.2, delay_s=0.001, jitter_s=0.004)
    a = feed(FaultPolicy(**kw, seed=42), 1000)
    b = feed(FaultPolicy(**kw, seed=42), 1000)
    c = feed(FaultPolicy(**kw, seed=43), 1000)
    assert a == b
    assert a != c


def test_more_loss_with_same_seed_drops_a_superset():
    def lost(p: float) -> set[int]:
        results, _ = feed(FaultPolicy(loss=p, seed=2), 2000)
        return {i for i, out in enumerate(results) if not out}

    low, high = lost(0.1), lost(0.3)
    assert low < high


def test_invalid_parameters_are_config_errors():
    for kw in ({"loss": 1.5}, {"duplicate": -0.1}, {"reorder": float("nan")},
               {"delay_s": -1.0}, {"jitter_s": float("inf")}, {"max_hold_s": -0.1}):
        with pytest.raises(ConfigError):
            FaultPolicy(**kw)


def test_derive_seed_is_stable_and_separates_labels():
    assert derive_seed(1, "a_to_b") == derive_seed(1, "a_to_b")
    assert len({derive_seed(1, "a_to_b"), derive_seed(1, "b_to_a"), derive_seed(2, "a_to_b")}) == 3


@settings(max_examples=60, deadline=None)
@given(
    loss=st.floats(0, 1),
    duplicate=st.floats(0, 1),
    reorder=st.floats(0, 1),
    delay_s=st.floats(0, 0.1),
    jitter_s=st.floats(0, 0.1),
    max_hold_s=st.floats(0, 0.2),
    gaps=st.lists(st.floats(0, 0.3), min_size=1, max_size=60),
    seed=st.integers(0, 2**32),
)
def test_policy_invariants(loss, duplicate, reorder, delay_s, jitter_s, max_hold_s, gaps, seed):
    policy = FaultPolicy(loss, duplicate, reorder, delay_s, jitter_s, seed, max_hold_s=max_hold_s)
    t = 0.0
    arrival: dict[bytes, float] = {}
    copies: dict[bytes, int] = {}
    for i, gap in enumerate(gaps):
        t += gap
        data = i.to_bytes(2, "big")
        arrival[data] = t
        for release_time, out in policy.decide(t, data):
            assert out in arrival  # only datagrams that already arrived
            assert release_time >= arrival[out] + delay_s - 1e-9  # never early
            # Never later than jitter plus the longest hold after the arrival that freed it.
            assert release_time <= max(t, arrival[out] + max_hold_s) + delay_s + jitter_s + 1e-9
            copies[out] = copies.get(out, 0) + 1
    for _, out in policy.handle_timeout(math.inf):
        copies[out] = copies.get(out, 0) + 1
    s = policy.stats
    assert s.received == len(gaps)
    assert all(1 <= c <= 2 for c in copies.values())
    assert len(copies) == s.received - s.dropped
    assert sum(copies.values()) == len(copies) + s.duplicated
    assert policy.held == 0


# ------------------------------------------------------------------------------------------
# ChaosRelay over 127.0.0.1
# ------------------------------------------------------------------------------------------


class Endpoint(asyncio.DatagramProtocol):
    """A plain daemon stand-in: records (data, source, arrival time)."""

    def __init__(self) -> None:
        self.got: list[tuple[bytes, tuple[str, int], float]] = []
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data, addr) -> None:
        self.got.append((data, addr, time.monotonic()))

    @property
    def addr(self) -> tuple[str, int]:
        return self.transport.get_extra_info("sockname")[:2]

    @property
    def data(self) -> list[bytes]:
        return [d for d, _, _ in self.got]

    def send(self, data: bytes, addr) -> None:
        self.transport.sendto(data, addr)


async def endpoint() -> Endpoint:
    loop = asyncio.get_running_loop()
    _, proto = await loop.create_datagram_endpoint(Endpoint, local_addr=("127.0.0.1", 0))
    return proto


async def eventually(pred, timeout_s: float = 2.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached in time")
        await asyncio.sleep(0.005)


@pytest.fixture
async def pair():
    a, b = await endpoint(), await endpoint()
    yield a, b
    a.transport.close()
    b.transport.close()


async def test_relay_forwards_both_ways_with_relay_as_source(pair):
    a, b = pair
    async with ChaosRelay(a.addr, b.addr) as relay:
        assert relay.listen_a_addr[0] == relay.listen_b_addr[0] == "127.0.0.1"
        for i in range(20):
            a.send(b"a%d" % i, relay.listen_a_addr)
            b.send(b"b%d" % i, relay.listen_b_addr)
        await eventually(lambda: len(a.got) == 20 and len(b.got) == 20)
        assert b.data == [b"a%d" % i for i in range(20)]
        assert a.data == [b"b%d" % i for i in range(20)]
        # Each side sees its peer at the address it sends to: replies go back through the relay.
        assert {src for _, src, _ in b.got} == {relay.listen_b_addr}
        assert {src for _, src, _ in a.got} == {relay.listen_a_addr}
        c = relay.counters
        for d in ("a_to_b", "b_to_a"):
            assert c[d].received == c[d].forwarded == 20
            assert c[d].dropped == c[d].duplicated == c[d].reordered == c[d].send_errors == 0
        assert relay.in_flight == 0


async def test_relay_total_loss_one_way(pair):
    a, b = pair
    relay = ChaosRelay(a.addr, b.addr, a_to_b=FaultPolicy(loss=1.0, seed=1), b_to_a=FaultPolicy())
    await relay.start()
    try:
        for i in range(50):
            a.send(b"lost%d" % i, relay.listen_a_addr)
        b.send(b"marker", relay.listen_b_addr)
        await eventually(lambda: relay.counters["a_to_b"].received == 50 and a.got)
        await asyncio.sleep(0.05)  # time for any wrongly forwarded datagram to show up
        assert b.got == []
        assert a.data == [b"marker"]
        c = relay.counters
        assert (c["a_to_b"].received, c["a_to_b"].dropped, c["a_to_b"].forwarded) == (50, 50, 0)
        assert (c["b_to_a"].received, c["b_to_a"].dropped, c["b_to_a"].forwarded) == (1, 0, 1)
    finally:
        await relay.close()


async def test_relay_duplicates_and_reorders(pair):
    a, b = pair
    relay = ChaosRelay(
        a.addr, b.addr,
        a_to_b=FaultPolicy(reorder=1.0, seed=1, max_hold_s=1.0),
        b_to_a=FaultPolicy(duplicate=1.0, seed=2),
    )
    async with relay:
        for i in range(6):
            a.send(bytes([i]), relay.listen_a_addr)
        for i in range(3):
            b.send(bytes([i]), relay.listen_b_addr)
        await eventually(lambda: len(b.got) == 6 and len(a.got) == 6)
        # reorder=1: every datagram arriving with nothing held is held behind the next one.
        assert b.data == [bytes([i]) for i in (1, 0, 3, 2, 5, 4)]
        assert a.data == [bytes([i]) for i in (0, 0, 1, 1, 2, 2)]
        c = relay.counters
        assert (c["a_to_b"].received, c["a_to_b"].forwarded, c["a_to_b"].reordered) == (6, 6, 3)
        assert (c["b_to_a"].received, c["b_to_a"].forwarded, c["b_to_a"].duplicated) == (3, 6, 3)


async def test_relay_delay_and_hold_timeout(pair):
    a, b = pair
    delay_s, hold_s = 0.05, 0.08
    relay = ChaosRelay(
        a.addr, b.addr,
        a_to_b=FaultPolicy(delay_s=delay_s, seed=1),
        b_to_a=FaultPolicy(reorder=1.0, seed=1, max_hold_s=hold_s),
    )
    async with relay:
        t0 = time.monotonic()
        a.send(b"slow", relay.listen_a_addr)
        b.send(b"alone", relay.listen_b_addr)  # held, no successor: released by the timer
        await asyncio.sleep(0.01)
        assert relay.in_flight == 2
        await eventually(lambda: b.got and a.got)
        assert b.got[0][2] - t0 >= delay_s - 0.005
        assert a.got[0][2] - t0 >= hold_s - 0.005
        assert relay.in_flight == 0


async def test_relay_counts_send_errors_when_peer_is_down(pair):
    a, b = pair
    dead = b.addr
    b.transport.close()
    await asyncio.sleep(0)
    async with ChaosRelay(a.addr, dead) as relay:
        for _ in range(3):
            a.send(b"x", relay.listen_a_addr)
            await asyncio.sleep(0.01)
        # ICMP port-unreachable comes back after the send, so the copies count as forwarded.
        await eventually(lambda: relay.counters["a_to_b"].send_errors >= 1)
        assert relay.counters["a_to_b"].received == relay.counters["a_to_b"].forwarded == 3


async def test_relay_failed_send_is_not_counted_as_forwarded(pair):
    a, b = pair
    async with ChaosRelay(a.addr, b.addr) as relay:
        # asyncio turns a sendto() OSError into error_received() on the sending socket's protocol.
        out = relay._ab.out_transport
        out.sendto = lambda data, addr: out.get_protocol().error_received(PermissionError())
        a.send(b"x", relay.listen_a_addr)
        await eventually(lambda: relay.counters["a_to_b"].received == 1)
        c = relay.counters["a_to_b"]
        assert (c.forwarded, c.send_errors) == (0, 1)
        assert b.got == []


async def test_relay_rejects_bad_setup(pair):
    a, b = pair
    with pytest.raises(ValueError):
        p = FaultPolicy()
        ChaosRelay(a.addr, b.addr, a_to_b=p, b_to_a=p)
    with pytest.raises(ConfigError):
        await ChaosRelay(a.addr, ("127.0.0.1", 0)).start()


# ------------------------------------------------------------------------------------------
# ChaosNetwork
# ------------------------------------------------------------------------------------------


async def test_network_routes_every_direction_through_its_relay():
    names = ("emulator", "controller", "ue_agent")
    eps = {n: await endpoint() for n in names}
    net = ChaosNetwork(
        {n: e.addr for n, e in eps.items()},
        FaultSpec(),
        seed=4,
        overrides={("ue_agent", "controller"): FaultSpec(loss=1.0)},
    )
    try:
        await net.start()
        peers = {n: net.peers_for(n) for n in names}
        for n in names:
            assert set(peers[n]) == set(names) - {n}
            assert all(addr not in {e.addr for e in eps.values()} for addr in peers[n].values())
        for src in names:
            for dst, addr in peers[src].items():
                eps[src].send(f"{src}>{dst}".encode(), addr)
        await eventually(lambda: sum(len(e.got) for e in eps.values()) == 5)
        await asyncio.sleep(0.05)
        for dst in names:
            got = {d.decode(): src for d, src, _ in eps[dst].got}
            for src in set(names) - {dst}:
                if (src, dst) == ("ue_agent", "controller"):
                    assert f"{src}>{dst}" not in got  # the lossy override
                    continue
                # Arrives from the very address dst uses to reach src.
                assert got[f"{src}>{dst}"] == peers[dst][src]
        c = net.counters()
        assert c["ue_agent->controller"].dropped == 1
        assert c["controller->ue_agent"].forwarded == 1
        assert sum(x.forwarded for x in c.values()) == 5
    finally:
        await net.close()
        for e in eps.values():
            e.transport.close()


def test_network_validates_names():
    with pytest.raises(ConfigError):
        ChaosNetwork({"emulator": ("127.0.0.1", 1), "controller": ("127.0.0.1", 2)})
    addrs = {"emulator": ("127.0.0.1", 1), "controller": ("127.0.0.1", 2), "ue_agent": ("127.0.0.1", 3)}
    with pytest.raises(ConfigError):
        ChaosNetwork(addrs, overrides={("emulator", "nobody"): FaultSpec()})
    with pytest.raises(RuntimeError):
        ChaosNetwork(addrs).peers_for("controller")


# ------------------------------------------------------------------------------------------
# Command line
# ------------------------------------------------------------------------------------------


def test_parse_hostport():
    assert parse_hostport("10.0.0.2:9000") == ("10.0.0.2", 9000)
    assert parse_hostport("9000") == ("127.0.0.1", 9000)
    assert parse_hostport(":9000") == ("127.0.0.1", 9000)
    assert parse_hostport("[::1]:7") == ("::1", 7)
    assert format_hostport(("::1", 7)) == "[::1]:7"
    assert format_hostport(("127.0.0.1", 7)) == "127.0.0.1:7"
    for bad in ("host:port", "::1:7", "h:70000", "[::1]7"):
        with pytest.raises(ConfigError):
            parse_hostport(bad)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ris-testbed")
    register(p.add_subparsers(dest="command", required=True))
    return p


def test_cli_options_and_errors(capsys):
    args = parser().parse_args(["chaos", "--a", "1", "--b", "2", "--loss", "0.1", "--loss-ba", "0.3",
                                "--delay-ms", "5", "--jitter-ms-ab", "2"])
    assert args.func is run
    with pytest.raises(SystemExit):
        parser().parse_args(["chaos", "--a", "1", "--b", "2", "--loss", "1.5"])
    # Port 0 cannot be a destination: a config error, exit status 2, no traceback.
    bad = parser().parse_args(["chaos", "--a", "127.0.0.1:0", "--b", "2", "--duration-s", "0.1"])
    assert run(bad) == 2
    assert "error" in capsys.readouterr().err


def _readline(proc: subprocess.Popen, timeout_s: float = 10.0) -> str:
    ready, _, _ = select.select([proc.stdout], [], [], timeout_s)
    assert ready, "no output from the chaos process"
    return proc.stdout.readline().decode()  # unbuffered, so select() sees every line


def test_cli_relays_until_sigint_and_prints_counters():
    socks = []
    for _ in range(2):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.settimeout(5.0)
        socks.append(s)
    sa, sb = socks
    code = ("import argparse, sys; from ris_testbed.chaos import register; "
            "p = argparse.ArgumentParser(); register(p.add_subparsers()); "
            "a = p.parse_args(sys.argv[1:]); sys.exit(a.func(a))")
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(root)}
    proc = subprocess.Popen(
        [sys.executable, "-c", code, "chaos", "--a", "%s:%d" % sa.getsockname(),
         "--b", "%s:%d" % sb.getsockname(), "--loss-ab", "1", "--seed", "3"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, bufsize=0,
    )
    try:
        assert _readline(proc).startswith("chaos ")
        listen = dict(_readline(proc).strip().split("=", 1) for _ in range(2))
        listen_a, listen_b = parse_hostport(listen["listen_a"]), parse_hostport(listen["listen_b"])
        assert listen_a[0] == listen_b[0] == "127.0.0.1"
        sa.sendto(b"dropped", listen_a)
        sb.sendto(b"through", listen_b)
        data, src = sa.recvfrom(2048)
        assert (data, src) == (b"through", listen_a)
        time.sleep(0.05)  # let the dropped one be counted
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=10)
        out = out.decode()
        assert proc.returncode == 0, err.decode()
        lines = {ln.split()[0]: dict(kv.split("=") for kv in ln.split()[1:])
                 for ln in out.splitlines() if ln.strip()}
        assert lines["a_to_b"]["received"] == "1" and lines["a_to_b"]["dropped"] == "1"
        assert lines["a_to_b"]["forwarded"] == "0"
        assert lines["b_to_a"]["received"] == "1" and lines["b_to_a"]["forwarded"] == "1"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        for s in socks:
            s.close()
