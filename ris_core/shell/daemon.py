"""What the three daemon shells share: arguments, config, key, socket, signals, exit codes.

Each daemon is a thin asyncio shell around its sans-IO core. This module gives them the same
command-line surface (``--config``, ``--log-format``, ``--peer NAME=HOST:PORT``), the same error
handling (a user's mistake or a port in use: one line, exit status 2; a result file that cannot be
written: one line, exit status 74; SIGINT/SIGTERM/SIGHUP: a clean stop) and the same view of the network
section. :func:`check_shared_config` is the one validation every daemon and ``ris-testbed config
--check`` run at start.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import errno
import os
import signal
import socket
import sys
import types
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass

from ris_core.config import DEFAULT_KEY_FILE, GIB, is_host, key_path, load_config, source_of
from ris_core.errors import ConfigError, DeviceError
from ris_core.records.results import EX_IOERR, is_io_error
from ris_core.log import configure_logging, get_logger
from ris_core.net.protocol import Role
from ris_core.net.transaction import RetransmissionPolicy

__all__ = ["NAMES", "ROLE_OF", "Network", "common_arguments", "run_daemon", "parse_peer", "check_shared_config",
           "bind_error", "STOP_SIGNALS", "stop_on_signals", "DefaultsHelpFormatter",
           "event_loop_factory", "running_loop_name", "load_network_key", "OneLineArgumentParser",
           "one_line_errors", "EX_IOERR"]

NAMES = ("emulator", "controller", "ue_agent", "tool")
ROLE_OF = {"emulator": Role.EMULATOR, "controller": Role.CONTROLLER, "ue_agent": Role.UE, "tool": Role.TOOL}


def parse_peer(text: str) -> tuple[str, tuple[str, int]]:
    name, sep, addr = text.partition("=")
    host, _, port = addr.rpartition(":")
    if (not sep or name not in NAMES or not is_host(host.strip("[]")) or not port.isdigit()
            or not 0 < int(port) < 65536):
        raise argparse.ArgumentTypeError(f"expected NAME=HOST:PORT with NAME one of {', '.join(NAMES)}, got {text!r}")
    return name, (host.strip("[]"), int(port))


def common_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=None, help="YAML config (default: the embedded paper scenario)")
    parser.add_argument("--log-format", choices=("console", "json"), default=None,
                        help="log format (default: console on a terminal, JSON otherwise)")
    parser.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"),
                        help="log lines from this level up")
    parser.add_argument("--peer", action="append", type=parse_peer, default=[], metavar="NAME=HOST:PORT",
                        help="send to this address for peer NAME instead of the config's (e.g. through a relay)")
    parser.add_argument("--key-file", default=None, metavar="PATH",
                        help="the shared key file, instead of the config's network.key_file (a systemd unit "
                             "passes its credential: --key-file %%d/testbed.key)")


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
    monitor: tuple[str, int] | None = None  # the live view's address (network.monitor); None: no telemetry
    telemetry_interval_s: float = 0.1
    ues: tuple = ()  # several UEs (a config's ues:): each UE's address, by instance

    @classmethod
    def from_config(cls, cfg: Mapping, me: str, overrides=()) -> "Network":
        net = cfg["network"]
        peers = {n: (net[n]["host"], net[n]["port"]) for n in NAMES if n != me}
        peers.update(dict(overrides))
        key = load_network_key(cfg)
        policy = RetransmissionPolicy(initial_rto_s=net["rto_s"], min_rto_s=net["min_rto_s"],
                                      max_rto_s=net["max_rto_s"], max_tries=net["max_tries"])
        monitor = (net["monitor"]["host"], net["monitor"]["port"]) if net["monitor"]["host"] is not None else None
        from ris_core.config import ue_addresses

        return cls(me, (net[me]["host"], net[me]["port"]), peers, net["rto_s"], net["max_tries"],
                   net["peer_timeout_s"], key, net["require_auth"] and key is not None, policy, monitor,
                   net["telemetry_interval_s"], tuple(ue_addresses(cfg)))

    def endpoint_core(self, role: Role, **kwargs):
        """The sans-IO endpoint of this daemon's node: its key, its retransmission policy, and
        the configured address of every role it answers (replies never go to a source address)."""
        from ris_core.net.endpoint import EndpointCore

        peers: dict = {r: a for r in Role if (a := self.reply_address(r)) is not None}
        if self.ues and role != Role.UE:  # several UEs: each (UE, instance) at its own address
            peers.pop(Role.UE, None)
            peers |= {(Role.UE, i): a for i, a in enumerate(self.ues)}
        return EndpointCore(role, key=self.key, require_auth=self.require_auth, policy=self.policy,
                            reply_address=peers, **kwargs)

    def reply_address(self, role: Role):
        if role == Role.MONITOR:
            # The monitor's Hello is answered there, which tells us its boot (telemetry names it).
            return self.monitor
        for name, r in ROLE_OF.items():
            if r == role and name in self.peers:
                return self.peers[name]
        return None


def load_network_key(cfg: Mapping):
    """The shared key the config names (``SecretKey``), or None where authentication is off.

    Authentication is the default: without ``network.require_auth: false`` a config must name a
    key, and a named key must exist and be private to its owner (``ConfigError`` otherwise, one
    line naming the file, the key and the fix)."""
    from ris_core.net.auth import load_key

    net = cfg["network"]
    src = source_of(cfg)
    if net["key_env"]:
        try:
            return load_key(None, net["key_env"])
        except ConfigError as exc:
            raise ConfigError(f"{src}: network.key_env: {exc}") from None
    path = key_path(cfg)
    if not path or not os.path.exists(path):
        if not net["require_auth"]:
            return None  # explicitly unauthenticated, and no key to sign with
        if not path:
            raise ConfigError(f"{src}: network.key_file: authentication is on and no key is set; run "
                              "`ris-testbed keygen` and name the file it writes here (or set "
                              "network.require_auth: false to run unauthenticated)")
        raise ConfigError(f"{src}: network.key_file: no key at {path}; run `ris-testbed keygen"
                          f"{'' if net['key_file'] == DEFAULT_KEY_FILE else ' --out ' + path}` and copy the "
                          "file to every host of the testbed (or set network.require_auth: false)")
    try:
        return load_key(path)
    except ConfigError as exc:
        raise ConfigError(f"{src}: network.key_file: {exc}") from None


def _check_memory(cfg: Mapping, layout, extra: Callable[[Mapping], dict[str, int]] | None = None) -> None:
    """The arrays the configured scan, layout and codebook need, against ``limits.max_array_bytes``.

    A fixed, configurable bound (not the host's free memory), so the check gives the same answer
    on every machine. Sizes are the largest arrays built: element phasors of every scan position
    (complex128), and what ``extra`` adds (the controller's algorithm, e.g. the codebook's
    candidate phasors: ris_core does not know the algorithms, their package tells)."""
    limit = cfg["limits"]["max_array_bytes"]
    src = source_of(cfg)
    nx, ny = cfg["scan"]["points"]
    elements = layout.num_elements
    need = {"scan.points": nx * ny * max(elements, 3) * 16}
    if extra is not None:
        try:
            need.update(extra(cfg))
        except ConfigError as exc:
            raise ConfigError(f"{src}: {exc}") from None
    for key, nbytes in need.items():
        if nbytes > limit:
            what = (f" ({nx * ny} positions x {elements} elements)" if key == "scan.points" else "")
            raise ConfigError(f"{src}: {key}: needs arrays of {nbytes / GIB:.1f} GiB{what}, more than "
                              f"limits.max_array_bytes ({limit / GIB:.1f} GiB); make it smaller or raise the limit")


def check_shared_config(cfg: Mapping, array_needs: Callable[[Mapping], dict[str, int]] | None = None, *,
                        key: bool = True) -> None:
    """What the schema cannot check, checked by every daemon alike (``ConfigError`` naming the
    file and the key): the RIS layout and the driver types. The three daemons share one file, so a
    mistake in it stops each of them at start, not only the one that happens to use the key. Driver
    arguments are checked as their constructors check them, without opening a port or looking up
    a host (the file is checked on every host, and only one of them has the device).
    ``key=False`` leaves out the network key, for what sends no datagram (a campaign point)."""
    from ris_core.model.signal_model import layout_from_config

    layout = layout_from_config(cfg)
    _check_memory(cfg, layout, array_needs)
    from ris_core.model.mobility import Trajectory, is_continuous

    if is_continuous(cfg):  # a trajectory file that cannot be read stops every daemon alike
        try:
            Trajectory.from_config(cfg)
        except ConfigError as exc:
            raise ConfigError(f"{source_of(cfg)}: {exc}") from None
    from ris_core.drivers import check_driver

    for kind, spec in cfg["drivers"].items():
        check_driver(kind, spec, source=source_of(cfg), layout=layout)
    if key:
        load_network_key(cfg)


def _resolve_bind_host(cfg: Mapping, network_name: str) -> None:
    """Look up the host this daemon binds to (``config --check`` checks its syntax only, so that
    one file can be checked anywhere): a name that does not resolve is one line, not a traceback."""
    host, port = cfg["network"][network_name]["host"], cfg["network"][network_name]["port"]
    try:
        socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    except socket.gaierror as exc:
        raise ConfigError(f"{source_of(cfg)}: network.{network_name}.host: cannot resolve {host!r}: "
                          f"{exc.strerror or exc}") from None
    except UnicodeError as exc:  # a label the IDNA codec refuses (e.g. longer than 63 characters)
        raise ConfigError(f"{source_of(cfg)}: network.{network_name}.host: cannot resolve {host!r}: {exc}") from None


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """``--help`` shows every option's default: appended as ``(default: X)`` where the help text
    does not already say it (argparse's ArgumentDefaultsHelpFormatter adds it everywhere, also
    ``(default: None)`` to options whose help explains what leaving them out means)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "default" in text.lower() or not action.option_strings or action.default in (None, False, [], ()):
            return text
        if action.default is argparse.SUPPRESS or isinstance(action, argparse._VersionAction):
            return text
        return f"{text} (default: %(default)s)"


class OneLineArgumentParser(argparse.ArgumentParser):
    """A usage error as one line (``prog: error: ...``) and exit status 2, without argparse's
    usage block (``--help`` still shows it, with every default: :class:`DefaultsHelpFormatter`)."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", DefaultsHelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def one_line_errors(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Give an existing parser :class:`OneLineArgumentParser`'s error handling and help."""
    parser.error = types.MethodType(OneLineArgumentParser.error, parser)
    if parser.formatter_class is argparse.HelpFormatter:
        parser.formatter_class = DefaultsHelpFormatter
    return parser


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


@contextlib.contextmanager
def stop_on_signals(stop: asyncio.Event):
    """Set ``stop`` on SIGINT, SIGTERM or SIGHUP while the block runs, then restore the default
    handling; ``stop.signal`` is the first signal that came (None until one does).

    SIGHUP (the terminal closed, an ssh session dropped) stops as SIGTERM does: cleanly, the run
    directory saying ``interrupted``, where its default would kill the process mid-write and leave
    ``running``. Where the running loop cannot take signal handlers (off the main thread, Windows)
    nothing is installed and the process keeps the default behaviour.
    """
    loop = asyncio.get_running_loop()
    installed = []
    stop.signal = None

    def on_signal(sig: signal.Signals) -> None:
        if stop.signal is None:
            stop.signal = sig
        stop.set()

    for sig in STOP_SIGNALS:
        try:
            loop.add_signal_handler(sig, on_signal, sig)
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


def bind_error(cfg: Mapping, name: str, network_name: str, exc: OSError) -> str:
    """The one line for an address this daemon cannot bind: which address and key, and, where it
    is in use, the likeliest cause: the same daemon already running (a second terminal, a unit)."""
    bind = cfg["network"][network_name]
    src = source_of(cfg)
    line = f"cannot bind {bind['host']}:{bind['port']}: {exc.strerror} ({src}: network.{network_name})"
    if exc.errno == errno.EADDRINUSE:
        line += (f"; another {name} may already be running there (`ris-testbed status --config {src}` "
                 "asks it), or give this one another port")
    return line


def run_daemon(
    name: str,
    parser: argparse.ArgumentParser,
    main: Callable[[argparse.Namespace, dict, asyncio.Event], Awaitable[int]],
    argv: list[str] | None = None,
    *,
    network_name: str,
    array_needs: Callable[[Mapping], dict[str, int]] | None = None,
) -> int:
    """Parse arguments, load the config, run ``main`` until it returns or a signal arrives.
    ``array_needs`` adds the daemon's own large arrays to the memory bound (the controller's
    algorithm)."""
    one_line_errors(parser)
    args = parser.parse_args(argv)
    configure_logging(args.log_format, args.log_level)
    log = get_logger(name)
    try:
        cfg = load_config(args.config)
        if args.key_file:  # checked like the config's own key file, by check_shared_config
            cfg["network"]["key_file"] = os.path.abspath(args.key_file)
        check_shared_config(cfg, array_needs)
    except ConfigError as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 2
    if not cfg["network"]["require_auth"]:
        # Said once, at start, where an operator looks: the default is on, so this is a choice
        # someone made in the file, and it should not go unnoticed on a shared network.
        bind = cfg["network"][network_name]
        log.warning("unauthenticated", setting="network.require_auth: false", config=source_of(cfg),
                    exposes=f"datagrams without a valid tag are accepted: anyone who can send UDP to "
                            f"{bind['host']}:{bind['port']} can drive this daemon (the RIS configuration, "
                            "the UE's moves, its measurements and feedback)",
                    fix="run `ris-testbed keygen` and remove network.require_auth: false")

    async def runner() -> int:
        with stop_on_signals(asyncio.Event()) as stop:
            return await main(args, cfg, stop)

    try:
        loop_factory = event_loop_factory(cfg)
        _resolve_bind_host(cfg, network_name)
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
        if is_io_error(exc):
            # a full disk or a failing one: one line naming the file; the records before are intact
            what = str(exc) if not exc.filename else f"cannot write {exc.filename}: {exc.strerror}"
            log.error("io_error", error=what)
            print(f"{name}: error: {what}", file=sys.stderr)
            return EX_IOERR
        if isinstance(exc, socket.gaierror):  # a name that stopped resolving after the start check
            print(f"{name}: error: cannot resolve a host name: {exc.strerror or exc} ({source_of(cfg)}: network)",
                  file=sys.stderr)
            return 2
        if exc.errno in (errno.EADDRINUSE, errno.EADDRNOTAVAIL, errno.EACCES):
            print(f"{name}: error: {bind_error(cfg, name, network_name, exc)}", file=sys.stderr)
            return 2
        raise
    except DeviceError as exc:
        log.error("device_error", error=str(exc))
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 0
