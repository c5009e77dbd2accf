"""Start the three daemons as separate OS processes on 127.0.0.1 and always stop them again.

Used by ``ris-testbed demo``, the benchmarks and the integration tests. Ports are chosen free for
each run; every daemon's log goes to a file in the run directory; ``stop()`` sends SIGTERM, waits,
and kills what does not exit, so no process outlives its run.
"""

from __future__ import annotations

import contextlib
import copy
import os
import random
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import yaml

from ris_core.net.auth import write_key_file
from ris_core.config import key_path, source_of

__all__ = ["free_udp_ports", "run_config", "ensure_key", "DaemonSet", "DAEMONS"]

DAEMONS = {
    "emulator": "channel_emulator.daemon",
    "controller": "ris_controller.daemon",
    "ue_agent": "ue_agent.daemon",
}


# Where free ports come from when several runners share one machine (test workers, demos side by
# side): "LO-HI" is a range this process hands out from, below the kernel's ephemeral range, so that
# no other process's bind to port 0 can take a port between its release and a daemon's bind.
PORT_RANGE_ENV = "RIS_TESTBED_PORT_RANGE"
_next_port: int | None = None


def _port_range() -> tuple[int, int] | None:
    text = os.environ.get(PORT_RANGE_ENV)
    if not text:
        return None
    try:
        lo, hi = (int(v) for v in text.split("-"))
    except ValueError:
        raise ValueError(f"{PORT_RANGE_ENV}={text!r}: expected LO-HI") from None
    if not 1024 <= lo < hi <= 65536:
        raise ValueError(f"{PORT_RANGE_ENV}={text!r}: expected 1024 <= LO < HI <= 65536")
    return lo, hi


def free_udp_ports(n: int) -> list[int]:
    """``n`` distinct UDP ports that were free a moment ago (bound together, then released): from
    the kernel's ephemeral range, or in turn from ``RIS_TESTBED_PORT_RANGE`` when it is set."""
    global _next_port
    socks = []
    try:
        span = _port_range()
        if span is None:
            for _ in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.bind(("127.0.0.1", 0))
                socks.append(s)
        else:
            lo, hi = span
            if _next_port is None or not lo <= _next_port < hi:
                _next_port = lo + random.randrange(hi - lo)  # processes sharing a range start apart
            for _ in range(hi - lo):
                if len(socks) == n:
                    break
                port, _next_port = _next_port, lo + (_next_port + 1 - lo) % (hi - lo)
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                try:
                    s.bind(("127.0.0.1", port))
                except OSError:
                    s.close()
                    continue
                socks.append(s)
            if len(socks) < n:
                raise OSError(f"{PORT_RANGE_ENV}: fewer than {n} free UDP ports in {lo}-{hi}")
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _absolute(cfg: dict, value: str | None) -> str | None:
    if not value or os.path.isabs(value) or source_of(cfg).startswith("<"):
        return value
    return str((Path(source_of(cfg)).parent / value).resolve())


def ensure_key(cfg: dict, directory: Path) -> str | None:
    """The key file a local daemon set runs with: the config's, or, where authentication is on
    and the config names none (or names one that does not exist yet), ``directory/testbed.key``,
    created with mode 0600 if it is not there. None when the config turns authentication off."""
    net = cfg["network"]
    if net["key_env"]:
        return None  # the daemons read the environment variable
    named = key_path(cfg)
    if named and os.path.exists(named):
        return str(Path(named).resolve())
    if not net["require_auth"]:
        return None
    path = (directory / "testbed.key").resolve()
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        write_key_file(path)
    return str(path)


