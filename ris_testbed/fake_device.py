"""``ris-testbed fake-device {opensourceris,openris,scpi,grbl,lab}``: run fake instruments in the
foreground until SIGINT/SIGTERM, printing where each listens (a pty path or host:port).

``lab`` runs a RIS board, a GRBL table and a SCPI power meter that share state through the
config's signal model, and prints a ``drivers:`` section that points the real drivers at them.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
from typing import Any

import yaml

from ris_core.shell.daemon import stop_on_signals
from ris_core.errors import ConfigError
from ris_testbed.fakes import MODES, FakeGrbl, FakeLab, FakeOpenRis, FakeOpenSourceRis, FakeScpiInstrument

__all__ = ["register", "run", "DEVICES"]

DEVICES = ("opensourceris", "openris", "scpi", "grbl", "lab")
_DEFAULT_PORTS = {"scpi": 5025, "openris": 13591, "lab": 5025}


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``fake-device``; its handler is stored as ``func`` (``run(args) -> int``)."""
    p = subparsers.add_parser(
        "fake-device",
        help="run fake instruments (RIS boards, GRBL table, SCPI meter) for the real drivers",
        description=(
            "Run a fake instrument that speaks the real device's protocol, in the foreground until "
            "SIGINT/SIGTERM. Serial fakes sit on a pseudo-terminal (the printed path is a stable "
            "link to it); network fakes listen on --host. 'lab' runs a RIS board, a GRBL table and a "
            "SCPI meter whose readings follow the config's signal model, and prints a drivers: "
            "section for them."
        ),
    )
    p.add_argument("device", choices=DEVICES, help="which fake to run")
    p.add_argument("--config", metavar="FILE", help="testbed config (lab: scenario, layout, drivers)")
    p.add_argument("--port", type=int, default=None, metavar="N",
                   help="TCP port: scpi 5025, openris 13591 by default, 0 = any free port; lab: the "
                        "SCPI port, an OpenRIS server takes N+1")
    p.add_argument("--host", default="127.0.0.1", help="address network fakes listen on (default 127.0.0.1)")
    p.add_argument("--link", metavar="PATH",
                   help="serial fakes: where to put the link to the pty (default: a temporary "
                        "directory); lab: a directory for both links")
    p.add_argument("--mode", choices=MODES, default="normal", help="misbehave from the start")
    p.add_argument("--power-dbm", type=float, default=-60.0, help="scpi: the constant reading (default -60)")
    p.add_argument("--noise-db", type=float, default=0.0, help="lab: Gaussian noise on each reading, in dB")
    p.add_argument("--accel-mm-s2", type=float, default=None, metavar="A",
                   help="grbl, lab: the table's acceleration per axis in mm/s^2 (default: speed changes at once)")
    p.add_argument("--max-rate-mm-min", type=float, default=None, metavar="F",
                   help="grbl, lab: the table's maximum feed per axis in mm/min (default 120000)")
    p.add_argument("--duration-s", type=float, default=None, metavar="S",
                   help="stop after S seconds instead of waiting for a signal")
    p.set_defaults(func=run)
    return p


def _port(args: argparse.Namespace) -> int:
    port = _DEFAULT_PORTS.get(args.device, 0) if args.port is None else args.port
    if not 0 <= port <= 65535:
        raise ConfigError(f"--port: must be 0..65535, got {port}")
    return port


def _table_options(args: argparse.Namespace) -> dict:
    """The fake table's limits (GRBL's $110-$112 and $120-$122, which the driver reads with $$)."""
    out = {}
    for name in ("accel_mm_s2", "max_rate_mm_min"):
        value = getattr(args, name, None)
        if value is None:
            continue
        if not (value > 0 and value < float("inf")):
            raise ConfigError(f"--{name.replace('_', '-')}: must be a positive number, got {value:g}")
        out[name] = float(value)
    return out


def _build(args: argparse.Namespace) -> tuple[list, FakeLab | None, dict | None]:
    if args.device == "opensourceris":
        return [FakeOpenSourceRis(args.link)], None, None
    table = _table_options(args)
    if args.device == "grbl":
        return [FakeGrbl(args.link, **table)], None, None
    if args.device == "openris":
        return [FakeOpenRis(args.host, _port(args))], None, None
    if args.device == "scpi":
        value = args.power_dbm
        return [FakeScpiInstrument(args.host, _port(args), power_dbm=lambda: value)], None, None
    from ris_core.config import load_config

    cfg = load_config(args.config)
    port = _port(args)
    try:
        lab = FakeLab.from_config(
            cfg, host=args.host, scpi_port=port, openris_port=(port + 1 if port else 0),
            link_dir=args.link, noise_db=args.noise_db, table_options=table,
        )
    except ValueError as exc:
        raise ConfigError(f"{cfg.get('_source', '<config>')}: {exc}") from None
    return lab.devices, lab, cfg


async def _serve(args: argparse.Namespace) -> None:
    devices, lab, cfg = _build(args)
    started = []
    with stop_on_signals(asyncio.Event()) as stop:
        try:
            if lab is not None:
                await lab.start()
                started = [lab]
            else:
                for d in devices:
                    await d.start()
                    started.append(d)
            for d in devices:
                d.mode = args.mode
                print(f"{d.kind}: {d.describe()}")
            if lab is not None:
                print("# drivers section for these fakes:")
                print(yaml.safe_dump({"drivers": lab.drivers_config(cfg.get("drivers"))}, sort_keys=False), end="")
            print("ready", flush=True)
            try:
                await asyncio.wait_for(stop.wait(), timeout=args.duration_s)
            except (TimeoutError, asyncio.TimeoutError):
                pass
        finally:
            for d in reversed(started):
                await d.stop()


def run(args: argparse.Namespace) -> int:
    """Handler of ``ris-testbed fake-device``: 0 on a clean stop, 2 on a bad option or config,
    1 if a port cannot be bound or a pty cannot be made."""
    try:
        asyncio.run(_serve(args))
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"error: fake-device {args.device}: {exc}", file=sys.stderr)
        return 1
    print("stopped", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point (``python -m ris_testbed.fake_device``) for when the CLI is absent."""
    parser = argparse.ArgumentParser(prog="ris-testbed")
    sub = parser.add_subparsers(dest="command", required=True)
    register(sub)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
