"""``ris-testbed watch``: the live view of a running scan, or the replay of a run directory."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import ipaddress
import os
import sys

from ris_core.config import load_config
from ris_core.shell.daemon import stop_on_signals
from ris_core.errors import ConfigError
from ris_core.extras import require_extra

__all__ = ["register", "DEFAULT_HTTP"]

DEFAULT_HTTP = ("127.0.0.1", 8642)  # loopback: the page has no login (8787 is Dask's dashboard)


def parse_http(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def cmd_watch(args: argparse.Namespace) -> int:
    from pathlib import Path

    require_extra(extra="watch", feature="watch")
    from .server import serve_watch

    replay = None
    if args.run_dirs:
        from .replay import load_runs

        if args.config is not None:
            raise ConfigError("watch: give a run directory or --config, not both")
        replay, cfg = load_runs([Path(d) for d in args.run_dirs])
    else:
        cfg = load_config(args.config)
    if not _is_loopback(args.http[0]):
        print(f"watch: warning: serving on {args.http[0]}, beyond this host; the page is read-only and has "
              "no login", file=sys.stderr)

    # An observer: on a machine the loop's daemons share, they go first (the loop's rate with the
    # view attached is held within 5 % of its rate without, `ris-testbed bench`).
    with contextlib.suppress(OSError, AttributeError):
        os.nice(10)

    async def main() -> int:
        with stop_on_signals(asyncio.Event()) as stop:
            return await serve_watch(cfg, args.http, stop, replay=replay)

    try:
        return asyncio.run(main())
    except KeyboardInterrupt:
        return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "watch", help="live view of a running scan in a browser (or replay a run directory)",
        description="Serve the live view: the RIS pattern, received power, the scan map and counters, "
                    "fed by the daemons' telemetry to network.monitor; with RUN_DIR, replay that run (with "
                    "several, or a directory of them, the UEs of one multi-UE experiment).")
    p.add_argument("run_dirs", nargs="*", default=[], metavar="RUN_DIR",
                   help="a finished run directory to replay instead of watching the daemons; several UEs "
                        "(ues:): their ue-agents' run directories, or the directory holding them")
    p.add_argument("--config", default=None, help="YAML config the daemons run with (needs network.monitor)")
    p.add_argument("--http", type=parse_http, default=DEFAULT_HTTP, metavar="HOST:PORT",
                   help="where the page is served (default 127.0.0.1:8642; port 0 = any free one)")
    p.set_defaults(func=cmd_watch)
