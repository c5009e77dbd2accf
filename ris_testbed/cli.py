"""``ris-testbed``: the command that composes the daemons (simulate, demo, plot, bench, ...)."""

from __future__ import annotations

import argparse
import importlib
import math
import sys

from ris_core.shell.daemon import OneLineArgumentParser
from ris_core.errors import ConfigError, RisTestbedError
from ris_core.log import configure_logging
from ris_core.records.results import EX_IOERR, is_io_error

# Each module exposes register(subparsers), which adds the command named here; its handler
# returns an exit code. The table is in the order `--help` lists the commands.
_COMMANDS = {
    "simulate": "ris_testbed.simulate",
    "chaos": "ris_testbed.chaos",
    "plot": "ris_testbed.plot_command",
    "compare": "ris_testbed.compare",
    "runs": "ris_testbed.runs",
    "demo": "ris_testbed.demo",
    "status": "ris_testbed.status",
    "watch": "ris_testbed.watch.command",
    "config": "ris_testbed.configref",
    "keygen": "ris_testbed.keygen",
    "bench": "ris_testbed.bench",
    "campaign": "ris_testbed.campaign",
    "fake-device": "ris_testbed.fake_device",
}


def _command_named(argv: list[str]) -> str | None:
    """The command ``argv`` runs, when it names one before any option but ``--log-level``."""
    i = 0
    while i < len(argv):
        arg = argv[i]
        if arg == "--log-level":
            i += 2
        elif arg.startswith("--log-level="):
            i += 1
        else:
            return arg if arg in _COMMANDS else None
    return None


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser of every command, or of ``command`` alone: a run imports only its own command's
    module (the others' imports are a quarter of a second of CPU in each run), while ``--help``,
    a missing or an unknown command still see them all."""
    parser = OneLineArgumentParser(
        prog="ris-testbed",
        description="Closed-loop RIS testbed with single-bit UE feedback (simulate, demo, plot, bench, ...).",
    )
    parser.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"),
                        help="log lines on stderr from this level up (debug adds routine ones: each figure written)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                parser_class=OneLineArgumentParser)
    for name, module in _COMMANDS.items():
        if command is None or name == command:
            importlib.import_module(module).register(sub)
    return parser


def _non_finite_option(args: argparse.Namespace) -> str | None:
    """The first float option that is NaN or infinite (``1e400`` parses as inf): every command's
    numbers must be finite, as in a config file."""
    for name, value in vars(args).items():
        values = value if isinstance(value, (list, tuple)) else [value]
        for v in values:
            if isinstance(v, float) and not math.isfinite(v):
                return f"--{name.replace('_', '-')}: must be finite, got {v}"
    return None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(_command_named(argv))
    args = parser.parse_args(argv)
    bad = _non_finite_option(args)
    if bad:
        print(f"ris-testbed {args.command}: error: {bad}", file=sys.stderr)
        return 2
    # stdout carries results (paths, tables); logs go to stderr
    configure_logging(getattr(args, "log_format", None), args.log_level)
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"ris-testbed: error: {exc}", file=sys.stderr)
        return 2
    except RisTestbedError as exc:
        status = int(getattr(exc, "exit_status", 1))
        # an interrupt the user asked for is not an error; still one line saying where it stopped
        print(f"ris-testbed {args.command}: {exc}" if status == 130 else f"ris-testbed: error: {exc}",
              file=sys.stderr)
        if is_io_error(exc):
            return EX_IOERR
        return status
    except OSError as exc:
        if not is_io_error(exc):
            raise
        # a full or failing disk under a summary or a figure: one line naming the file
        where = f"cannot write {exc.filename}: {exc.strerror}" if exc.filename else str(exc)
        print(f"ris-testbed: error: {where}", file=sys.stderr)
        return EX_IOERR
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
