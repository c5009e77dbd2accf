"""``ris-testbed plot DIR``: every figure a run directory's records support.

A stop-and-go run (``results.csv``, ``trace.csv``: simulate, demo, ue-agent) gets the maps, cuts,
histograms and convergence figures of ris_testbed/plots.py; a continuous run (``timeline.csv``:
simulate or a ue-agent with ``scan.mode: continuous``) the outage and power-versus-time figures of
ris_testbed/plots_mobility.py. ``--format pdf|svg`` writes vector figures for a paper.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ris_core.extras import require_extra

from .figure_format import add_format_argument, figure_format

__all__ = ["register"]

_RECORDS = ("results.csv", "trace.csv", "timeline.csv")


def _cmd_plot(args: argparse.Namespace) -> int:
    require_extra(extra="plots", feature="plot")
    from .plots import plot_results

    out_dir = Path(args.dir)
    if not out_dir.is_dir():
        print(f"ris-testbed plot: {out_dir} is not a directory")
        return 2
    if not any((out_dir / name).is_file() for name in _RECORDS):
        print(f"ris-testbed plot: no {', '.join(_RECORDS[:-1])} or {_RECORDS[-1]} in {out_dir}")
        return 2
    with figure_format(args.figure_format):
        paths = plot_results(out_dir, row_x_m=args.row_x_m, position_index=args.position)
    for p in paths:
        print(p)
    if not paths:
        print("ris-testbed plot: no figure could be drawn from the data "
              "(`ris-testbed --log-level debug plot ...` says why each was skipped)")
        return 1
    return 0


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``plot DIR [--row-x-m X] [--position N] [--format F]``; the handler returns an exit code."""
    p = subparsers.add_parser(
        "plot",
        help="draw the figures of a run directory into DIR/figures/",
        description="Read DIR's records (results.csv and trace.csv, or a continuous scan's timeline.csv) "
                    "and write the figures into DIR/figures/.",
    )
    p.add_argument("dir", type=Path, metavar="DIR", help="output directory of simulate, demo or a ue-agent run")
    p.add_argument("--row-x-m", type=float, default=0.92, metavar="X",
                   help="x of the row cut in Fig. 8, in metres; nearest grid x is used (default 0.92)")
    p.add_argument("--position", type=int, default=None, metavar="N",
                   help="position index whose kept configuration kept_configuration.png shows "
                        "(default: the last position where it changed)")
    add_format_argument(p)
    p.set_defaults(func=_cmd_plot)
    return p
