"""``ris-testbed bench``: the performance figures of the testbed, measured in one run.

- **loop**: the three daemons as separate processes on 127.0.0.1 (emulator latencies zero, a
  small scan where every position triggers and runs ``max_trials`` trials): trials per second
  and the per-trial latency, from timestamps the ue-agent takes around its requests.
- **floor**: bare asyncio UDP request/response between three processes over the same six
  datagram hops per trial (UE->controller, controller->RIS, RIS->controller, controller->UE,
  UE->sounder, sounder->UE) with datagrams of the real sizes. loop/floor is the headline ratio.
- **bounds** (``benchbounds``): the same three processes and hops with the real wire format in
  struct only, the real codec, the real codec and cores, and the cores behind struct only, but no
  endpoint and no daemon glue, in every round: where the loop's time over the floor goes.
- **simulator**: wall time of the default ``simulate`` experiment (algorithm1 only, and every
  algorithm), and trials per second of the in-process closed loop.
- **optimum**: the exact optimum for one position at M = 127 ... 16384 elements (best of several
  repeats, with the time per M log2 M), and for the default scan's positions in one call.
- **memory**: peak resident memory (VmHWM) of each daemon during the loop.
- **codec**: encode and decode time of each message of a trial (``ris_core.protocol``), in this
  process, without and with the authentication tag.

Per-trial timestamps: the ue-agent is started through a thin wrapper (this module run with
``RIS_BENCH_DAEMON`` set) that times ``UdpEndpoint.request`` in that process and writes the
timings when the daemon exits (with ``--profile``, every daemon runs under it and pyinstrument). The
uvloop comparison sets the daemons' own ``network.event_loop: uvloop``, as a user would.
This module imports only the standard library and numpy at the top, so the wrapper adds nothing
measurable to a daemon's memory.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import importlib
import importlib.util
import json
import math
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "BenchPlan",
    "run_bench",
    "bench_loop",
    "bench_floor",
    "bench_simulator",
    "bench_optimum",
    "bench_codec",
    "trial_latencies",
    "machine_info",
    "format_table",
    "register",
    "floor_node_main",
    "run_three_nodes",
    "run_node",
    "profile_loop",
    "TARGETS",
]

ENV_DAEMON = "RIS_BENCH_DAEMON"  # module of the daemon the wrapper runs
ENV_TIMING = "RIS_BENCH_TIMING"  # where the wrapper writes request timings (ue-agent)
ENV_PROFILE = "RIS_BENCH_PROFILE"  # a directory: run the daemon under pyinstrument, report there

HOPS_PER_TRIAL = 6

# The targets; reported next to the figures, never asserted.
TARGETS = {
    "loop_trials_per_s_min": 2000.0,
    "loop_floor_ratio_max": 1.3,
    "simulate_algorithm1_s_max": 2.0,
    "optimum_16384_ms_max": 20.0,
    "optimum_scan_ms_max": 100.0,
    "daemon_vm_hwm_mb_max": 100.0,
}


@dataclass(frozen=True)
class BenchPlan:
    """How much to measure. ``quick()`` is the reduced version the tests run."""

    loop_points: tuple[int, int] = (4, 5)  # scan grid of the loop (every position triggers)
    loop_max_trials: int = 100
    floor_warmup: int = 200
    sim_points: tuple[int, int] | None = None  # None: the default scan (1380 positions)
    sim_all_algorithms: bool = True
    optimum_sizes: tuple[int, ...] = (127, 1024, 4096, 16384)
    optimum_repeats: int = 15
    optimum_scan_repeats: int = 7
    codec_number: int = 2000  # calls per timing of one message's encode or decode
    uvloop: bool | None = None  # None: measure it when uvloop is importable
    rounds: int = 3  # loop and floor, one after the other, this many times: the median round counts
    bounds: bool = True  # each round also runs the bounds of ris_testbed.benchbounds (struct, codec, cores, lean, txn)
    quick: bool = False

    @classmethod
    def quick_plan(cls) -> "BenchPlan":
        return cls(loop_points=(2, 2), loop_max_trials=50, floor_warmup=50, sim_points=(6, 8),
                   optimum_repeats=3, optimum_scan_repeats=2, codec_number=300, uvloop=False, rounds=1,
                   quick=True)

    @property
    def loop_trials(self) -> int:
        return self.loop_points[0] * self.loop_points[1] * self.loop_max_trials


# --- small helpers ---------------------------------------------------------------------------------


def _best_of(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """Shortest wall time and shortest CPU time of ``repeats`` calls, in seconds.

    The minimum is the figure least disturbed by other load; the CPU time (this thread's) shows
    how much of the wall time was waiting for a CPU on a busy machine.
    """
    wall = cpu = math.inf
    for _ in range(max(1, repeats)):
        t0, c0 = time.perf_counter(), time.thread_time()
        fn()
        wall = min(wall, time.perf_counter() - t0)
        cpu = min(cpu, time.thread_time() - c0)
    return wall, cpu


def proc_cpu_s(pid: int) -> float:
    """User + system CPU time of a process so far, in seconds (from /proc/PID/stat)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def proc_memory_kb(pid: int | str = "self") -> dict[str, int]:
    """VmHWM (peak resident) and VmRSS of a process, in kB, from /proc/PID/status."""
    out = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            key, _, value = line.partition(":")
            if key in ("VmHWM", "VmRSS"):
                out[key] = int(value.split()[0])
    return out


def _latency_stats(latency_ns: np.ndarray, span_ns: int) -> dict:
    lat_ms = np.asarray(latency_ns, dtype=float) / 1e6
    p50, p99 = np.percentile(lat_ms, [50, 99])
    return {
        "trials": int(lat_ms.size),
        "trials_per_s": round(lat_ms.size / (span_ns / 1e9), 1),
        "latency_p50_ms": round(float(p50), 4),
        "latency_p99_ms": round(float(p99), 4),
        "latency_mean_ms": round(float(lat_ms.mean()), 4),
    }


def machine_info() -> dict:
    """What the figures were measured on."""
    cpu = "unknown"
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    try:
        import uvloop  # noqa: F401

        uv = getattr(sys.modules["uvloop"], "__version__", "installed")
    except ImportError:
        uv = None
    return {
        "nproc": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "cpu": cpu,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "uvloop": uv,
        "platform": platform.platform(),
        "loadavg_at_start": [round(x, 2) for x in os.getloadavg()],
        "openblas_coretype": os.environ.get("OPENBLAS_CORETYPE"),
    }


# --- the wrapper a daemon runs under (timings, profile) -------------------------------------------


def _install_request_timer(events: list, cpu_span: list) -> None:
    """Record (request type, start ns, end ns, reply type) of every request this process makes,
    and the process's CPU time at the first request and after the last reply."""
    from ris_core.udp import UdpEndpoint

    original = UdpEndpoint.request
    clock = time.perf_counter_ns

    async def request(self, addr, message, **kwargs):
        t0 = clock()
        if not events:
            cpu_span[0] = time.process_time()
        dg = await original(self, addr, message, **kwargs)
        events.append((type(message).__name__, t0, clock(), type(dg.message).__name__))
        cpu_span[1] = time.process_time()
        return dg

    UdpEndpoint.request = request


def _wrapped_daemon_main(argv: Sequence[str]) -> int:
    """Run the daemon named by ``RIS_BENCH_DAEMON`` with ``argv``, as its console script would."""
    module = importlib.import_module(os.environ[ENV_DAEMON])
    timing = os.environ.get(ENV_TIMING)
    events: list = []
    cpu_span = [0.0, 0.0]
    if timing:
        _install_request_timer(events, cpu_span)
    profiler = None
    if os.environ.get(ENV_PROFILE):
        from pyinstrument import Profiler

        # Statistical, whole thread (event loop internals included): where a daemon's time goes.
        profiler = Profiler(interval=0.0002, async_mode="disabled")
        profiler.start()
    try:
        return module.main(list(argv))
    finally:
        if profiler is not None:
            profiler.stop()
            out = Path(os.environ[ENV_PROFILE])
            out.mkdir(parents=True, exist_ok=True)
            name = os.environ[ENV_DAEMON].split(".")[0]
            (out / f"{name}.txt").write_text(profiler.output_text(unicode=False, color=False, show_all=False))
            (out / f"{name}.html").write_text(profiler.output_html())
        if timing:
            doc = {"requests": events, "memory_kb": proc_memory_kb(), "cpu_s": cpu_span[1] - cpu_span[0]}
            Path(timing).write_text(json.dumps(doc))


def trial_latencies(requests: Sequence[Sequence]) -> tuple[np.ndarray, int]:
    """Per-trial latency (ns) from the ue-agent's request timings, and the span of the scan (ns).

    A trial is the request to the controller (Trigger or Feedback) whose reply is TrialReady,
    through the Measure that follows it, until its Readings arrive: the six hops of the floor.
    """
    lat = []
    started = None
    for kind, t0, t1, reply in requests:
        if kind in ("Trigger", "Feedback"):
            started = t0 if reply == "TrialReady" else None
        elif kind == "Measure" and started is not None:
            lat.append(t1 - started)
            started = None
    if not requests:
        return np.zeros(0), 0
    return np.asarray(lat, dtype=np.int64), int(requests[-1][2] - requests[0][1])


# --- loop: the three daemons -----------------------------------------------------------------------


def _loop_config(points: tuple[int, int], max_trials: int) -> dict:
    from ris_core.config import load_config

    cfg = load_config(None)
    cfg["scan"]["points"] = list(points)
    cfg["controller"]["max_trials"] = max_trials
    cfg["controller"]["early_stop"] = False
    cfg["controller"]["algorithm"] = "algorithm1"
    for key in ("switching_time_s", "measurement_time_s", "positioner_speed_m_s"):
        cfg["emulator"][key] = 0.0
    return cfg


LOOP_THRESHOLD_DBM = 100.0  # far above any received power: every position triggers


def bench_loop(workdir: Path, points: tuple[int, int], max_trials: int, *, use_uvloop: bool = False,
               timeout_s: float = 600.0, profile_dir: Path | None = None) -> dict:
    """Run one scan through the three daemons; latency, throughput and memory.

    With ``profile_dir`` every daemon runs under pyinstrument and writes its report there (the
    figures of such a run are the profiled daemons', slower than without)."""
    from unittest import mock

    from . import procs
    from .procs import DaemonSet, run_config

    workdir.mkdir(parents=True, exist_ok=True)
    cfg = _loop_config(points, max_trials)
    cfg["network"]["event_loop"] = "uvloop" if use_uvloop else "asyncio"  # what a user would set
    config_path = run_config(cfg, workdir / "run-config.yaml")
    timing = workdir / "ue-timing.json"
    timing.unlink(missing_ok=True)
    # The wrapped daemons are started under names of their own (their own log files too).
    wrapped = {f"bench_{name}": "ris_testbed.bench" for name in procs.DAEMONS}
    base_env = {}
    if profile_dir is not None:
        base_env[ENV_PROFILE] = str(profile_dir)
    with mock.patch.dict(procs.DAEMONS, wrapped), DaemonSet(config_path, workdir / "logs") as daemons:
        names = {}
        for name in ("emulator", "controller"):
            names[name] = f"bench_{name}" if profile_dir is not None else name
            daemons.env = {**os.environ, **base_env, ENV_DAEMON: procs.DAEMONS[name]}
            daemons.start(names[name])
        names["ue_agent"] = "bench_ue_agent"
        daemons.env = {**os.environ, **base_env, ENV_DAEMON: procs.DAEMONS["ue_agent"], ENV_TIMING: str(timing)}
        cpu0 = {name: proc_cpu_s(daemons.procs[names[name]].pid) for name in ("emulator", "controller")}
        t0 = time.perf_counter()
        daemons.start(names["ue_agent"], "--threshold-dbm", str(LOOP_THRESHOLD_DBM), "--out", str(workdir),
                      "--fresh")
        code = daemons.wait(names["ue_agent"], timeout_s)
        wall_s = time.perf_counter() - t0
        if code != 0:
            raise RuntimeError(f"ue-agent exited with status {code}: {daemons.tail(names['ue_agent'])}")
        # sampled at the end, before stopping
        memory = {name: proc_memory_kb(daemons.procs[names[name]].pid) for name in ("emulator", "controller")}
        cpu = {name: proc_cpu_s(daemons.procs[names[name]].pid) - cpu0[name] for name in ("emulator", "controller")}
        codes = daemons.stop()
    bad = {k: v for k, v in codes.items() if v not in (0, None)}
    if bad:
        raise RuntimeError(f"daemons did not stop cleanly: {bad}")
    doc = json.loads(timing.read_text())
    memory["ue_agent"] = doc["memory_kb"]
    latency_ns, span_ns = trial_latencies(doc["requests"])
    if latency_ns.size == 0:
        raise RuntimeError("the ue-agent recorded no trials")
    out = _latency_stats(latency_ns, span_ns)
    out.update({
        "positions": points[0] * points[1],
        "expected_trials": points[0] * points[1] * max_trials,
        "scan_s": round(span_ns / 1e9, 4),
        "ue_process_wall_s": round(wall_s, 3),  # includes interpreter start and imports
        "event_loop": "uvloop" if use_uvloop else "asyncio",
    })
    cpu["ue_agent"] = doc["cpu_s"]
    # CPU per trial of each daemon: what the code costs, apart from waiting for a CPU or a peer
    # (clock-tick resolution, 10 ms per daemon over the whole scan)
    out["cpu_us_per_trial"] = {name: round(c * 1e6 / latency_ns.size, 1) for name, c in cpu.items()}
    mem = {name: {"vm_hwm_mb": round(m["VmHWM"] / 1024, 1), "vm_rss_mb": round(m["VmRSS"] / 1024, 1)}
           for name, m in memory.items()}
    return {"loop": out, "memory": mem}


# --- floor: bare asyncio UDP request/response over the same hops -------------------------------------


def datagram_sizes(cfg: dict | None = None) -> dict[str, int]:
    """Bytes of the six datagrams of one trial, encoded with the real protocol (no auth tag)."""
    from ris_core.config import load_config
    from ris_core.protocol import Applied, Apply, Feedback, Measure, Readings, Role, TrialReady, encode
    from ris_core.signal_model import layout_from_config

    cfg = cfg or load_config(None)
    m = layout_from_config(cfg).num_elements
    states = np.zeros(m, dtype=np.uint8)
    n = cfg["scan"]["repeats"]
    msgs = {
        "feedback": (Feedback(1, 1, True, False), Role.UE),
        "apply": (Apply(1, states, 1), Role.CONTROLLER),
        "applied": (Applied(1, states, 1), Role.EMULATOR),
        "trial_ready": (TrialReady(1, 2, "G1_10"), Role.CONTROLLER),
        "measure": (Measure(1, 2, n), Role.UE),
        "readings": (Readings(1, 2, tuple([-60.0] * n), -60.0), Role.EMULATOR),
    }
    return {k: len(encode(msg, role=role, boot_id=1, seq=1, txn_id=1)) for k, (msg, role) in msgs.items()}


def _pad(tag: bytes, ident: bytes, size: int) -> bytes:
    return tag + ident + bytes(max(0, size - 1 - len(ident)))


class _FloorProtocol(asyncio.DatagramProtocol):
    def __init__(self, on_datagram: Callable[[bytes, tuple], None]) -> None:
        self.on_datagram = on_datagram
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:
        self.on_datagram(data, addr)


async def _floor_node(role: str, spec: dict) -> int:
    loop = asyncio.get_running_loop()
    ports, sizes = spec["ports"], spec["sizes"]
    addr = {name: ("127.0.0.1", port) for name, port in ports.items()}
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    waiting: dict[bytes, asyncio.Future] = {}
    proto = _FloorProtocol(lambda data, src: None)
    transport, _ = await loop.create_datagram_endpoint(lambda: proto, local_addr=addr[role])
    # the daemons' receive size: with asyncio's 256 KiB default each read here could cost an
    # mmap/munmap pair that the daemons do not pay (see ris_core.udp.bound_receive_size)
    from ris_core.udp import bound_receive_size

    bound_receive_size(transport)

    if role == "ris":  # the RIS and the sounder: answer at once
        def on_datagram(data: bytes, src) -> None:
            if data[:1] == b"A":
                transport.sendto(_pad(b"a", data[1:5], sizes["applied"]), addr["ctl"])
            elif data[:1] == b"M":
                transport.sendto(_pad(b"r", data[1:5], sizes["readings"]), addr["ue"])
    elif role == "ctl":  # the controller: a Feedback becomes an Apply; its Applied, a TrialReady
        def on_datagram(data: bytes, src) -> None:
            if data[:1] == b"F":
                transport.sendto(_pad(b"A", data[1:5], sizes["apply"]), addr["ris"])
            elif data[:1] == b"a":
                transport.sendto(_pad(b"t", data[1:5], sizes["trial_ready"]), addr["ue"])
    else:  # the UE: the client, one trial at a time
        def on_datagram(data: bytes, src) -> None:
            fut = waiting.pop(data[:5], None)
            if fut is not None and not fut.done():
                fut.set_result(data)
    proto.on_datagram = on_datagram
    print("ready", flush=True)
    if role != "ue":
        await stop.wait()
        transport.close()
        return 0

    retransmissions = 0

    async def ask(tag: bytes, reply_tag: bytes, ident: bytes, size: int, to) -> None:
        nonlocal retransmissions
        for _ in range(8):
            fut = loop.create_future()
            waiting[reply_tag + ident] = fut
            transport.sendto(_pad(tag, ident, size), to)
            try:
                await asyncio.wait_for(fut, 1.0)
                return
            except asyncio.TimeoutError:  # a datagram lost on loopback: rare, counted
                retransmissions += 1
        raise RuntimeError("floor: no reply after 8 tries")

    lat = np.zeros(spec["trials"], dtype=np.int64)
    clock = time.perf_counter_ns
    t_first = 0
    cpu_first = 0.0
    for i in range(spec["warmup"] + spec["trials"]):
        ident = (i & 0xFFFFFFFF).to_bytes(4, "big")
        t0 = clock()
        if i == spec["warmup"]:
            t_first, cpu_first = t0, time.process_time()
        await ask(b"F", b"t", ident, sizes["feedback"], addr["ctl"])
        await ask(b"M", b"r", ident, sizes["measure"], addr["ris"])
        if i >= spec["warmup"]:
            lat[i - spec["warmup"]] = clock() - t0
    span = clock() - t_first
    cpu = time.process_time() - cpu_first
    transport.close()
    print(json.dumps({"latency_ns": lat.tolist(), "span_ns": span, "retransmissions": retransmissions,
                      "memory_kb": proc_memory_kb(), "cpu_s": cpu}), flush=True)
    return 0


def run_node(argv: Sequence[str], node: Callable[[str, dict], Any]) -> int:
    """Run ``node(role, spec)`` from ``ROLE SPEC_JSON`` (role ue, ctl or ris), on uvloop if the
    spec says so: the entry of one floor or bound process."""
    role, spec = argv[0], json.loads(argv[1])
    if spec.get("uvloop"):
        import uvloop

        asyncio.set_event_loop_policy(uvloop.EventLoopPolicy())
    return asyncio.run(node(role, spec))


def floor_node_main(argv: Sequence[str]) -> int:
    """Entry of one floor process: ``ROLE SPEC_JSON``."""
    return run_node(argv, _floor_node)


_FLOOR_BOOT = "import sys; from ris_testbed.bench import floor_node_main; sys.exit(floor_node_main(sys.argv[1:]))"


def run_three_nodes(boot: str, spec: dict, *, timeout_s: float) -> tuple[dict, dict[str, float]]:
    """Start the ris, ctl and ue processes of the floor or a bound (``python -c boot ROLE SPEC``,
    each on a port of its own added to ``spec``), wait for the ue's result, stop them all.

    Returns the ue's last output line (JSON) and the CPU seconds the ris and ctl used from the
    moment the ctl was ready."""
    from .procs import free_udp_ports

    spec = {**spec, "ports": dict(zip(("ue", "ctl", "ris"), free_udp_ports(3)))}
    procs: dict[str, subprocess.Popen] = {}
    try:
        for role in ("ris", "ctl", "ue"):
            procs[role] = p = subprocess.Popen(
                [sys.executable, "-c", boot, role, json.dumps(spec)],
                stdout=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True,
            )
            line = p.stdout.readline()
            if line.strip() != "ready":
                raise RuntimeError(f"{role} node did not start (status {p.poll()})")
            if role == "ctl":
                cpu0 = {r: proc_cpu_s(procs[r].pid) for r in ("ris", "ctl")}
        out, _ = procs["ue"].communicate(timeout=timeout_s)
        if procs["ue"].returncode != 0:
            raise RuntimeError(f"ue node exited with status {procs['ue'].returncode}")
        cpu = {r: proc_cpu_s(procs[r].pid) - cpu0[r] for r in ("ris", "ctl")}
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.terminate()
        for p in procs.values():
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
            if p.stdout:
                p.stdout.close()
    return json.loads(out.strip().splitlines()[-1]), cpu


def bench_floor(trials: int, *, warmup: int = 200, sizes: dict[str, int] | None = None,
                use_uvloop: bool = False, timeout_s: float = 300.0) -> dict:
    """The six hops of a trial as bare asyncio UDP between three processes."""
    sizes = sizes or datagram_sizes()
    spec = {"sizes": sizes, "trials": trials, "warmup": warmup, "uvloop": use_uvloop}
    # the CPU includes the warm-up trials (their share is small and the same for both nodes)
    doc, cpu = run_three_nodes(_FLOOR_BOOT, spec, timeout_s=timeout_s)
    res = _latency_stats(np.asarray(doc["latency_ns"]), doc["span_ns"])
    n_all = trials + warmup
    res["cpu_us_per_trial"] = {"emulator": round(cpu["ris"] * 1e6 / n_all, 1),
                               "controller": round(cpu["ctl"] * 1e6 / n_all, 1),
                               "ue_agent": round(doc["cpu_s"] * 1e6 / trials, 1)}
    res.update({"hops_per_trial": HOPS_PER_TRIAL, "datagram_bytes": sizes, "retransmissions": doc["retransmissions"],
                "event_loop": "uvloop" if use_uvloop else "asyncio",
                "ue_vm_hwm_mb": round(doc["memory_kb"]["VmHWM"] / 1024, 1)})
    return res


# --- simulator ---------------------------------------------------------------------------------------


def _sim_config(points: tuple[int, int] | None, algorithms: list[str]) -> dict:
    from ris_core.config import load_config

    cfg = load_config(None)
    if points is not None:
        cfg["scan"]["points"] = list(points)
    cfg["experiment"]["algorithms"] = algorithms
    # the codebook is built in the run, not read from a cache this machine happens to have
    cfg["controller"]["codebook"]["disk_cache"] = False
    return cfg


def in_process_loop(points: tuple[int, int], max_trials: int) -> tuple[int, float]:
    """Trials and seconds of one scan through the cores in process (every position triggers)."""
    from channel_emulator.core import EmulatorCore
    from ris_controller.core import build_controller
    from ris_core.scan import scan_positions
    from ris_core.signal_model import SignalModel, layout_from_config
    from ue_agent import core as ue

    from .simulate import make_sounder, run_closed_loop

    cfg = _loop_config(points, max_trials)
    layout = layout_from_config(cfg)
    model = SignalModel.from_config(cfg, layout=layout)
    positions = scan_positions(cfg)
    phasors = model.element_phasors(positions)
    trials = [0]

    def on_trial(rec) -> None:
        trials[0] += 1

    controller = build_controller(cfg, layout)
    ue_core = ue.UeCore(positions, LOOP_THRESHOLD_DBM, cfg["scan"]["repeats"])
    t0 = time.perf_counter()
    run_closed_loop(controller, ue_core, EmulatorCore(model, make_sounder(cfg, model)), phasors,
                    on_trial=on_trial, on_position=lambda rec: None)
    return trials[0], time.perf_counter() - t0


def bench_simulator(plan: BenchPlan, workdir: Path) -> dict:
    """Wall time of the ``simulate`` experiment (plots off) and the in-process loop's speed."""
    from .simulate import algorithms_of, run_simulation

    out: dict = {}
    variants = [("algorithm1", ["algorithm1"])]
    if plan.sim_all_algorithms:
        variants.append(("all_algorithms", ["all"]))
    for name, algs in variants:
        cfg = _sim_config(plan.sim_points, algs)
        t0 = time.perf_counter()
        summary = run_simulation(cfg, workdir / f"simulate-{name}", plots=False, log=lambda *a, **k: None)
        out[f"{name}_s"] = round(time.perf_counter() - t0, 3)
        out[f"{name}_list"] = algorithms_of(cfg)
        out["positions"] = summary["positions"]
        out["thresholds"] = len(cfg["experiment"]["thresholds_dbm"])
    trials, seconds = in_process_loop(plan.loop_points, plan.loop_max_trials)
    out["in_process_trials"] = trials
    out["in_process_trials_per_s"] = round(trials / seconds, 1)
    return out


# --- optimum -----------------------------------------------------------------------------------------

_OPTIMUM_LAYOUTS = {127: "hexagonal-127", 1024: "rectangular-32x32", 4096: "rectangular-64x64",
                    16384: "rectangular-128x128"}


def _layout_for(m: int) -> str:
    if m in _OPTIMUM_LAYOUTS:
        return _OPTIMUM_LAYOUTS[m]
    side = math.isqrt(m)
    if side * side != m:
        raise ValueError(f"no built-in layout with {m} elements (use a square number)")
    return f"rectangular-{side}x{side}"


# the six datagrams of a trial, and Trigger (the first request of an adaptation)
CODEC_TRIAL_MESSAGES = ("feedback", "apply", "applied", "trial_ready", "measure", "readings")


def bench_codec(number: int = 2000, repeats: int = 5) -> dict:
    """Encode and decode time per message, best of ``repeats`` timings of ``number`` calls, in us.

    The messages are those of one trial on the default layout (127 one-bit elements, 5 readings),
    with the daemons' header values; ``decode_auth_us`` includes the HMAC check (32-byte key).
    ``trial_*_us`` sum the six datagrams of a trial (each is encoded once and decoded once).
    """
    import timeit

    from ris_core.protocol import (
        Applied, Apply, Feedback, Measure, Readings, Role, TrialReady, Trigger, decode, encode,
    )

    rng = np.random.default_rng(0)
    states = rng.integers(0, 2, 127, dtype=np.uint8)
    readings = tuple(float(x) for x in rng.uniform(-80.0, -50.0, 5))
    cases = {
        "feedback": (Feedback(1, 3, True, False), Role.UE),
        "apply": (Apply(1, states, 1), Role.CONTROLLER),
        "applied": (Applied(1, states, 1), Role.EMULATOR),
        "trial_ready": (TrialReady(1, 4, "G1_10"), Role.CONTROLLER),
        "measure": (Measure(1, 2, len(readings)), Role.UE),
        "readings": (Readings(1, 2, readings, -61.5), Role.EMULATOR),
        "trigger": (Trigger(1), Role.UE),
    }
    key = bytes(range(32))
    header = {"boot_id": 1734100000000000, "seq": 42, "txn_id": 0x1A2B3C4D}

    def best_us(fn: Callable[[], object]) -> float:
        return round(min(timeit.Timer(fn).repeat(repeat=max(1, repeats), number=number)) / number * 1e6, 3)

    out: dict[str, dict] = {}
    for name, (msg, role) in cases.items():
        plain = encode(msg, role=role, **header)
        tagged = encode(msg, role=role, key=key, **header)
        if decode(plain).message != msg:  # a codec that does not round-trip has no speed
            raise RuntimeError(f"codec: {name} does not round-trip")
        out[name] = {
            "bytes": len(plain),
            "encode_us": best_us(lambda: encode(msg, role=role, **header)),
            "decode_us": best_us(lambda: decode(plain)),
            "encode_auth_us": best_us(lambda: encode(msg, role=role, key=key, **header)),
            "decode_auth_us": best_us(lambda: decode(tagged, key=key, require_auth=True)),
        }
    trial = {f"trial_{k}": round(sum(out[m][k] for m in CODEC_TRIAL_MESSAGES), 2)
             for k in ("encode_us", "decode_us", "encode_auth_us", "decode_auth_us")}
    return {"messages": out, **trial, "number": number, "repeats": repeats}


def bench_optimum(sizes: Sequence[int], repeats: int, scan_repeats: int) -> dict:
    """Time of the exact optimum at one position for each M, and for the default scan."""
    import copy

    from ris_core.config import DEFAULTS
    from ris_core.layout import load_layout
    from ris_core.optimum import optimum_states
    from ris_core.scan import scan_positions
    from ris_core.signal_model import SignalModel

    cfg = copy.deepcopy(DEFAULTS)
    single = []
    position = scan_positions(cfg)[len(scan_positions(cfg)) // 2]
    for m in sizes:
        layout = load_layout(_layout_for(m), element_spacing_m=cfg["scenario"]["ris"]["element_spacing_m"])
        model = SignalModel.from_config(cfg, layout=layout)
        v = model.element_phasors(position)
        g = model.state_coefficients()
        optimum_states(v, g)  # warm caches
        t, cpu = _best_of(lambda: optimum_states(v, g), repeats)
        single.append({"m": layout.num_elements, "layout": layout.name, "time_ms": round(t * 1e3, 4),
                       "cpu_ms": round(cpu * 1e3, 4), "ns_per_m_log2_m": round(t * 1e9 / (m * math.log2(m)), 3)})
    model = SignalModel.from_config(cfg)
    v = model.element_phasors(scan_positions(cfg))
    g = model.state_coefficients()
    t, cpu = _best_of(lambda: optimum_states(v, g), scan_repeats)
    return {"single": single, "scan": {"positions": int(v.shape[0]), "m": int(v.shape[1]),
                                       "time_ms": round(t * 1e3, 3), "cpu_ms": round(cpu * 1e3, 3),
                                       "repeats": scan_repeats},
            "repeats": repeats}


# --- the whole run -----------------------------------------------------------------------------------


def _uvloop_available() -> bool:
    try:
        import uvloop  # noqa: F401
    except ImportError:
        return False
    return True


def run_bench(plan: BenchPlan, workdir: Path | None = None, *, echo: Callable[[str], None] = lambda s: None) -> dict:
    """Every figure, measured in this run. ``workdir`` keeps the daemons' logs (default: temporary)."""
    with contextlib.ExitStack() as stack:
        if workdir is None:
            workdir = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="ris-bench-")))
        result: dict = {"machine": machine_info(), "quick": plan.quick, "targets": TARGETS}
        echo("bench: codec")
        result["codec"] = bench_codec(plan.codec_number)
        echo("bench: optimum")
        result["optimum"] = bench_optimum(plan.optimum_sizes, plan.optimum_repeats, plan.optimum_scan_repeats)
        echo(f"bench: loop (three daemons on 127.0.0.1) and floor (bare asyncio UDP, same hops), "
             f"{plan.rounds} round(s)")
        result.update(_loop_rounds(plan, workdir / "loop", use_uvloop=False))
        use_uv = _uvloop_available() if plan.uvloop is None else plan.uvloop
        if use_uv:
            echo("bench: loop and floor under uvloop")
            result["uvloop"] = _loop_rounds(plan, workdir / "loop-uvloop", use_uvloop=True)
        echo("bench: simulator")
        result["simulator"] = bench_simulator(plan, workdir)
    return result


