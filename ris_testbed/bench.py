"""``ris-testbed bench``: the performance figures of the testbed, measured in one run.

- **codec**: encode and decode of each message of a trial, in this process, without and with the tag.
- **cores**: the sans-IO cores in this process, per trial: controller (Algorithm 1), UE, the
  emulator's channel and sounder, and the endpoint core (a trial's three exchanges between two
  ``EndpointCore``, without and with the tag).
- **loop**: the three daemons as processes on 127.0.0.1 (emulator latencies zero, a small scan
  where every position triggers and runs ``max_trials`` trials), without and with authentication:
  trials/s and time per trial from the ue-agent's own ``scan_complete`` log line.
- **floor**: three bare asyncio UDP processes over the same six hops per trial (UE->controller,
  controller->RIS, RIS->controller, controller->UE, UE->sounder, sounder->UE), datagrams of the
  real sizes. loop/floor = floor trials/s / loop trials/s of one round; floor and loop alternate
  for ``rounds`` rounds, the median counts; under uvloop too (``network.event_loop: uvloop``).
- **monitor**: the loop (authenticated, as deployed) with and without the live view attached
  (``network.monitor`` set and a ``ris-testbed watch`` process taking the telemetry), in
  interleaved rounds (with, without, with, ...); the median of each and the overhead between them.
- **memory**: peak resident memory (VmHWM) of each daemon during the loop.
- **simulator**, **optimum**: the offline experiment's wall time; the exact optimum's.
- **point memory**: peak resident memory (ru_maxrss) of one campaign point (``simulate`` of one
  config, serially) in a process of its own, per RIS size, over the default 1,380 positions.

Nothing here reaches into a daemon: the loop runs them as a user would and reads what they report.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import importlib
import importlib.util
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ris_core.errors import RisTestbedError

from .bench_floor import bench_floor, floor_node_main  # noqa: F401 - re-exported
from .bench_units import (  # noqa: F401 - the in-process parts, re-exported
    CODEC_TRIAL_MESSAGES, LOOP_THRESHOLD_DBM, _best_of, _loop_config, bench_codec, bench_cores, bench_endpoint_core,
)

__all__ = ["BenchPlan", "run_bench", "format_table", "register", "TARGETS", "GOALS", "CODEC_TRIAL_MESSAGES",
           "bench_codec", "bench_cores", "bench_endpoint_core", "bench_loop", "bench_floor", "bench_rounds",
           "bench_simulator", "bench_optimum", "floor_node_main"]

HOPS_PER_TRIAL = 6

# Reported next to the figures, never asserted. The ratio is the bar for asyncio without
# authentication; the uvloop loop is held to it against the uvloop floor.
TARGETS = {
    "loop_floor_ratio_max": 1.8,
    "simulate_algorithm1_s_max": 2.0,
    "optimum_16384_ms_max": 20.0,
    "optimum_scan_ms_max": 100.0,
    "daemon_vm_hwm_mb_max": 100.0,
    "point_16384_mb_max": 500.0,
    "monitor_overhead_pct_max": 5.0,  # the loop's rate with the live view attached, against without
}
GOALS = {"loop_floor_ratio": 1.6, "loop_trials_per_s": 2000.0}  # beyond the bar, under uvloop: shown only


@dataclass(frozen=True)
class BenchPlan:
    """How much to measure. ``quick_plan()`` is the reduced version the tests run."""

    loop_points: tuple[int, int] = (4, 5)  # scan grid of the loop (every position triggers)
    loop_max_trials: int = 100
    rounds: int = 3
    uvloop: bool = True  # also floor and loop under uvloop, if installed
    floor_warmup: int = 100
    core_trials: int = 2000
    core_repeats: int = 5  # the fastest of these timings counts
    codec_number: int = 2000  # calls per timing of one message's encode or decode
    sim_points: tuple[int, int] | None = None  # None: the default scan (1380 positions)
    sim_all_algorithms: bool = True
    optimum_sizes: tuple[int, ...] = (127, 1024, 4096, 16384)
    optimum_repeats: int = 15
    optimum_scan_repeats: int = 7
    # campaign points measured for peak memory: (layout, scan points or None for the default scan)
    point_layouts: tuple[tuple[str, tuple[int, int] | None], ...] = (
        ("hexagonal-127", None), ("rectangular-64x64", None), ("rectangular-128x128", None))
    monitor_rounds: int = 5  # with and without the live view, in turn
    # the monitor's runs without the view taken from the asyncio rounds' loop_auth runs (the same
    # loop: authenticated, no monitor, measured just before) instead of run again, as far as there
    # are rounds; --quick's one round is one pair of three-daemon runs fewer
    monitor_without_from_rounds: bool = False
    quick: bool = False

    @classmethod
    def quick_plan(cls) -> "BenchPlan":
        return cls(loop_points=(2, 2), loop_max_trials=50, rounds=1, uvloop=False, floor_warmup=20,
                   core_trials=200, core_repeats=2, codec_number=300, sim_points=(6, 8),
                   optimum_repeats=3, optimum_scan_repeats=2, point_layouts=(("rectangular-32x32", (6, 8)),),
                   monitor_rounds=1, monitor_without_from_rounds=True, quick=True)

    @property
    def loop_trials(self) -> int:
        return self.loop_points[0] * self.loop_points[1] * self.loop_max_trials



def vm_hwm_kb(pid: int) -> int | None:
    """Peak resident memory (VmHWM) of a process in kB; None once it has exited."""
    with contextlib.suppress(OSError), open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    return None


def machine_info() -> dict:
    """What the figures were measured on."""
    cpu = "unknown"
    with contextlib.suppress(OSError):
        cpu = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                    if ln.startswith("model name")), cpu)
    uv = getattr(importlib.import_module("uvloop"), "__version__", "?") if importlib.util.find_spec("uvloop") else None
    return {"nproc": len(os.sched_getaffinity(0)), "cpu": cpu, "python": platform.python_version(),
            "numpy": np.__version__, "uvloop": uv, "platform": platform.platform(),
            "loadavg_at_start": [round(x, 2) for x in os.getloadavg()]}


# --- the loop: the three daemons -------------------------------------------------------------------



def _scan_report(log_path: Path) -> dict:
    """The ue-agent's ``scan_complete`` line from its JSON log (other lines are not JSON)."""
    with contextlib.suppress(OSError):
        for line in reversed(log_path.read_text(errors="replace").splitlines()):
            with contextlib.suppress(ValueError):
                doc = json.loads(line) if line.startswith("{") else {}
                if doc.get("event") == "scan_complete":
                    return doc
    raise RisTestbedError(f"bench: {log_path} has no scan_complete line")


