"""Pieces of the ue-agent's shell (ue_agent/daemon.py) beside its node: its progress display, the
live view's sample decimation, the checks of a table that follows a path itself, stopping that
table at the end, and the summary's line about peers that restarted mid-scan."""

from __future__ import annotations

import asyncio
import contextlib

from ris_core.config import source_of
from ris_core.drivers import PathFollower
from ris_core.errors import ConfigError, DeviceError
from ris_core.log import get_logger
from ris_core.net.telemetry import Decimator
from ris_core.node import loop
from ris_core.shell.progress import ProgressReporter, is_interactive

from .node import Pacing

__all__ = ["events_line", "stop_table", "TelemetryEvents", "which_ue", "bind_ue"]

log = get_logger("ue-agent")


def which_ue(cfg, args, net):
    """``--ue ID`` (several UEs, issue 30): ``(spec, net)``, the network bound to that UE's address
    (its instance is its index in ``ues:``); ``(None, net)`` for today's one UE. A ``--ue`` the
    config does not list, one on a config without ``ues:``, or a ``ues:`` list without ``--ue``:
    ConfigError (one line, exit 2), raised before the run directory is touched."""
    from dataclasses import replace

    from ris_core.model.ues import select_ue

    spec = select_ue(cfg, args.ue)
    if spec is None:
        return None, net
    return spec, replace(net, bind=tuple(spec["address"]))


async def bind_ue(net, ue):
    """The agent's socket. A UE of ``ues:`` binds its own address, so a second agent claiming a
    UE already served on this host is refused here: one line, exit 2, before anything is recorded
    (its run directory is locked but never claimed). Refused rather than taken as that UE's
    restart: the first is alive, and a second boot of one instance would abort the first's
    adaptations at the controller and split one UE's rows over two directories."""
    import errno

    from ris_core.shell.sockets import bind_socket

    try:
        return await bind_socket(*net.bind)
    except OSError as exc:
        if ue is None or exc.errno != errno.EADDRINUSE:
            raise
        host, port = net.bind
        raise ConfigError(f"--ue {ue['id']}: {host}:{port} (ues[{ue['instance']}]) is in use: another ue-agent "
                          f"already serves UE {ue['id']} (two agents cannot be one UE)") from None


@contextlib.contextmanager
def _progress(node, args, start: int, total: int):
    """Positions n/N, trials, adaptations, rate and ETA while the scan runs: a line on a terminal,
    a ``progress`` event every ``--progress-s`` otherwise. Read from the counters the node and
    its core keep anyway, on a timer (4 per second at most), so the loop itself does nothing more."""
    interactive = is_interactive(args.log_format)
    moving = node.pacing is not Pacing.STOP_AND_GO
    if moving:  # a continuous scan: hold ticks of the path done, by scan time
        total = node.hold_ticks()
    reporter = ProgressReporter("ue-agent", total, start=start, unit="tick" if moving else "position",
                                interactive=interactive, log=log, interval_s=args.progress_s)

    def feed() -> None:
        done = node.ticks_done() if moving else start + node.counters["positions"]
        reporter.update(done, node.core.counters["trials"], node.core.counters["triggers"])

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


class TelemetryEvents:
    """The node's :class:`~ris_core.node.commands.Telemetry` events into the live view's link; a
    continuous scan's samples at most ``SAMPLES_PER_BATCH`` per batch (``Decimator``: the UE's
    latest position rides on every batch's state anyway)."""

    def __init__(self, link) -> None:
        self.link = link
        self._samples = Decimator()

    def __call__(self, cmd) -> None:
        if cmd.event[0] == "sample" and not self._samples.keep(self.link.batcher.seq):
            return
        self.link.add(cmd.event)


async def stop_table(positioner, node, recorder, *, budget_s: float = 2.0) -> None:
    """The scan is over, well or not: stop the table first (after an error or Ctrl-C it must not
    drive on), then record the rows measured so far where its reports put them. Rows not placed
    within ``budget_s`` are dropped and counted: a row is never written at a made-up place."""
    try:
        await positioner.stop_path()
    finally:
        if node.unplaced:
            with contextlib.suppress(Exception):
                await _place_left(positioner, node, recorder, budget_s)


async def _place_left(positioner, node, recorder, budget_s: float) -> None:
    rows = node.unplaced
    loop_ = asyncio.get_running_loop()
    deadline = loop_.time() + budget_s
    try:
        while rows:
            row = rows[0]
            if type(row) is not loop.RecordSample:
                recorder.kept(rows.popleft())
                continue
            try:
                async with asyncio.timeout(max(deadline - loop_.time(), 0.001)):
                    where = await positioner.position_at(node.started_at + row.t_s)
            except (DeviceError, asyncio.TimeoutError):
                dropped = sum(type(r) is loop.RecordSample for r in rows)
                node.counters["rows_without_position"] += dropped
                log.warning("timeline_rows_dropped", rows=dropped, reason="no status report of the table for their time")
                for r in rows:
                    if type(r) is not loop.RecordSample:
                        recorder.kept(r)
                rows.clear()
                break
            rows.popleft()
            recorder.sample(loop.RecordSample(row.t_s, tuple(where), row.phase, row.trial, row.measured_dbm,
                                              row.truth_dbm))
    finally:
        recorder.flush_timeline()