def run_config(cfg: dict, path: Path, *, ports: dict[str, int] | None = None, make_key: bool = True) -> Path:
    """Write ``cfg`` to ``path`` with free loopback ports, and with the paths it names made
    absolute, so the daemons can be started from anywhere. With ``make_key`` (the default) a
    config that requires authentication but has no key file yet gets one beside ``path``
    (:func:`ensure_key`), so a local run is authenticated like the testbed it stands for."""
    out = copy.deepcopy({k: v for k, v in cfg.items() if not k.startswith("_")})
    ris = out["scenario"]["ris"]
    if Path(ris["layout"]).suffix.lower() in (".yaml", ".yml", ".csv"):
        ris["layout"] = _absolute(cfg, ris["layout"])
    if make_key:
        out["network"]["key_file"] = ensure_key(cfg, path.parent)
    else:
        named = key_path(cfg)
        out["network"]["key_file"] = str(Path(named).resolve()) if named else None
    if ports is None:
        ports = dict(zip(("emulator", "controller", "ue_agent", "tool"), free_udp_ports(4)))
    for name, port in ports.items():
        out["network"][name] = {"host": "127.0.0.1", "port": port}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(out, sort_keys=False))
    return path


def popen_daemon(module: str, args: list[str], *, log, env: dict) -> subprocess.Popen:
    """``python -m module *args`` with its output in ``log``: how a daemon is started."""
    return subprocess.Popen([sys.executable, "-m", module, *args], stdout=log, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL, env=env)


# How DaemonSet starts a daemon: a callable as :func:`popen_daemon` returning an object with Popen's
# pid, poll, wait, returncode, send_signal and kill. A caller that starts hundreds of daemons may set
# one that gives the same process more cheaply (the test suite forks them from a process that has
# imported them already: tests/forkserver.py); the default is the plain `python -m`.
spawn_daemon = popen_daemon


class DaemonSet:
    """The daemons of one run. Use as a context manager; ``stop()`` is idempotent."""

    def __init__(self, config_path: Path, log_dir: Path, *, env: dict | None = None) -> None:
        self.config_path = Path(config_path)
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen] = {}
        self._logs: dict[str, object] = {}
        self.env = {**os.environ, **(env or {})}

    def start(self, name: str, *extra: str, wait_s: float = 20.0) -> subprocess.Popen:
        """Start one daemon and wait until it has bound its socket (its 'listening' line)."""
        log_path = self.log_dir / f"{name}.log"
        if name in self._logs:  # a restart: keep appending to the same log
            self._logs[name].close()
        offset = log_path.stat().st_size if log_path.exists() else 0
        log = open(log_path, "ab")
        self._logs[name] = log
        args = ["--config", str(self.config_path), "--log-format", "json", *extra]
        proc = spawn_daemon(DAEMONS[name], args, log=log, env=self.env)
        self.procs[name] = proc
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            # exited is read before the log, so a daemon that listened and then ended at once (a
            # refused StartRun: exit 2) counts as started and its caller reads its status
            exited = proc.poll() is not None
            with contextlib.suppress(OSError):
                if b"listening on" in log_path.read_bytes()[offset:]:
                    return proc
            if exited:
                raise RuntimeError(f"{name} exited with status {proc.returncode}: {self.tail(name)}")
            time.sleep(0.02)
        raise RuntimeError(f"{name} did not start within {wait_s} s: {self.tail(name)}")

    def tail(self, name: str, lines: int = 5) -> str:
        with contextlib.suppress(OSError):
            return " | ".join((self.log_dir / f"{name}.log").read_text(errors="replace").splitlines()[-lines:])
        return ""

    def wait(self, name: str, timeout_s: float) -> int:
        return self.procs[name].wait(timeout=timeout_s)

    def kill(self, name: str) -> None:
        """SIGKILL, as a crash would."""
        proc = self.procs.get(name)
        if proc and proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=10)

    def stop(self, timeout_s: float = 10.0) -> dict[str, int]:
        codes = {}
        for name, proc in self.procs.items():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for name, proc in self.procs.items():
            try:
                codes[name] = proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                codes[name] = proc.wait(timeout=timeout_s)
        for log in self._logs.values():
            log.close()
        self._logs.clear()
        return codes

    def __enter__(self) -> "DaemonSet":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
