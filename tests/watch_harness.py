"""Start `ris-testbed watch` (live or replay) next to the daemons, on ephemeral 127.0.0.1 ports."""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

from daemon_harness import small_config
from ris_testbed.procs import DaemonSet, free_udp_ports, run_config


def monitored_config(points=(10, 12), step_m=0.05, **sections) -> dict:
    cfg = small_config(**sections)
    cfg["scan"].update(points=list(points), step_m=step_m)
    cfg["network"]["monitor"] = {"host": "127.0.0.1", "port": free_udp_ports(1)[0]}
    return cfg


def moving_config(speed_m_s: float = 0.1, points=(2, 5), threshold_dbm: float = -50.0) -> dict:
    """A short continuous scan on the wall clock (as tests/test_mobility.py's): 45 cm at 0.1 m/s,
    4.5 s of scan with P_TS high enough to adapt often, telemetry to a monitor."""
    cfg = small_config(scan={"points": list(points), "step_m": 0.05, "origin_m": [0.6, 0.2, 0.0],
                             "mode": "continuous", "speed_m_s": speed_m_s},
                       experiment={"thresholds_dbm": [threshold_dbm], "algorithms": ["algorithm1"]},
                       controller={"max_trials": 5}, emulator={"clock": "wall"})
    cfg["network"]["monitor"] = {"host": "127.0.0.1", "port": free_udp_ports(1)[0]}
    return cfg


class Watch:
    """A `ris-testbed watch` process; ``url`` is where its page is (read from its one line)."""

    def __init__(self, *args: str, log: Path) -> None:
        self.log_path = log
        self._log = open(log, "w+")
        self.proc = subprocess.Popen([sys.executable, "-m", "ris_testbed.cli", "watch", *args, "--http", "127.0.0.1:0"],
                                     stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True)
        # a deadline a loaded machine meets; the log is read once more after it (the line may have
        # come while the test process itself waited for the CPU)
        deadline = time.monotonic() + 60
        self.url = None
        while self.url is None:
            late = time.monotonic() >= deadline
            if self.proc.poll() is not None:
                raise RuntimeError(f"watch exited {self.proc.returncode}: {log.read_text()}")
            for line in log.read_text().splitlines():
                if "live view at " in line:
                    self.url = line.split("live view at ")[1].split()[0]
            if late:
                break
            time.sleep(0.05)
        if self.url is None:
            self.stop()
            raise RuntimeError(f"watch did not start: {log.read_text()}")

    def get(self, path: str) -> bytes:
        with urllib.request.urlopen(self.url + path.lstrip("/"), timeout=10) as r:
            return r.read()

    def state(self, since: int = 0) -> dict:
        return json.loads(self.get(f"api/state?since={since}"))

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        self._log.close()
        return self.proc.returncode

    def __enter__(self) -> "Watch":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


@contextlib.contextmanager
def live_scan(tmp_path: Path, cfg: dict, threshold: float = -60.0):
    """watch, then the three daemons scanning with telemetry to it: yields (watch, daemons, out)."""
    path = run_config(cfg, tmp_path / "run.yaml")
    with Watch("--config", str(path), log=tmp_path / "watch.log") as watch:
        d = DaemonSet(path, tmp_path / "logs")
        with d:
            d.start("emulator")
            d.start("controller")
            d.start("ue_agent", "--threshold-dbm", str(threshold), "--out", str(tmp_path / "out"))
            yield watch, d, tmp_path / "out"


@contextlib.asynccontextmanager
async def posing_as(config_path: Path, name: str, role=None, *, address=None, instance: int = 0):
    """An endpoint at daemon ``name``'s configured address, holding the testbed's key, with ``role``
    in its header (``name``'s own by default): it answers the watch's greeting, which tells it the
    monitor's boot, as a daemon's does. Yields ``send(batch)``: one Telemetry datagram to the monitor.
    ``address`` and ``instance``: one UE of several (`ues:`), at its own address."""
    import asyncio

    from ris_core.config import load_config
    from ris_core.shell.daemon import load_network_key
    from ris_core.net.protocol import Role, Telemetry
    from ris_core.shell.udp import UdpEndpoint

    cfg = load_config(str(config_path))
    net = cfg["network"]
    monitor = (net["monitor"]["host"], net["monitor"]["port"])
    own = {"ue_agent": Role.UE, "controller": Role.CONTROLLER, "emulator": Role.EMULATOR}[name]
    host, port = address or (net[name]["host"], net[name]["port"])
    ep = await UdpEndpoint.create(host, port, role or own, key=load_network_key(cfg), require_auth=True,
                                  instance=instance)
    ep.serve(lambda request: None, {Role.MONITOR: monitor})
    try:
        deadline = time.monotonic() + 20
        while Role.MONITOR not in ep.peer_boot_ids:
            assert time.monotonic() < deadline, "the watch never greeted the address"
            await asyncio.sleep(0.02)
        yield lambda batch: ep.notify(monitor, Telemetry(batch))
    finally:
        await ep.close()


def wait_for(check, what: str, timeout_s: float = 10.0):
    """``check()``'s first truthy value, asked until ``timeout_s``; AssertionError naming ``what``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = check()
        if value:
            return value
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


@contextlib.contextmanager
def sending(config_path: Path, name: str, state: dict, *, every_s: float = 0.2, address=None, instance: int = 0,
            events=None):
    """A thread posing as daemon ``name`` (:func:`posing_as`) that sends ``state`` in a batch every
    ``every_s`` until the block ends, as the daemon's own timer does (the view shows a daemon heard
    in the last seconds). For tests that cannot run an event loop themselves (Playwright's sync API).
    ``events(k)``: the loop events of the k-th batch; ``address``, ``instance``: as posing_as's."""
    import asyncio
    import threading

    from ris_core.net.telemetry import TelemetryBatcher

    stop, failed = threading.Event(), []

    async def run() -> None:
        batcher = TelemetryBatcher(name)
        async with posing_as(config_path, name, address=address, instance=instance) as send:
            k = 0
            while not stop.is_set():
                for event in events(k) if events else []:
                    batcher.add(event)
                k += 1
                (msg,) = batcher.flush(time.time(), state)
                send(msg.json)
                await asyncio.sleep(every_s)

    def main() -> None:
        try:
            asyncio.run(run())
        except BaseException as exc:  # reported to the test, not lost in the thread
            failed.append(exc)

    thread = threading.Thread(target=main, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(timeout=10)
    if failed:
        raise failed[0]