def _start_watch(config_path: Path, log_path: Path, timeout_s: float = 30.0) -> tuple[subprocess.Popen, str]:
    """A ``ris-testbed watch`` on the config's monitor address; (process, page URL)."""
    log = open(log_path, "w")
    proc = subprocess.Popen([sys.executable, "-m", "ris_testbed.cli", "watch", "--config", str(config_path),
                             "--http", "127.0.0.1:0"], stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    log.close()
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        text = log_path.read_text(errors="replace")
        if "live view at " in text:
            return proc, text.split("live view at ")[1].split()[0]
        if proc.poll() is not None:
            break
        time.sleep(0.02)
    _stop(proc)
    raise RisTestbedError(f"bench: watch did not start: {log_path.read_text(errors='replace').strip()[-300:]}")


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


def bench_loop(workdir: Path, points: tuple[int, int], max_trials: int, *, event_loop: str = "asyncio",
               auth: bool = False, monitor: bool = False, timeout_s: float = 600.0) -> dict:
    """One scan through the three daemons: trials/s and time per trial as the ue-agent reports
    them (first Move to ScanComplete), and each daemon's peak resident memory. With ``monitor``
    a ``ris-testbed watch`` takes the daemons' telemetry meanwhile (what it saw is reported)."""
    import urllib.request

    from ris_core.net.auth import write_key_file

    from .procs import DaemonSet, free_udp_ports, run_config

    workdir.mkdir(parents=True, exist_ok=True)
    cfg = _loop_config(points, max_trials)
    cfg["network"]["event_loop"] = event_loop
    if auth:  # a fresh key; every datagram tagged, and dropped without a valid tag
        key = write_key_file(workdir / "bench.key", overwrite=True)
        cfg["network"].update(key_file=str(key.resolve()), require_auth=True)
    if monitor:
        cfg["network"]["monitor"] = {"host": "127.0.0.1", "port": free_udp_ports(1)[0]}
    else:  # the loop alone, as the bench has always measured it: no telemetry held at all
        cfg["network"]["monitor"]["host"] = None
    config_path = run_config(cfg, workdir / "run-config.yaml")
    (workdir / "logs" / "ue_agent.log").unlink(missing_ok=True)  # a kept --workdir: only this run's report
    peak_kb: dict[str, int | None] = {}
    watch = url = None
    seen: dict = {}
    if monitor:
        (workdir / "logs").mkdir(parents=True, exist_ok=True)
        watch, url = _start_watch(config_path, workdir / "logs" / "watch.log")
    # The results go to a tmpfs where there is one: the ue-agent fsyncs two files per position,
    # and a shared disk's fsync (4 ms, at times 50 ms here) is not what the loop is measured for.
    shm = "/dev/shm" if os.path.isdir("/dev/shm") else None
    with tempfile.TemporaryDirectory(prefix="ris-bench-", dir=shm) as out, \
            DaemonSet(config_path, workdir / "logs") as daemons:
        daemons.start("emulator")
        daemons.start("controller")
        ue = daemons.start("ue_agent", "--threshold-dbm", str(LOOP_THRESHOLD_DBM), "--out", out, "--fresh")
        deadline = time.monotonic() + timeout_s
        while ue.poll() is None:
            # VmHWM only grows: the last sample before the ue-agent exits (by itself, when the
            # scan is done) is its peak but for the last 20 ms
            peak_kb["ue_agent"] = vm_hwm_kb(ue.pid) or peak_kb.get("ue_agent")
            if time.monotonic() > deadline:
                raise RisTestbedError(f"bench: the loop did not finish within {timeout_s:g} s")
            time.sleep(0.02)
        for name in ("emulator", "controller"):
            peak_kb[name] = vm_hwm_kb(daemons.procs[name].pid)
        if watch is not None:
            try:
                time.sleep(0.3)  # the agent's last batch
                with urllib.request.urlopen(url + "api/state", timeout=10) as r:
                    st = json.loads(r.read())
                seen = {"trials": st["trials"], "positions_recorded": st["positions_recorded"],
                        "telemetry_batches": st["counters"]["telemetry_batches"],
                        "telemetry_lost": st["counters"]["telemetry_lost"]}
                peak_kb["watch"] = vm_hwm_kb(watch.pid)
            finally:
                _stop(watch)
        if ue.returncode != 0:
            raise RisTestbedError(f"bench: ue-agent exited with status {ue.returncode}: {daemons.tail('ue_agent')}")
        codes = daemons.stop()
    if any(code not in (0, None) for code in codes.values()):
        raise RisTestbedError(f"bench: daemons did not stop cleanly: {codes}")
    report = _scan_report(workdir / "logs" / "ue_agent.log")
    trials, scan_s = int(report["trials"]), float(report["scan_s"])
    if trials != points[0] * points[1] * max_trials or not scan_s > 0:
        raise RisTestbedError(f"bench: the loop ran {trials} trials in {scan_s} s, "
                              f"expected {points[0] * points[1] * max_trials}")
    out = {"trials": trials, "scan_s": round(scan_s, 4), "trials_per_s": round(trials / scan_s, 1),
           "ms_per_trial": round(scan_s * 1e3 / trials, 4), "event_loop": event_loop, "auth": auth,
           "vm_hwm_mb": {name: None if kb is None else round(kb / 1024, 1) for name, kb in peak_kb.items()}}
    if monitor:
        if seen.get("trials") != trials:
            raise RisTestbedError(f"bench: the monitor saw {seen.get('trials')} of the loop's {trials} trials")
        out["monitor"] = seen
    return out


def bench_monitor(plan: BenchPlan, workdir: Path, echo: Callable[[str], None] = lambda s: None,
                  without: Sequence[dict] = ()) -> dict:
    """The loop with the live view attached and without, in turn (with, without, with, ...):
    each round's two runs see about the same machine. The medians of each, and the overhead
    (1 - with/without, in %) of the medians; the bar is ``monitor_overhead_pct_max``.

    ``without``: runs of the same loop without the view, already measured (the rounds'
    ``loop_auth``), taken as the first rounds' runs without it instead of running them again."""
    runs: dict[str, list[dict]] = {"with": [], "without": []}
    for r in range(1, plan.monitor_rounds + 1):
        for name in ("with", "without"):
            if name == "without" and r <= len(without):
                runs[name].append(without[r - 1])
                continue
            echo(f"bench: monitor round {r}/{plan.monitor_rounds}: loop {name} the live view attached")
            runs[name].append(bench_loop(workdir / f"monitor-{r}-{name}", plan.loop_points, plan.loop_max_trials,
                                         auth=True, monitor=name == "with"))
    med = {name: statistics.median(x["trials_per_s"] for x in rs) for name, rs in runs.items()}
    paired = statistics.median(w["trials_per_s"] / wo["trials_per_s"] for w, wo in zip(runs["with"], runs["without"]))
    return {"with_trials_per_s": round(med["with"], 1), "without_trials_per_s": round(med["without"], 1),
            "overhead_pct": round(100.0 * (1.0 - med["with"] / med["without"]), 2),
            # the median of each round's own ratio: less moved by the machine's drift between rounds
            "overhead_paired_pct": round(100.0 * (1.0 - paired), 2),
            "rounds": [{"with": w["trials_per_s"], "without": wo["trials_per_s"], "monitor": w["monitor"]}
                       for w, wo in zip(runs["with"], runs["without"])],
            "without_from_rounds": min(len(without), plan.monitor_rounds),  # of them, the rounds' loop_auth
            "watch_vm_hwm_mb": max((mb for w in runs["with"] if (mb := w["vm_hwm_mb"].get("watch")) is not None),
                                   default=None)}


def bench_rounds(plan: BenchPlan, workdir: Path, event_loop: str, sizes: dict[str, int],
                 echo: Callable[[str], None] = lambda s: None) -> dict:
    """Floor, loop, and loop with authentication, ``plan.rounds`` times in turn; the medians.

    The machine's speed drifts with its neighbours' load by more than the effects measured here;
    a floor and a loop measured back to back see about the same machine, so each round's ratio
    is of its own floor and loop, and the median of the rounds' ratios is the figure."""
    rounds = []
    for r in range(1, plan.rounds + 1):
        step = f"bench: {event_loop} round {r}/{plan.rounds}:"
        echo(f"{step} floor (bare UDP, {plan.loop_trials} trials)")
        rd = {"floor": bench_floor(plan.loop_trials, warmup=plan.floor_warmup, sizes=sizes,
                                   use_uvloop=event_loop == "uvloop")}
        echo(f"{step} floor through the endpoint cores")
        rd["floor_endpoint"] = bench_floor(plan.loop_trials, warmup=plan.floor_warmup, sizes=sizes,
                                           use_uvloop=event_loop == "uvloop", endpoint=True)
        for name, auth in (("loop", False), ("loop_auth", True)):
            echo(f"{step} {name} (three daemons, authentication {'on' if auth else 'off'})")
            rd[name] = bench_loop(workdir / f"{event_loop}-{r}-{name}", plan.loop_points, plan.loop_max_trials,
                                  event_loop=event_loop, auth=auth)
        rd["ratio"] = round(rd["floor"]["trials_per_s"] / rd["loop"]["trials_per_s"], 3)
        rd["ratio_auth"] = round(rd["floor"]["trials_per_s"] / rd["loop_auth"]["trials_per_s"], 3)
        rd["ratio_endpoint"] = round(rd["floor"]["trials_per_s"] / rd["floor_endpoint"]["trials_per_s"], 3)
        rd["loadavg_1min"] = round(os.getloadavg()[0], 2)  # how busy the shared machine was
        rounds.append(rd)
    out = {f"{part}_{key}": round(statistics.median(rd[part][key] for rd in rounds), 4)
           for part in ("floor", "floor_endpoint", "loop", "loop_auth") if part in rounds[0]
           for key in ("trials_per_s", "ms_per_trial")}
    for key in ("ratio", "ratio_auth", "ratio_endpoint"):
        out[key] = round(statistics.median(rd[key] for rd in rounds), 3)
    return {**out, "rounds": rounds}


# --- simulator and optimum -------------------------------------------------------------------------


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
    from ris_core.model.scan import scan_positions
    from ris_core.model.signal_model import SignalModel, layout_from_config
    from ue_agent import core as ue

    from .simulate import make_sounder, run_closed_loop

    cfg = _loop_config(points, max_trials)
    layout = layout_from_config(cfg)
    model = SignalModel.from_config(cfg, layout=layout)
    positions = scan_positions(cfg)
    trials = []
    ue_core = ue.UeCore(positions, LOOP_THRESHOLD_DBM, cfg["scan"]["repeats"])
    t0 = time.perf_counter()
    run_closed_loop(build_controller(cfg, layout), ue_core, EmulatorCore(model, make_sounder(cfg, model)),
                    model.element_phasors(positions), on_trial=trials.append, on_position=lambda rec: None)
    return len(trials), time.perf_counter() - t0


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


_OPTIMUM_LAYOUTS = {127: "hexagonal-127", 1024: "rectangular-32x32", 4096: "rectangular-64x64",
                    16384: "rectangular-128x128"}


def _layout_for(m: int) -> str:
    if m in _OPTIMUM_LAYOUTS:
        return _OPTIMUM_LAYOUTS[m]
    side = math.isqrt(m)
    if side * side != m:
        raise ValueError(f"no built-in layout with {m} elements (use a square number)")
    return f"rectangular-{side}x{side}"


def bench_optimum(sizes: Sequence[int], repeats: int, scan_repeats: int, *, num_states: int = 4,
                  multi_state_sizes: Sequence[int] = (16384,)) -> dict:
    """Time of the exact optimum at one position for each M, and for the default scan.

    ``multi_state`` times the same for a ``num_states``-phase alphabet (amplitude 1, phases
    360/K deg apart: a 2-bit board for K = 4) at ``multi_state_sizes`` and on the scan, with its
    targets: the general breakpoint sweep, where the two-state alphabet takes the half-plane one.
    """
    import copy

    from ris_core.config import DEFAULTS
    from ris_core.model.layout import load_layout
    from ris_core.model.optimum import optimum_states
    from ris_core.model.scan import scan_positions
    from ris_core.model.signal_model import SignalModel

    cfg = copy.deepcopy(DEFAULTS)
    multi = copy.deepcopy(DEFAULTS)
    multi["scenario"]["ris"]["alphabet"] = [{"amplitude": 1.0, "phase_deg": 360.0 * i / num_states}
                                            for i in range(num_states)]
    position = scan_positions(cfg)[len(scan_positions(cfg)) // 2]

    def single(c: dict, m: int) -> dict:
        layout = load_layout(_layout_for(m), element_spacing_m=c["scenario"]["ris"]["element_spacing_m"])
        model = SignalModel.from_config(c, layout=layout)
        v = model.element_phasors(position)
        g = model.state_coefficients()
        optimum_states(v, g)  # warm caches
        t, cpu = _best_of(lambda: optimum_states(v, g), repeats)
        return {"m": layout.num_elements, "layout": layout.name, "time_ms": round(t * 1e3, 4),
                "cpu_ms": round(cpu * 1e3, 4), "ns_per_m_log2_m": round(t * 1e9 / (m * math.log2(m)), 3)}

    def scan(c: dict) -> dict:
        model = SignalModel.from_config(c)
        v = model.element_phasors(scan_positions(c))
        g = model.state_coefficients()
        optimum_states(v, g)
        t, cpu = _best_of(lambda: optimum_states(v, g), scan_repeats)
        return {"positions": int(v.shape[0]), "m": int(v.shape[1]), "time_ms": round(t * 1e3, 3),
                "cpu_ms": round(cpu * 1e3, 3), "repeats": scan_repeats}

    return {"single": [single(cfg, m) for m in sizes], "scan": scan(cfg), "repeats": repeats,
            "multi_state": {"num_states": num_states, "single": [single(multi, m) for m in multi_state_sizes],
                            "scan": scan(multi), "targets": {"16384_ms_max": 40.0, "scan_ms_max": 200.0}}}


# --- memory of a campaign point ----------------------------------------------------------------------


def bench_point_memory(layouts: Sequence[tuple[str, tuple[int, int] | None]], workdir: Path) -> list[dict]:
    """Peak resident memory of one campaign point per layout, each in a fresh process
    (``python -m ris_testbed.campaign.point``): Algorithm 1 at P_TS = -60 dBm (the paper's
    highest threshold, where most positions adapt), the four baselines, codebook cache off."""
    import yaml

    out = []
    for layout, points in layouts:
        cfg = {"scenario": {"ris": {"layout": layout}},
               "experiment": {"algorithms": ["algorithm1"], "thresholds_dbm": [-60.0]},
               "controller": {"codebook": {"disk_cache": False}}}
        if points is not None:
            cfg["scan"] = {"points": list(points)}
        path = workdir / f"point-{layout}.yaml"
        path.write_text(yaml.safe_dump(cfg))
        t0 = time.perf_counter()
        with tempfile.TemporaryFile(mode="w+") as err:
            proc = subprocess.Popen([sys.executable, "-m", "ris_testbed.campaign.point", str(path)],
                                    stdout=subprocess.PIPE, stderr=err, text=True)
            stdout = proc.stdout.read()
            proc.stdout.close()
            # this child's own peak (kB on Linux) from wait4's rusage: RUSAGE_CHILDREN would give
            # the largest of every child this process ever had
            _, status, usage = os.wait4(proc.pid, 0)
            proc.returncode = os.waitstatus_to_exitcode(status)
            wall = time.perf_counter() - t0
            if proc.returncode != 0:
                err.seek(0)
                raise RuntimeError(f"point memory: {layout}: {err.read().strip().splitlines()[-1:]}")
        summary = json.loads(stdout)
        from ris_core.model.layout import load_layout

        m = load_layout(layout, element_spacing_m=8.7e-3).num_elements
        out.append({"layout": layout, "m": m, "positions": summary["positions"],
                    "max_rss_mb": round(usage.ru_maxrss / 1024, 1), "wall_s": round(wall, 2)})
    return out


# --- the whole run -----------------------------------------------------------------------------------


def run_bench(plan: BenchPlan, workdir: Path | None = None, *, echo: Callable[[str], None] = lambda s: None) -> dict:
    """Every figure, measured in this run. ``workdir`` keeps the daemons' logs (default: temporary)."""
    with contextlib.ExitStack() as stack:
        if workdir is None:
            workdir = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="ris-bench-")))
        r: dict = {"machine": machine_info(), "quick": plan.quick, "targets": TARGETS, "goals": GOALS}
        echo("bench: codec")
        r["codec"] = bench_codec(plan.codec_number)
        echo("bench: cores (controller, UE, emulator)")
        r["cores"] = bench_cores(plan.core_trials, plan.loop_max_trials, plan.core_repeats)
        sizes = {name: e["bytes"] for name, e in r["codec"]["messages"].items()}
        loops = ["asyncio"] + (["uvloop"] if plan.uvloop and importlib.util.find_spec("uvloop") else [])
        r["loop"] = {name: bench_rounds(plan, workdir, name, sizes, echo) for name in loops}
        # each daemon's largest VmHWM over every loop run (the target is a ceiling)
        runs = [rd[k] for b in r["loop"].values() for rd in b["rounds"] for k in ("loop", "loop_auth")]
        without = ([rd["loop_auth"] for rd in r["loop"]["asyncio"]["rounds"]]
                   if plan.monitor_without_from_rounds else [])
        r["monitor"] = bench_monitor(plan, workdir, echo, without)
        r["memory"] = {name: {"vm_hwm_mb": max((mb for x in runs if (mb := x["vm_hwm_mb"].get(name)) is not None),
                                               default=None)} for name in ("emulator", "controller", "ue_agent")}
        echo("bench: simulator")
        r["simulator"] = bench_simulator(plan, workdir)
        echo("bench: optimum")
        r["optimum"] = bench_optimum(plan.optimum_sizes, plan.optimum_repeats, plan.optimum_scan_repeats)
        echo("bench: memory of a campaign point")
        r["point_memory"] = bench_point_memory(plan.point_layouts, workdir)
    return r


