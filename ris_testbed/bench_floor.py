"""``ris-testbed bench``'s floor: the same six hops a trial costs, as bare asyncio UDP between three
processes (or through the endpoint cores), with no protocol logic: what the loop is measured against.

Split from :mod:`ris_testbed.bench`; ``bench_floor`` and ``floor_node_main`` are re-exported there.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib
import json
import socket
import subprocess
import sys
import time
from collections.abc import Sequence

import numpy as np

from ris_core.errors import RisTestbedError

from .bench_units import bench_codec

# --- the floor: bare asyncio UDP over the same hops ------------------------------------------------

_READ_SIZE = 8192 + 1  # one byte more than the protocol's largest datagram, as the daemons read
# what the controller and the RIS nodes answer at once: request tag -> (reply tag, size key, to)
_FLOOR_REPLIES = {"ctl": {b"F": (b"A", "apply", "ris"), b"a": (b"t", "trial_ready", "ue")},
                  "ris": {b"A": (b"a", "applied", "ctl"), b"M": (b"r", "readings", "ue")}}


async def _floor_node(role: str, spec: dict) -> None:
    """One floor process: a UDP socket read from the event loop's reader callback (documented
    asyncio API, and the read size is ours: no transport's buffer policy is measured). A datagram
    is a tag byte, the trial's 4-byte id and padding to the real message's size."""
    loop = asyncio.get_running_loop()
    sizes, replies, waiting = spec["sizes"], _FLOOR_REPLIES.get(role, {}), {}
    addr = {name: ("127.0.0.1", port) for name, port in spec["ports"].items()}
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(addr[role])
    sock.setblocking(False)

    def send(tag: bytes, ident: bytes, size: str, to: str) -> None:
        sock.sendto(tag + ident + bytes(sizes[size] - 5), addr[to])

    def on_readable() -> None:  # one read per wake-up, as a datagram transport does
        try:
            data = sock.recv(_READ_SIZE)
        except (BlockingIOError, InterruptedError):
            return
        if role == "ue":
            fut = waiting.pop(data[:5], None)
            if fut is not None and not fut.done():
                fut.set_result(None)
        elif (reply := replies.get(data[:1])) is not None:
            send(reply[0], data[1:5], *reply[1:])

    loop.add_reader(sock.fileno(), on_readable)
    print("ready", flush=True)
    if role != "ue":
        await loop.create_future()  # answer until terminated
    retransmissions = 0

    async def ask(tag: bytes, reply_tag: bytes, ident: bytes, size: str, to: str) -> None:
        nonlocal retransmissions
        for _ in range(8):
            waiting[reply_tag + ident] = fut = loop.create_future()
            send(tag, ident, size, to)
            try:
                return await asyncio.wait_for(fut, 1.0)
            except TimeoutError:  # a datagram lost on loopback: rare, counted
                retransmissions += 1
        raise RuntimeError("floor: no reply after 8 tries")

    for i in range(spec["warmup"] + spec["trials"]):
        if i == spec["warmup"]:
            t0 = time.perf_counter()
        ident = i.to_bytes(4, "big")
        await ask(b"F", b"t", ident, "feedback", "ctl")  # Feedback -> Apply, Applied -> TrialReady
        await ask(b"M", b"r", ident, "measure", "ris")  # Measure -> Readings
    print(json.dumps({"span_s": time.perf_counter() - t0, "retransmissions": retransmissions}), flush=True)


async def _endpoint_floor_node(role: str, spec: dict) -> None:
    """The floor's process and hops with every datagram through a real :class:`EndpointCore`
    (codec, reply cache, replay window, RTT estimates) and nothing else: no daemon, driver, core,
    log or timer. What the loop cannot go below while it keeps that endpoint."""
    from ris_core.net.endpoint import EndpointCore, ReplyReceived, RequestReceived
    from ris_core.net.protocol import Applied, Apply, Feedback, Hello, Measure, Readings, Role, TrialReady

    loop = asyncio.get_running_loop()
    roles = {"ue": Role.UE, "ctl": Role.CONTROLLER, "ris": Role.EMULATOR}
    addr = {name: ("127.0.0.1", port) for name, port in spec["ports"].items()}
    core = EndpointCore(roles[role], reply_address={roles[n]: a for n, a in addr.items() if n != role})
    states = np.random.default_rng(1).integers(0, 2, 127, dtype=np.uint8)
    replies = {Apply: Applied(1, states, 1), Measure: Readings(1, 2, (-61.0,) * 5, -61.5)}
    waiting: dict[int, object] = {}  # txn_id -> the UE's future, or the Feedback the controller answers
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(addr[role])
    sock.setblocking(False)

    def on_readable() -> None:
        now = loop.time()
        with contextlib.suppress(BlockingIOError, InterruptedError):
            core.receive_datagram(*sock.recvfrom(_READ_SIZE), now)
        while (ev := core.next_event()) is not None:
            if type(ev) is RequestReceived and type(ev.message) is Feedback:
                waiting[core.send_request(addr["ris"], Apply(1, states, 1), now)] = ev
            elif type(ev) is RequestReceived and type(ev.message) in replies:
                core.send_reply(ev, replies[type(ev.message)])
            elif type(ev) is ReplyReceived and (w := waiting.pop(ev.txn_id, None)) is not None:
                core.send_reply(w, TrialReady(1, 2, "G1_10")) if type(w) is RequestReceived else w.set_result(ev)
        for data, to in core.datagrams_to_send():
            sock.sendto(data, to)

    loop.add_reader(sock.fileno(), on_readable)
    print("ready", flush=True)
    if role != "ue":
        await loop.create_future()  # answer until terminated

    async def ask(to: str, message) -> None:
        waiting[core.send_request(addr[to], message, loop.time())] = fut = loop.create_future()
        for data, dest in core.datagrams_to_send():
            sock.sendto(data, dest)
        await asyncio.wait_for(fut, 5.0)  # loopback rarely loses one; no retransmission here

    for name in ("ctl", "ris"):
        await ask(name, Hello())  # learn the boots first, as the daemons do
    for i in range(spec["warmup"] + spec["trials"]):
        if i == spec["warmup"]:
            t0 = time.perf_counter()
        await ask("ctl", Feedback(1, i % 60000 + 1, True))  # Feedback -> Apply, Applied -> TrialReady
        await ask("ris", Measure(1, i % 60000 + 1, 5))  # Measure -> Readings
    print(json.dumps({"span_s": time.perf_counter() - t0, "retransmissions": 0}), flush=True)


def floor_node_main(argv: Sequence[str]) -> int:
    """Entry of one floor process: ``ROLE SPEC_JSON`` (role ue, ctl or ris)."""
    role, spec = argv[0], json.loads(argv[1])
    factory = importlib.import_module("uvloop").new_event_loop if spec["uvloop"] else None
    with asyncio.Runner(loop_factory=factory) as runner:
        runner.run((_endpoint_floor_node if spec.get("endpoint") else _floor_node)(role, spec))
    return 0


_FLOOR_BOOT = "import sys; from ris_testbed.bench_floor import floor_node_main; sys.exit(floor_node_main(sys.argv[1:]))"


def bench_floor(trials: int, *, warmup: int = 100, sizes: dict[str, int] | None = None,
                use_uvloop: bool = False, timeout_s: float = 300.0, endpoint: bool = False) -> dict:
    """``trials`` trials of six hops as bare UDP between three processes (``endpoint``: through
    the endpoint cores); always stops them."""
    from .procs import free_udp_ports

    if sizes is None:
        sizes = {name: e["bytes"] for name, e in bench_codec(1, 1)["messages"].items()}
    spec = {"sizes": sizes, "trials": trials, "warmup": warmup, "uvloop": use_uvloop, "endpoint": endpoint,
            "ports": dict(zip(("ue", "ctl", "ris"), free_udp_ports(3)))}
    procs: list[subprocess.Popen] = []
    try:
        for role in ("ris", "ctl", "ue"):
            procs.append(p := subprocess.Popen([sys.executable, "-c", _FLOOR_BOOT, role, json.dumps(spec)],
                                               stdout=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True))
            if p.stdout.readline().strip() != "ready":
                raise RisTestbedError(f"bench: floor node {role} did not start (status {p.poll()})")
        out, _ = procs[-1].communicate(timeout=timeout_s)
        if procs[-1].returncode != 0:
            raise RisTestbedError(f"bench: floor node ue exited with status {procs[-1].returncode}")
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
            p.stdout.close()
    doc = json.loads(out.strip().splitlines()[-1])
    return {"trials": trials, "scan_s": round(doc["span_s"], 4), "trials_per_s": round(trials / doc["span_s"], 1),
            "ms_per_trial": round(doc["span_s"] * 1e3 / trials, 4), "retransmissions": doc["retransmissions"],
            "datagram_bytes": sizes, "event_loop": "uvloop" if use_uvloop else "asyncio"}


