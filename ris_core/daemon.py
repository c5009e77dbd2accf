"""What the three daemon shells share: arguments, config, key, socket, signals, exit codes.

Each daemon is a thin asyncio shell around its sans-IO core. This module gives them the same
command-line surface (``--config``, ``--log-format``, ``--peer NAME=HOST:PORT``), the same error
handling (a user's mistake or a port in use: one line, exit status 2; SIGINT/SIGTERM: clean exit 0)
and the same view of the network section.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import errno
import os
import signal
import sys
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass

from .config import load_config, source_of
from .errors import ConfigError, DeviceError
from .log import configure_logging, get_logger
from .protocol import Role
from .transaction import RetransmissionPolicy

__all__ = ["NAMES", "ROLE_OF", "Network", "common_arguments", "run_daemon", "parse_peer", "check_shared_config",
           "event_loop_factory", "running_loop_name"]

NAMES = ("emulator", "controller", "ue_agent", "tool")
ROLE_OF = {"emulator": Role.EMULATOR, "controller": Role.CONTROLLER, "ue_agent": Role.UE, "tool": Role.TOOL}


def parse_peer(text: str) -> tuple[str, tuple[str, int]]:
    name, sep, addr = text.partition("=")
    host, _, port = addr.rpartition(":")
    if not sep or name not in NAMES or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected NAME=HOST:PORT with NAME one of {', '.join(NAMES)}, got {text!r}")
    return name, (host.strip("[]"), int(port))


def common_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=None, help="YAML config (default: the embedded paper scenario)")
    parser.add_argument("--log-format", choices=("console", "json"), default=None,
                        help="log format (default: console on a terminal, JSON otherwise)")
    parser.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"))
    parser.add_argument("--peer", action="append", type=parse_peer, default=[], metavar="NAME=HOST:PORT",
                        help="send to this address for peer NAME instead of the config's (e.g. through a relay)")


@dataclass
class Network:
    """The network section seen by one daemon: where it binds, where it sends."""

    me: str
    bind: tuple[str, int]
    peers: dict[str, tuple[str, int]]
    rto_s: float
    max_tries: int
    peer_timeout_s: float
    key: bytes | None
    require_auth: bool
    policy: RetransmissionPolicy

    @classmethod
    def from_config(cls, cfg: Mapping, me: str, overrides=()) -> "Network":
        net = cfg["network"]
        peers = {n: (net[n]["host"], net[n]["port"]) for n in NAMES if n != me}
        peers.update(dict(overrides))
        key = None
        if net["key_file"] or net["key_env"]:
            from .auth import load_key

            path = net["key_file"]
            if path and not os.path.isabs(path) and not source_of(cfg).startswith("<"):
                path = os.path.join(os.path.dirname(source_of(cfg)), path)
            try:
                key = load_key(path, net["key_env"])
            except ConfigError as exc:
                which = "network.key_file" if path else "network.key_env"
                raise ConfigError(f"{source_of(cfg)}: {which}: {exc}") from None
        policy = RetransmissionPolicy(initial_rto_s=net["rto_s"], min_rto_s=net["min_rto_s"],
                                      max_rto_s=net["max_rto_s"], max_tries=net["max_tries"])
        return cls(me, (net[me]["host"], net[me]["port"]), peers, net["rto_s"], net["max_tries"],
                   net["peer_timeout_s"], key, net["require_auth"], policy)

    def reply_address(self, role: Role):
        for name, r in ROLE_OF.items():
            if r == role and name in self.peers:
                return self.peers[name]
        return None


def check_shared_config(cfg: Mapping) -> None:
    """What the schema cannot check, checked by every daemon alike (``ConfigError`` naming the
    file and the key): the RIS layout and the driver types. The three daemons share one file, so a
    mistake in it stops each of them at start, not only the one that happens to use the key."""
    from .signal_model import layout_from_config

    layout_from_config(cfg)
    from .drivers import resolve_driver

    for kind, spec in cfg["drivers"].items():
        type_name = spec["type"]
        try:
            resolve_driver(kind, type_name)
        except LookupError:
            raise ConfigError(f"{source_of(cfg)}: drivers.{kind}.type: unknown {kind} driver {type_name!r}") from None
        except Exception as exc:  # ImportError, AttributeError, anything a driver module raises
            text = " ".join(f"{type(exc).__name__}: {exc}".split())
            raise ConfigError(f"{source_of(cfg)}: drivers.{kind}.type: cannot load {type_name}: {text}") from None


@contextlib.contextmanager
def stop_on_signals(stop: asyncio.Event):
    """Set ``stop`` on SIGINT/SIGTERM while the block runs, then restore the default handling.

    Where the running loop cannot take signal handlers (off the main thread, Windows) nothing is
    installed and the process keeps the default behaviour.
    """
    loop = asyncio.get_running_loop()
    installed = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
            installed.append(sig)
        except (NotImplementedError, RuntimeError):
            pass
    try:
        yield stop
    finally:
        for sig in installed:
            loop.remove_signal_handler(sig)


def event_loop_factory(cfg: Mapping):
    """The loop factory ``network.event_loop`` asks for (None: asyncio's default loop).

    uvloop cuts the event loop's own cost per datagram roughly in half (docs/benchmarks.md); it
    is an optional dependency (``pip install 'ris-testbed[fast]'``)."""
    choice = cfg["network"]["event_loop"]
    if choice == "asyncio":
        return None
    try:
        import uvloop
    except ImportError:
        if choice == "auto":
            return None
        raise ConfigError(f"{source_of(cfg)}: network.event_loop: uvloop is not installed "
                          "(pip install uvloop, or the 'fast' extra)") from None
    return uvloop.new_event_loop


def running_loop_name() -> str:
    """"uvloop" or "asyncio": the event loop this daemon runs on (logged at start)."""
    return "uvloop" if type(asyncio.get_running_loop()).__module__.startswith("uvloop") else "asyncio"


def run_daemon(
    name: str,
    parser: argparse.ArgumentParser,
    main: Callable[[argparse.Namespace, dict, asyncio.Event], Awaitable[int]],
    argv: list[str] | None = None,
    *,
    network_name: str,
) -> int:
    """Parse arguments, load the config, run ``main`` until it returns or a signal arrives."""
    args = parser.parse_args(argv)
    configure_logging(args.log_format, args.log_level)
    log = get_logger(name)
    try:
        cfg = load_config(args.config)
        check_shared_config(cfg)
    except ConfigError as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 2

    async def runner() -> int:
        with stop_on_signals(asyncio.Event()) as stop:
            return await main(args, cfg, stop)

    try:
        loop_factory = event_loop_factory(cfg)
    except ConfigError as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 2
    try:
        with asyncio.Runner(loop_factory=loop_factory) as runner_:
            return runner_.run(runner())
    except ConfigError as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        if exc.errno in (errno.EADDRINUSE, errno.EADDRNOTAVAIL, errno.EACCES):
            print(f"{name}: error: cannot bind: {exc.strerror} ({source_of(cfg)}: network.{network_name})", file=sys.stderr)
            return 2
        raise
    except DeviceError as exc:
        log.error("device_error", error=str(exc))
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 0
