"""``ris-testbed``: the command that composes the daemons (simulate, demo, plot, bench, ...)."""

from __future__ import annotations

import argparse
import importlib
import sys

from ris_core.errors import ConfigError, RisTestbedError
from ris_core.log import configure_logging

# Each module exposes register(subparsers); its handler returns an exit code.
_COMMANDS = [
    "ris_testbed.simulate",
    "ris_testbed.chaos",
    "ris_testbed.plots",
    "ris_testbed.demo",
    "ris_testbed.status",
    "ris_testbed.configref",
    "ris_testbed.keygen",
    "ris_testbed.bench",
    "ris_testbed.fake_device",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ris-testbed",
        description="Closed-loop RIS testbed with single-bit UE feedback (simulate, demo, plot, bench, ...).",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in _COMMANDS:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # stdout carries results (paths, tables); logs go to stderr
    configure_logging(getattr(args, "log_format", None))
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"ris-testbed: error: {exc}", file=sys.stderr)
        return 2
    except RisTestbedError as exc:
        print(f"ris-testbed: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
