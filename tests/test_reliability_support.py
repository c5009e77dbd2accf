"""Helpers shared by the reliability, restart, hostile-input and authentication tests.

No tests here. Everything that starts a process or a thread is a context manager that always
cleans up, and every socket is on 127.0.0.1 with an ephemeral or freshly chosen free port.
"""

from __future__ import annotations

import asyncio
import contextlib
import copy
import math
import os
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path

import yaml

from daemon_harness import rows, small_config, status
from ris_core.config import load_config
from ris_testbed.chaos import ChaosNetwork, ChaosRelay, FaultPolicy, FaultSpec, format_hostport
from ris_testbed.procs import DaemonSet, run_config
from ris_testbed.simulate import run_simulation

__all__ = [
    "ChaosThread", "CHAOS", "NAMES", "addresses", "peer_args", "reference_rows", "same_rows", "wait_for",
    "wait_positions", "fast_config", "rows", "status", "small_config", "DaemonSet", "run_config",
    "count_results", "start_three", "pause",
]

NAMES = ("emulator", "controller", "ue_agent")
# The brief's faults: 30% loss, 5% duplication, 5% reordering, 0-5 ms jitter, every direction.
CHAOS = FaultSpec(loss=0.30, duplicate=0.05, reorder=0.05, jitter_s=0.005, max_hold_s=0.01)


def fast_config(points=(2, 3), max_trials=12, threshold=-50.0, **sections) -> dict:
    """A small scan with a 10 ms retransmission timeout (unless ``network`` says otherwise), so
    faults cost milliseconds. ``sections`` update config sections as in ``small_config``."""
    network = {"rto_s": 0.01, **sections.pop("network", {})}
    cfg = copy.deepcopy(small_config(network=network, **sections))
    cfg["scan"]["points"] = list(points)
    cfg["controller"]["max_trials"] = max_trials
    cfg["experiment"]["thresholds_dbm"] = [threshold]
    return cfg


def addresses(config_path: Path) -> dict[str, tuple[str, int]]:
    doc = yaml.safe_load(Path(config_path).read_text())
    return {n: (doc["network"][n]["host"], int(doc["network"][n]["port"])) for n in (*NAMES, "tool")}


def peer_args(peers: Mapping[str, tuple[str, int]]) -> list[str]:
    out: list[str] = []
    for name, addr in peers.items():
        out += ["--peer", f"{name}={format_hostport(addr)}"]
    return out


class ChaosThread:
    """A :class:`ChaosNetwork` (or any set of relays) running on its own event loop in a thread,
    so the synchronous :class:`DaemonSet` can start the daemons behind it."""

    def __init__(self, daemons: Mapping[str, tuple[str, int]], spec: FaultSpec = CHAOS, seed: int = 0,
                 *, policies: Callable[[str, str], FaultPolicy] | None = None) -> None:
        self.daemons = {n: daemons[n] for n in NAMES}
        self.spec, self.seed, self.policies = spec, seed, policies
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="chaos", daemon=True)
        self.net: ChaosNetwork | None = None
        self.relays: dict[tuple[str, str], ChaosRelay] = {}

    def _call(self, coro, timeout_s: float = 10.0):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout_s)

    async def _start(self) -> None:
        if self.policies is None:
            self.net = ChaosNetwork(self.daemons, self.spec, self.seed)
            await self.net.start()
            return
        for a, b in (("controller", "emulator"), ("ue_agent", "emulator"), ("ue_agent", "controller")):
            relay = ChaosRelay(self.daemons[a], self.daemons[b], a_to_b=self.policies(a, b),
                               b_to_a=self.policies(b, a))
            await relay.start()
            self.relays[(a, b)] = relay

    async def _close(self) -> None:
        if self.net is not None:
            await self.net.close()
        for relay in self.relays.values():
            await relay.close()

    def __enter__(self) -> "ChaosThread":
        self.thread.start()
        try:
            self._call(self._start())
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc) -> None:
        with contextlib.suppress(Exception):
            self._call(self._close())
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)
        self.loop.close()

    def peers_for(self, name: str) -> dict[str, tuple[str, int]]:
        if self.net is not None:
            return self.net.peers_for(name)
        peers = {}
        for (a, b), relay in self.relays.items():
            if name == a:
                peers[b] = relay.listen_a_addr
            elif name == b:
                peers[a] = relay.listen_b_addr
        return peers

    def args_for(self, name: str) -> list[str]:
        return peer_args(self.peers_for(name))

    def counters(self) -> dict:
        assert self.net is not None
        return self._call(_coro(self.net.counters))


async def _coro(fn):
    return fn()


def start_three(d: DaemonSet, out: Path, threshold: float, *, extra: Mapping[str, list[str]] | None = None,
                ue_args: tuple[str, ...] = ()) -> None:
    extra = extra or {}
    d.start("emulator", *extra.get("emulator", []))
    d.start("controller", *extra.get("controller", []))
    d.start("ue_agent", "--threshold-dbm", str(threshold), "--out", str(out), *extra.get("ue_agent", []), *ue_args)


def reference_rows(config_path: Path, tmp: Path) -> tuple[list[dict], list[dict]]:
    """results.csv and trace.csv rows of the in-process simulator for the run's config (the
    lossless reference: tests/test_daemons.py shows a clean daemon run equals it row for row)."""
    cfg = load_config(config_path)
    cfg["experiment"]["algorithms"] = [cfg["controller"]["algorithm"]]
    run_simulation(cfg, tmp, plots=False)
    strategy = cfg["controller"]["algorithm"]
    return rows(tmp / "results.csv", strategy), rows(tmp / "trace.csv", strategy)


def same_rows(a: list[dict], b: list[dict], tol: float = 0.0) -> bool:
    """Row-for-row equality; numbers within ``tol`` (0 = textual equality)."""
    if len(a) != len(b):
        return False
    for ra, rb in zip(a, b):
        if ra.keys() != rb.keys():
            return False
        for k in ra:
            if ra[k] == rb[k]:
                continue
            try:
                fa, fb = float(ra[k]), float(rb[k])
            except ValueError:
                return False
            if not (tol and math.isclose(fa, fb, abs_tol=tol)):
                return False
    return True


def wait_for(pred: Callable[[], bool], timeout_s: float, what: str, poll_s: float = 0.02) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def count_results(out: Path) -> int:
    p = out / "results.csv"
    if not p.exists():
        return 0
    return max(p.read_bytes().count(b"\n") - 1, 0)


def wait_positions(out: Path, n: int, timeout_s: float = 60.0) -> None:
    wait_for(lambda: count_results(out) >= n, timeout_s, f"{n} recorded positions in {out}")


class LineReader:
    """Collects a child's stdout lines on a thread, so a test can wait for what it printed."""

    def __init__(self, stream) -> None:
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._run, args=(stream,), daemon=True)
        self._thread.start()

    def _run(self, stream) -> None:
        for line in stream:
            self.lines.append(line)

    def text(self) -> str:
        return "".join(self.lines)

    def join(self, timeout_s: float) -> str:
        self._thread.join(timeout_s)
        return self.text()


def interrupt(proc: subprocess.Popen, timeout_s: float) -> tuple[str, str]:
    """Ctrl-C for a command started with pipes: its (stdout, stderr); killed if it hangs."""
    try:
        proc.send_signal(signal.SIGINT)
        return proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@contextlib.contextmanager
def pause(d: DaemonSet, name: str) -> Iterator[None]:
    """SIGSTOP a daemon for the duration of the block (always continued)."""
    pid = d.procs[name].pid
    os.kill(pid, signal.SIGSTOP)
    try:
        yield
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGCONT)