def format_table(r: dict) -> str:
    """The figures as a plain-text table: section, figure, value, target (and whether it is met)."""
    t, g = r["targets"], r["goals"]
    rows: list[tuple[str, str, str, str]] = []

    def row(section: str, figure: str, value: str, target: str = "", ok: bool | None = None) -> None:
        rows.append((section, figure, value, f"{target} {'' if ok is None else 'ok' if ok else 'MISSED'}".strip()))

    c = r["codec"]
    for name, e in c["messages"].items():
        row("codec", f"{name} ({e['bytes']} B) encode / decode, with auth",
            f"{e['encode_us']:.1f} / {e['decode_us']:.1f} us, {e['encode_auth_us']:.1f} / {e['decode_auth_us']:.1f} us")
    row("codec", "six datagrams of a trial: encode / decode, with auth",
        f"{c['trial_encode_us']:.1f} / {c['trial_decode_us']:.1f} us, "
        f"{c['trial_encode_auth_us']:.1f} / {c['trial_decode_auth_us']:.1f} us")
    for name, core in r["cores"].items():
        if core is not None:  # absent from results written before the endpoint core existed
            row("cores", f"{name.replace('_auth', ' (auth)')} core per trial", f"{core['us_per_trial']:.1f} us")
    for name, b in r["loop"].items():
        def speed(part: str) -> str:
            return f"{b[part + '_trials_per_s']:.0f} trials/s, {b[part + '_ms_per_trial']:.3f} ms/trial"

        def ratios(key: str) -> str:
            return f"{b[key]:.2f} (rounds: {', '.join(format(rd[key], '.2f') for rd in b['rounds'])})"

        uv = name == "uvloop"
        row(name, f"floor: bare UDP, {HOPS_PER_TRIAL} hops a trial", speed("floor"))
        if "ratio_endpoint" in b:  # absent from results written before this row existed
            row(name, "floor through the endpoint cores (no daemon), /floor", f"{speed('floor_endpoint')}; "
                f"{ratios('ratio_endpoint')}")
        row(name, "loop: three daemons", speed("loop"), f"goal {g['loop_trials_per_s']:.0f} trials/s" if uv else "")
        row(name, "loop with authentication", speed("loop_auth"))
        row(name, f"loop/floor, median of {len(b['rounds'])}", ratios("ratio"), f"<= {t['loop_floor_ratio_max']}"
            + (f" (goal {g['loop_floor_ratio']})" if uv else ""), b["ratio"] <= t["loop_floor_ratio_max"])
        row(name, "loop/floor with authentication", ratios("ratio_auth"))
    mon = r.get("monitor")
    if mon is not None:  # absent from results written before the live view existed
        row("monitor", "loop (auth) without / with the live view attached",
            f"{mon['without_trials_per_s']:.0f} / {mon['with_trials_per_s']:.0f} trials/s, median of "
            f"{len(mon['rounds'])} interleaved")
        paired = mon.get("overhead_paired_pct")
        row("monitor", "overhead of the live view (of the medians; median of the rounds' own)",
            f"{mon['overhead_pct']:.1f} %" + ("" if paired is None else f"; {paired:.1f} %"),
            f"<= {t.get('monitor_overhead_pct_max', 5.0):.0f} %",
            mon["overhead_pct"] <= t.get("monitor_overhead_pct_max", 5.0))
    for name, mem in r["memory"].items():
        mb, limit = mem["vm_hwm_mb"], t["daemon_vm_hwm_mb_max"]
        row("memory", f"{name} VmHWM", "n/a" if mb is None else f"{mb:.1f} MB", f"< {limit:.0f} MB",
            None if mb is None else mb < limit)
    s = r["simulator"]
    full = s["positions"] == 1380  # the target is for the default scan, not --quick's reduced one
    limit = t["simulate_algorithm1_s_max"]
    row("simulator", f"simulate algorithm1 ({s['positions']} pos x {s['thresholds']} thr)",
        f"{s['algorithm1_s']:.2f} s", f"<= {limit} s" if full else "", s["algorithm1_s"] <= limit if full else None)
    if "all_algorithms_s" in s:
        row("simulator", f"simulate all ({', '.join(s['all_algorithms_list'])})", f"{s['all_algorithms_s']:.2f} s")
    row("simulator", "in-process loop (three cores, no network)", f"{s['in_process_trials_per_s']:.0f} trials/s")
    for e in r["optimum"]["single"]:
        big, limit = e["m"] == 16384, t["optimum_16384_ms_max"]
        row("optimum", f"M = {e['m']} (one position)",
            f"{e['time_ms']:.3f} ms (cpu {e['cpu_ms']:.3f}; {e['ns_per_m_log2_m']:.2f} ns/M log2 M)",
            f"<= {limit:.0f} ms" if big else "", e["time_ms"] <= limit if big else None)
    sc = r["optimum"]["scan"]
    row("optimum", f"{sc['positions']} positions, M = {sc['m']}", f"{sc['time_ms']:.1f} ms (cpu {sc['cpu_ms']:.1f})",
        f"<= {t['optimum_scan_ms_max']:.0f} ms", sc["time_ms"] <= t["optimum_scan_ms_max"])
    o = r["optimum"]
    if "multi_state" in o:  # absent from results written before the K-state optimum existed
        ms, mt = o["multi_state"], o["multi_state"]["targets"]
        for e in ms["single"]:
            big = e["m"] == 16384
            row("optimum", f"K = {ms['num_states']}, M = {e['m']} (one position)",
                f"{e['time_ms']:.3f} ms (cpu {e['cpu_ms']:.3f}; {e['ns_per_m_log2_m']:.2f} ns/M log2 M)",
                f"<= {mt['16384_ms_max']:.0f} ms" if big else "", e["time_ms"] <= mt["16384_ms_max"] if big else None)
        sc = ms["scan"]
        row("optimum", f"K = {ms['num_states']}, {sc['positions']} positions, M = {sc['m']}",
            f"{sc['time_ms']:.1f} ms (cpu {sc['cpu_ms']:.1f})", f"<= {mt['scan_ms_max']:.0f} ms",
            sc["time_ms"] <= mt["scan_ms_max"])
    for e in r.get("point_memory", []):  # absent from results written before campaigns
        big, limit = e["m"] == 16384, t.get("point_16384_mb_max", 500.0)
        row("point memory", f"campaign point, M = {e['m']}, {e['positions']} positions", f"{e['max_rss_mb']:.0f} MB peak "
            f"({e['wall_s']:.1f} s)", f"< {limit:.0f} MB" if big else "", e["max_rss_mb"] < limit if big else None)
    header = ("section", "figure", "value", "target")
    widths = [max(len(x[i]) for x in [header, *rows]) for i in range(4)]
    line = "  ".join(f"{{:<{w}}}" for w in widths)
    m = r["machine"]
    head = (f"ris-testbed bench{' --quick' if r['quick'] else ''}: {m['nproc']} CPUs, {m['cpu']}, "
            f"Python {m['python']}, numpy {m['numpy']}, uvloop {m['uvloop']}, load {m['loadavg_at_start']}")
    return "\n".join([head, line.format(*header), line.format(*("-" * w for w in widths))]
                     + [line.format(*x).rstrip() for x in rows])