def _loop_rounds(plan: BenchPlan, workdir: Path, *, use_uvloop: bool) -> dict:
    """Loop then floor, ``plan.rounds`` times; the round with the median ratio is reported.

    The machine's speed drifts with its neighbours' load by more than the effects measured here
    (the floor alone moved by 25 % between runs); a loop and a floor measured back to back see
    about the same machine, and the median of a few such pairs is what the ratio target is
    checked on. Every round's figures are kept under ``rounds``."""
    rounds = []
    for r in range(max(1, plan.rounds)):
        loop = bench_loop(workdir / f"round-{r + 1}", plan.loop_points, plan.loop_max_trials, use_uvloop=use_uvloop)
        floor = bench_floor(loop["loop"]["trials"], warmup=plan.floor_warmup, use_uvloop=use_uvloop)
        rd = {"loop": loop["loop"], "floor": floor, "memory": loop["memory"], "ratio": _ratios(loop["loop"], floor)}
        if plan.bounds:
            from .benchbounds import LEVELS, bench_bound

            rd["bounds"] = {}
            for level in LEVELS:
                b = bench_bound(level, plan.loop_points, plan.loop_max_trials, loop["loop"]["trials"],
                                use_uvloop=use_uvloop)
                b["ratio"] = _ratios(b, floor)
                rd["bounds"][level] = b
        rounds.append(rd)
    ordered = sorted(rounds, key=lambda x: x["ratio"]["latency_p50"])
    median = dict(ordered[len(ordered) // 2])  # of an even count, the worse of the middle two
    # memory: the largest of any round (the target is a ceiling)
    median["memory"] = {name: max((rd["memory"][name] for rd in rounds), key=lambda m: m["vm_hwm_mb"])
                        for name in median["memory"]}
    median["rounds"] = [{"loop_trials_per_s": rd["loop"]["trials_per_s"], "loop_p50_ms": rd["loop"]["latency_p50_ms"],
                         "floor_trials_per_s": rd["floor"]["trials_per_s"], "floor_p50_ms": rd["floor"]["latency_p50_ms"],
                         "ratio_p50": rd["ratio"]["latency_p50"],
                         **{f"{level}_bound_p50_ms": b["latency_p50_ms"] for level, b in rd.get("bounds", {}).items()}}
                        for rd in rounds]
    return median


def _ratios(loop: dict, floor: dict) -> dict:
    return {
        "latency_p50": round(loop["latency_p50_ms"] / floor["latency_p50_ms"], 3),
        "latency_p99": round(loop["latency_p99_ms"] / floor["latency_p99_ms"], 3),
        "throughput": round(floor["trials_per_s"] / loop["trials_per_s"], 3),
    }


def format_table(r: dict) -> str:
    """The figures as a plain-text table (value, target, and whether it is met)."""
    t = r["targets"]
    rows: list[tuple[str, str, str, str]] = []

    def row(section: str, figure: str, value: str, target: str = "", ok: bool | None = None) -> None:
        mark = "" if ok is None else ("ok" if ok else "MISSED")
        rows.append((section, figure, value, f"{target} {mark}".strip()))

    def loop_rows(prefix: str, loop: dict, floor: dict, ratio: dict, rounds: list) -> None:
        row(prefix, "trials/s", f"{loop['trials_per_s']:.0f}", f">= {t['loop_trials_per_s_min']:.0f}",
            loop["trials_per_s"] >= t["loop_trials_per_s_min"])
        row(prefix, "trial latency p50 / p99", f"{loop['latency_p50_ms']:.3f} / {loop['latency_p99_ms']:.3f} ms")
        cpu = " / ".join(f"{loop['cpu_us_per_trial'][n]:.0f}" for n in ("emulator", "controller", "ue_agent"))
        row(prefix, "CPU per trial emulator / controller / ue", f"{cpu} us")
        row(f"{prefix} floor", "trials/s", f"{floor['trials_per_s']:.0f}")
        cpu = " / ".join(f"{floor['cpu_us_per_trial'][n]:.0f}" for n in ("emulator", "controller", "ue_agent"))
        row(f"{prefix} floor", "CPU per trial ris / ctl / ue", f"{cpu} us")
        row(f"{prefix} floor", "trial latency p50 / p99",
            f"{floor['latency_p50_ms']:.3f} / {floor['latency_p99_ms']:.3f} ms")
        row(prefix, "loop/floor (p50 latency)", f"{ratio['latency_p50']:.2f}", f"<= {t['loop_floor_ratio_max']}",
            ratio["latency_p50"] <= t["loop_floor_ratio_max"])
        row(prefix, "floor/loop (trials/s)", f"{ratio['throughput']:.2f}")
        if len(rounds) > 1:
            row(prefix, "loop/floor of each round (median above)",
                ", ".join(f"{rd['ratio_p50']:.2f}" for rd in rounds))

    def bound_rows(prefix: str, bounds: dict) -> None:
        what = {"struct": "real wire format, struct only, no endpoint", "codec": "real codec only, no endpoint",
                "cores": "real codec and cores, no endpoint", "lean": "struct codec and real cores, no endpoint",
                "txn": "lean + real transactions and reply cache"}
        for level, b in bounds.items():
            row(f"{prefix} bound", f"{what.get(level, level)}: p50, /floor, trials/s",
                f"{b['latency_p50_ms']:.3f} ms, {b['ratio']['latency_p50']:.2f}, {b['trials_per_s']:.0f}")

    lp = r["loop"]
    row("loop", "scan", f"{lp['positions']} positions, {lp['trials']} trials, {lp['scan_s']:.2f} s")
    loop_rows("loop", lp, r["floor"], r["ratio"], r.get("rounds", []))
    bound_rows("loop", r.get("bounds", {}))  # absent from results written before the bounds existed
    for name, mem in r["memory"].items():
        row("memory", f"{name} VmHWM", f"{mem['vm_hwm_mb']:.1f} MB", f"< {t['daemon_vm_hwm_mb_max']:.0f} MB",
            mem["vm_hwm_mb"] < t["daemon_vm_hwm_mb_max"])
    row("memory", "floor process VmHWM (reference)", f"{r['floor']['ue_vm_hwm_mb']:.1f} MB")
    if "uvloop" in r:
        uv = r["uvloop"]
        loop_rows("uvloop", uv["loop"], uv["floor"], uv["ratio"], uv.get("rounds", []))
        bound_rows("uvloop", uv.get("bounds", {}))
    s = r["simulator"]
    full = s["positions"] == 1380  # the target is for the default scan, not --quick's reduced one
    row("simulator", f"simulate algorithm1 ({s['positions']} pos x {s['thresholds']} thr)", f"{s['algorithm1_s']:.2f} s",
        f"<= {t['simulate_algorithm1_s_max']} s" if full else "", s["algorithm1_s"] <= t["simulate_algorithm1_s_max"]
        if full else None)
    if "all_algorithms_s" in s:
        row("simulator", f"simulate all ({', '.join(s['all_algorithms_list'])})", f"{s['all_algorithms_s']:.2f} s")
    row("simulator", "in-process loop trials/s", f"{s['in_process_trials_per_s']:.0f}")
    if "codec" in r:  # absent from results written before the codec section existed
        c = r["codec"]
        for name, e in c["messages"].items():
            row("codec", f"{name} ({e['bytes']} B) encode / decode, with auth",
                f"{e['encode_us']:.1f} / {e['decode_us']:.1f} us, {e['encode_auth_us']:.1f} / "
                f"{e['decode_auth_us']:.1f} us")
        row("codec", "six datagrams of a trial: encode / decode, with auth",
            f"{c['trial_encode_us']:.1f} / {c['trial_decode_us']:.1f} us, {c['trial_encode_auth_us']:.1f} / "
            f"{c['trial_decode_auth_us']:.1f} us")
    o = r["optimum"]
    for e in o["single"]:
        ok = None if e["m"] != 16384 else e["time_ms"] <= t["optimum_16384_ms_max"]
        target = f"<= {t['optimum_16384_ms_max']:.0f} ms" if e["m"] == 16384 else ""
        row("optimum", f"M = {e['m']} (one position)",
            f"{e['time_ms']:.3f} ms (cpu {e['cpu_ms']:.3f}; {e['ns_per_m_log2_m']:.2f} ns/M log2 M)", target, ok)
    sc = o["scan"]
    row("optimum", f"{sc['positions']} positions, M = {sc['m']}", f"{sc['time_ms']:.1f} ms (cpu {sc['cpu_ms']:.1f})",
        f"<= {t['optimum_scan_ms_max']:.0f} ms", sc["time_ms"] <= t["optimum_scan_ms_max"])
    widths = [max(len(x[i]) for x in rows + [("section", "figure", "value", "target")]) for i in range(4)]
    line = "  ".join(f"{{:<{w}}}" for w in widths)
    m = r["machine"]
    head = (f"ris-testbed bench{' --quick' if r['quick'] else ''}: {m['nproc']} CPUs, {m['cpu']}, "
            f"Python {m['python']}, numpy {m['numpy']}, load {m['loadavg_at_start']}")
    out = [head, line.format("section", "figure", "value", "target"), line.format(*("-" * w for w in widths))]
    out += [line.format(*x).rstrip() for x in rows]
    return "\n".join(out)


def profile_loop(plan: BenchPlan, out_dir: Path, *, use_uvloop: bool = False) -> list[Path]:
    """The loop with every daemon under pyinstrument; returns the reports written to ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="ris-bench-profile-") as work:
        bench_loop(Path(work), plan.loop_points, plan.loop_max_trials, use_uvloop=use_uvloop,
                   profile_dir=out_dir.resolve())
    return sorted(out_dir.glob("*.txt"))


def cmd_bench(args: argparse.Namespace) -> int:
    plan = BenchPlan.quick_plan() if args.quick else BenchPlan()
    if args.uvloop == "on" and not _uvloop_available():
        print("ris-testbed: error: --uvloop on: uvloop is not installed (pip install uvloop)", file=sys.stderr)
        return 2
    if args.profile:
        if importlib.util.find_spec("pyinstrument") is None:
            print("ris-testbed: error: --profile needs pyinstrument (pip install pyinstrument)", file=sys.stderr)
            return 2
        for report in profile_loop(plan, Path(args.profile), use_uvloop=args.uvloop == "on"):
            print(f"wrote {report} (and {report.with_suffix('.html').name})")
        return 0
    if args.uvloop != "auto":
        plan = dataclasses.replace(plan, uvloop=args.uvloop == "on")
    if args.no_bounds:
        plan = dataclasses.replace(plan, bounds=False)
    if args.rounds is not None:
        if args.rounds < 1:
            print("ris-testbed: error: --rounds must be >= 1", file=sys.stderr)
            return 2
        plan = dataclasses.replace(plan, rounds=args.rounds)
    workdir = Path(args.workdir) if args.workdir else None
    result = run_bench(plan, workdir, echo=lambda s: print(s, file=sys.stderr, flush=True))
    if args.out:
        from ris_core.results import write_json_atomic

        write_json_atomic(Path(args.out), result)
    print(format_table(result))
    if args.out:
        print(f"wrote {args.out}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("bench", help="measure the loop, its floor, the simulator, the optimum and memory")
    p.add_argument("--out", default=None, help="write every figure as JSON to this file")
    p.add_argument("--quick", action="store_true", help="a reduced run (small loop, small scan, fewer repeats)")
    p.add_argument("--uvloop", choices=("auto", "on", "off"), default="auto",
                   help="also measure loop and floor under uvloop (auto: if installed and not --quick)")
    p.add_argument("--workdir", default=None, help="keep the daemons' logs and outputs here (default: temporary)")
    p.add_argument("--rounds", type=int, default=None, metavar="N",
                   help="loop and floor back to back N times, the median round reported (default 3, --quick 1)")
    p.add_argument("--no-bounds", action="store_true",
                   help="skip the struct, codec, cores, lean and txn bounds between floor and loop (about 12 s a round)")
    p.add_argument("--profile", default=None, metavar="DIR",
                   help="only run the loop, every daemon under pyinstrument, and write their reports to DIR "
                        "(figures of a profiled run are not the daemons' speed)")
    p.set_defaults(func=cmd_bench)


if __name__ == "__main__":  # pragma: no cover - the wrapper a daemon runs under, or the command
    if os.environ.get(ENV_DAEMON):
        sys.exit(_wrapped_daemon_main(sys.argv[1:]))
    from .cli import main

    sys.exit(main(["bench", *sys.argv[1:]]))
