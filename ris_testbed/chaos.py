"""Seeded fault-injecting UDP relay between two daemons, and ``ris-testbed chaos``.

Two daemons A and B normally send datagrams straight to each other. To emulate a lossy factory
network a relay sits between them and binds two sockets:

* ``listen_a``: A is configured to send here as if it were B. Datagrams arriving here are forwarded
  *from the listen_b socket* to B's real address.
* ``listen_b``: B sends here as if it were A; forwarded from the listen_a socket to A's real address.

So each daemon sees its peer at one relay address, both for sending and as the source of what it
receives, and no daemon needs to know the relay exists.

The fault model is a sans-IO core, :class:`FaultPolicy` (one per direction): datagrams and ``now``
in, ``(release_time, bytes)`` out, no clock and no sockets inside, deterministic for a seed. The
asyncio shell :class:`ChaosRelay` owns the sockets and a single timer; :class:`ChaosNetwork` puts
one relay on every link of the three-daemon testbed.

The core is in ris_testbed/chaos_policy.py, the relays in ris_testbed/chaos_relay.py, the command
line here; every name is importable from here.
"""

from __future__ import annotations

import argparse
import asyncio
import ipaddress
import sys
from typing import Any

from ris_core.shell.daemon import stop_on_signals
from ris_core.errors import ConfigError

from .chaos_policy import (  # noqa: F401
    DEFAULT_MAX_HOLD_S, Addr, FaultPolicy, FaultSpec, PolicyStats, Release, _check_duration, _check_probability,
    derive_seed,
)
from .chaos_relay import DEFAULT_LINKS, DEFAULT_LISTEN_HOST, ChaosNetwork, ChaosRelay, LinkCounters  # noqa: F401

__all__ = [
    "Addr",
    "FaultSpec",
    "FaultPolicy",
    "PolicyStats",
    "LinkCounters",
    "ChaosRelay",
    "ChaosNetwork",
    "DEFAULT_LINKS",
    "derive_seed",
    "parse_hostport",
    "format_hostport",
    "register",
    "run",
]


def parse_hostport(text: str, default_host: str = DEFAULT_LISTEN_HOST) -> Addr:
    """Parse ``HOST:PORT``, ``[IPv6]:PORT`` or a bare ``PORT`` (host ``default_host``)."""
    text = text.strip()
    if text.startswith("["):
        host, sep, rest = text[1:].partition("]")
        if not sep or not rest.startswith(":"):
            raise ConfigError(f"chaos: bad address {text!r} (expected [IPv6]:PORT)")
        port_text = rest[1:]
    elif text.count(":") == 1:
        host, port_text = text.split(":")
    elif ":" not in text:
        host, port_text = default_host, text
    else:
        raise ConfigError(f"chaos: bad address {text!r} (write IPv6 as [ADDR]:PORT)")
    if not host:
        host = default_host
    try:
        port = int(port_text)
    except ValueError:
        raise ConfigError(f"chaos: bad port in {text!r}") from None
    if not 0 <= port < 65536:
        raise ConfigError(f"chaos: port out of range in {text!r}")
    return (host, port)


def format_hostport(addr: Addr) -> str:
    """Inverse of :func:`parse_hostport` (brackets around IPv6 literals)."""
    host, port = addr[0], addr[1]
    try:
        if ipaddress.ip_address(host).version == 6:
            return f"[{host}]:{port}"
    except ValueError:
        pass
    return f"{host}:{port}"


def _probability(text: str) -> float:
    try:
        return _check_probability("probability", float(text))
    except (ValueError, ConfigError) as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _milliseconds(text: str) -> float:
    try:
        return _check_duration("duration", float(text))
    except (ValueError, ConfigError) as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


