"""Pieces of the ue-agent's shell (ue_agent/daemon.py) that need no Agent internals: its progress
display, the timeline's arrays for the summary, the checks of a table that follows a path itself,
and the summary's line about peers that restarted mid-scan."""

from __future__ import annotations

import asyncio
import contextlib

import numpy as np

from ris_core.config import source_of
from ris_core.errors import ConfigError
from ris_core.drivers import PathFollower
from ris_core.log import get_logger
from ris_core.shell.progress import ProgressReporter, is_interactive

from .mobile import MovingUeCore

__all__ = ["timeline_arrays", "events_line"]

log = get_logger("ue-agent")


def timeline_arrays(rows, end_s: float) -> dict:
    """timeline.csv rows (``csv.DictReader``) as the arrays ``ris_core.records.summary.mobile_entry`` takes."""
    rows = list(rows)

    def col(name):
        return np.array([float(r[name]) if r[name] != "" else np.nan for r in rows], dtype=float)

    return {"t_s": col("t_s"), "power_dbm": col("power_dbm"), "measured_dbm": col("measured_dbm"),
            "trial": col("trial"), "phase": np.array([r["phase"] for r in rows]), "end_s": end_s}


@contextlib.contextmanager
def _progress(agent, args, start: int, total: int):
    """Positions n/N, trials, adaptations, rate and ETA while the scan runs: a line on a terminal,
    a ``progress`` event every ``--progress-s`` otherwise. Read from the counters the agent and
    its core keep anyway, on a timer (4 per second at most), so the loop itself does nothing more."""
    interactive = is_interactive(args.log_format)
    moving = isinstance(agent.core, MovingUeCore)
    if moving:  # a continuous scan: hold ticks of the path done, by scan time
        total = int(agent.core.trajectory.duration_s / agent.core.hold_period_s) + 1
    reporter = ProgressReporter("ue-agent", total, start=start, unit="tick" if moving else "position",
                                interactive=interactive, log=log, interval_s=args.progress_s)

    def feed() -> None:
        done = (min(total, int(agent.core.last_time_s / agent.core.hold_period_s)) if moving
                else start + agent.counters["positions"])
        reporter.update(done, agent.core.counters["trials"], agent.core.counters["triggers"])

    async def tick() -> None:
        while True:
            await asyncio.sleep(0.25 if interactive else args.progress_s)
            feed()

    feed()
    timer = asyncio.ensure_future(tick())
    try:
        yield
    finally:
        timer.cancel()
        with contextlib.suppress(Exception):  # the display must not hide how the scan ended
            feed()
            reporter.close()


def _takes(fn, name: str) -> bool:
    import inspect

    try:
        return name in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


def _path_follower_class(cfg) -> bool:
    """Whether the configured positioner's class follows paths itself (a GRBL table)."""
    from ris_core.drivers import resolve_driver

    try:
        ctor, _ = resolve_driver("positioner", cfg["drivers"]["positioner"]["type"])
    except Exception:  # an unknown or broken driver is reported where it is created
        return False
    try:
        return isinstance(ctor, type) and issubclass(ctor, PathFollower)
    except TypeError:
        return False


def _refuse_timed_path(cfg) -> None:
    if cfg["scan"].get("trajectory_file"):
        raise ConfigError(f"{source_of(cfg)}: scan.trajectory_file: a {cfg['drivers']['positioner']['type']} "
                          "table follows its path at one speed (scan.speed_m_s), not a file's times; "
                          "remove scan.trajectory_file or use a positioner without paths")


def events_line(events: list[dict]) -> str:
    """One line for the summary: which peers restarted during the scan, and where."""
    parts = [f"{e['peer']} at position {e['position_index']}" for e in events if e.get("event") == "peer_restarted"]
    return (f"ue-agent: {len(parts)} peer restart{'s' if len(parts) != 1 else ''} during the scan ("
            f"{', '.join(parts)}): rows after one may differ from an undisturbed run; run.json lists them (events)")