def cmd_bench(args: argparse.Namespace) -> int:
    plan = BenchPlan.quick_plan() if args.quick else BenchPlan()
    if args.rounds is not None:
        if args.rounds < 1:
            print("ris-testbed: error: --rounds must be >= 1", file=sys.stderr)
            return 2
        plan = dataclasses.replace(plan, rounds=args.rounds)
    if args.no_uvloop:
        plan = dataclasses.replace(plan, uvloop=False)
    result = run_bench(plan, Path(args.workdir) if args.workdir else None,
                       echo=lambda s: print(s, file=sys.stderr, flush=True))
    if args.json:
        from ris_core.records.results import write_json_atomic

        write_json_atomic(Path(args.json), result)
    print(format_table(result))
    if args.json:
        print(f"wrote {args.json}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("bench", help="measure the codec, the cores, the loop against its floor, memory, "
                                            "the simulator and the optimum")
    p.add_argument("--json", default=None, metavar="PATH", help="also write every figure as JSON to PATH")
    p.add_argument("--quick", action="store_true", help="a reduced run: small loop, one round, no uvloop")
    p.add_argument("--rounds", type=int, default=None, metavar="N",
                   help="floor and loop in turn N times, the median reported (default 3, --quick 1)")
    p.add_argument("--no-uvloop", action="store_true", help="skip floor and loop under uvloop (run if installed)")
    p.add_argument("--workdir", default=None, help="keep the daemons' logs and outputs here (default: temporary)")
    p.set_defaults(func=cmd_bench)