# (option stem, FaultSpec field, argparse type, scale from option units to spec units, help)
_FAULT_OPTIONS = (
    ("loss", "loss", _probability, 1.0, "probability a datagram is dropped"),
    ("duplicate", "duplicate", _probability, 1.0, "probability a datagram is sent twice"),
    ("reorder", "reorder", _probability, 1.0, "probability a datagram is held behind the next"),
    ("delay-ms", "delay_s", _milliseconds, 1e-3, "fixed one-way delay in ms"),
    ("jitter-ms", "jitter_s", _milliseconds, 1e-3, "extra uniform delay in [0, X] ms"),
    ("max-hold-ms", "max_hold_s", _milliseconds, 1e-3, "longest hold of a reordered datagram"),
)


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``chaos`` sub-command; its handler is stored as ``func`` (``run(args) -> int``)."""
    p = subparsers.add_parser(
        "chaos",
        help="fault-injecting UDP relay between two daemons",
        description=(
            "Relay UDP between daemon A and daemon B with seeded loss, duplication, reordering, "
            "delay and jitter. Point A at the printed listen_a address in place of B, and B at "
            "listen_b in place of A. Runs until SIGINT/SIGTERM, then prints the counters."
        ),
    )
    p.add_argument("--a", required=True, metavar="HOST:PORT", help="daemon A's real address")
    p.add_argument("--b", required=True, metavar="HOST:PORT", help="daemon B's real address")
    p.add_argument("--listen-a", default=f"{DEFAULT_LISTEN_HOST}:0", metavar="HOST:PORT",
                   help="socket A sends to (default 127.0.0.1, ephemeral port)")
    p.add_argument("--listen-b", default=f"{DEFAULT_LISTEN_HOST}:0", metavar="HOST:PORT",
                   help="socket B sends to (default 127.0.0.1, ephemeral port)")
    for stem, fld, typ, scale, text in _FAULT_OPTIONS:
        default = round(getattr(FaultSpec(), fld) / scale, 9)
        p.add_argument(f"--{stem}", type=typ, default=default, metavar="X",
                       help=f"{text}, both directions (default {default:g})")
        for suffix, way in (("ab", "A to B"), ("ba", "B to A")):
            p.add_argument(f"--{stem}-{suffix}", type=typ, default=None, metavar="X",
                           help=f"override for {way}")
    p.add_argument("--seed", type=int, default=0, help="seed of the fault generator (default 0)")
    p.add_argument("--duration-s", type=float, default=None, metavar="S",
                   help="stop after S seconds instead of waiting for a signal")
    p.set_defaults(func=run)
    return p


def _spec_from_args(args: argparse.Namespace, suffix: str) -> FaultSpec:
    values = {}
    for stem, fld, _, scale, _ in _FAULT_OPTIONS:
        attr = stem.replace("-", "_")
        override = getattr(args, f"{attr}_{suffix}")
        values[fld] = (getattr(args, attr) if override is None else override) * scale
    return FaultSpec(**values)


async def _serve(args: argparse.Namespace) -> dict[str, LinkCounters]:
    a_addr = parse_hostport(args.a)
    b_addr = parse_hostport(args.b)
    relay = ChaosRelay(
        a_addr,
        b_addr,
        listen_a=parse_hostport(args.listen_a),
        listen_b=parse_hostport(args.listen_b),
        a_to_b=_spec_from_args(args, "ab").policy(derive_seed(args.seed, "a_to_b")),
        b_to_a=_spec_from_args(args, "ba").policy(derive_seed(args.seed, "b_to_a")),
    )
    with stop_on_signals(asyncio.Event()) as stop:
        async with relay:
            print(f"chaos a={format_hostport(a_addr)} b={format_hostport(b_addr)} seed={args.seed}")
            print(f"listen_a={format_hostport(relay.listen_a_addr)}")
            print(f"listen_b={format_hostport(relay.listen_b_addr)}", flush=True)
            try:
                await asyncio.wait_for(stop.wait(), timeout=args.duration_s)
            except TimeoutError:
                pass
            return relay.counters


def run(args: argparse.Namespace) -> int:
    """Handler of ``ris-testbed chaos``: 0 on a clean stop, 2 on a bad option, 1 if binding fails."""
    try:
        counters = asyncio.run(_serve(args))
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"error: chaos relay: {exc}", file=sys.stderr)
        return 1
    for name, c in counters.items():
        print(name + " " + " ".join(f"{k}={v}" for k, v in c.as_dict().items()))
    sys.stdout.flush()
    return 0
