"""``ue-agent``: the UE core driving the scan through its positioner and power sensor drivers.

The daemon is its node (:class:`~ue_agent.node.UeNode`, sans-IO: the core, the controller, the
emulated devices, the hold ticks) on the one interpreter every daemon uses
(:mod:`ris_core.shell.interpreter`), with the hardware drivers and the run's recorder
(:class:`~ris_core.records.recorder.RunRecorder`) as its command handlers.

It moves the UE, measures, sends the trigger and one bit per trial to the controller, and records
``results.csv`` and ``trace.csv`` into ``--out``, written and fsynced in groups of positions within
100 ms (ris_core/records/groups.py: a position's trials before it, so the files always end at a complete
position). ``--out`` is a run directory (ris_core/records/rundir.py): locked before anything in
it is touched (a second agent exits 2), with a ``run.json`` manifest. Restarted with the same
``--out`` and the same run (same ``run_hash``), it resumes after the last recorded position, once
every record there is checked (ris_core/records/resume.py: a record that does not hold is one line naming
file and line, exit 2, nothing rewritten); another run there is refused in one line, and
``--fresh`` moves it aside. A file that cannot be written is one line naming it (exit 74). It exits
0 when the scan is done; Ctrl-C stops it with 130 and one line saying the same command resumes
(SIGTERM, SIGHUP: 0), run.json ``interrupted``; a peer that restarts mid-scan goes into run.json's
``events`` and the summary.

Requests to the controller and the emulator are retried as one transaction until
``network.peer_timeout_s`` (a warning naming the address while the peer is silent), then the agent
exits 1 with a message naming it. At start it greets the controller, which ends an adaptation a
crashed predecessor left running; when the emulator restarts (a larger boot id) the UE moves to its
position again before measuring.

While it scans it shows positions n/N, trials, adaptations, rate and ETA: a line at the bottom of
a terminal, else a ``progress`` log event every ``--progress-s`` (ris_core/shell/progress.py).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import signal
import sys
from pathlib import Path

from ris_core.config import THRESHOLD_DBM, Num, option_type, source_of
from ris_core.drivers import PathFollower, create_driver
from ris_core.errors import DeviceError, WrongExperiment
from ris_core.log import get_logger
from ris_core.model.mobility import Trajectory, is_continuous
from ris_core.model.scan import scan_positions
from ris_core.net.protocol import Role
from ris_core.node.commands import MoveUe, PathDone, PositionAt, ReadPower, StartPath, Telemetry
from ris_core.records.recorder import RunRecorder
from ris_core.records.rundir import experiment_digests
from ris_core.records.summary import format_summary
from ris_core.shell.daemon import Network, common_arguments, run_daemon, running_loop_name
from ris_core.shell.clocked import clocked_interpreter, clocked_link
from ris_core.shell.telemetry_link import recorded_positions, telemetry_link

from . import core as ue
from .mobile import MovingUeCore
from .node import Pacing, UeNode
from .shell import (
    TelemetryEvents, _path_follower_class, _progress, _refuse_timed_path, bind_ue, events_line, stop_table, which_ue,
)

log = get_logger("ue-agent")


class NothingRecorded(DeviceError):
    """The scan ended without recording it (run.json: ``failed``, exit 1)."""


def device_handlers(sensor, positioner) -> dict:
    """The hardware drivers' commands (an emulated device is the node's peer and gets none)."""
    loop_ = asyncio.get_running_loop()
    handlers: dict = {}
    if sensor is not None:
        async def read_power(cmd: ReadPower):
            before = loop_.time()
            readings = await sensor.read_dbm(cmd.n)
            return list(readings), math.nan, 0.5 * (before + loop_.time())

        handlers[ReadPower] = read_power
    if positioner is not None:
        handlers[MoveUe] = lambda cmd: positioner.move_to(cmd.position_m)
    if isinstance(positioner, PathFollower):
        async def start_path(cmd: StartPath):
            plan = await positioner.start_path(cmd.waypoints_m, cmd.speed_m_s)
            return plan, positioner.path_started_s

        handlers |= {StartPath: start_path, PositionAt: lambda cmd: positioner.position_at(cmd.t_s),
                     PathDone: lambda cmd: positioner.path_done()}
    return handlers


def build_node(cfg, net: Network, link, recorder: RunRecorder, threshold: float, positions, start: int, *,
               sensor, positioner, resume_states, telemetry: bool, trajectory=None):
    """The UE node for this config: its core, how it measures (``Pacing``) and which devices are emulated."""
    scan = cfg["scan"]
    on_table = is_continuous(cfg) and isinstance(positioner, PathFollower)
    kwargs = {}
    if is_continuous(cfg):
        if on_table:
            _refuse_timed_path(cfg)
        trajectory = trajectory or Trajectory.from_config(cfg)  # a UE of ues: has its own
        core = MovingUeCore.from_config(trajectory, threshold, scan, table_path=on_table)
        pacing = Pacing.TABLE if on_table else Pacing.SENSOR if sensor is None else Pacing.WALL
        kwargs["hold_period_s"] = scan["hold_period_s"]
        if on_table:
            kwargs["path"] = (positions, recorder.speed_m_s)
    else:
        core, pacing = ue.UeCore(positions, threshold, scan["repeats"], start_index=start), Pacing.STOP_AND_GO
    return UeNode(link, core, controller_address=net.peers["controller"], peer_timeout_s=net.peer_timeout_s,
                  rto_s=net.rto_s, run_id=recorder.run_id, num_states=len(cfg["scenario"]["ris"]["alphabet"]),
                  pacing=pacing, emulator_address=net.peers["emulator"], sensor_emulated=sensor is None,
                  positioner_emulated=positioner is None, resume_states=resume_states, telemetry=telemetry,
                  experiment=experiment_digests(cfg), **kwargs)


def _driver(cfg, kind: str, net: Network):
    """The configured hardware driver, or None for the emulator's (the node asks it itself)."""
    spec = cfg["drivers"][kind]
    if spec["type"] == "emulator":
        return None
    return create_driver(kind, spec, source=source_of(cfg),
                         context={"config": cfg, "emulator_address": net.peers["emulator"], "network": net})


def _speed(cfg) -> float:
    if not is_continuous(cfg):
        return 0.0
    scan = cfg["scan"]
    return round(Trajectory.from_config(cfg).mean_speed_m_s, 6) if scan.get("trajectory_file") else float(scan["speed_m_s"])


async def serve(args, cfg, stop: asyncio.Event) -> int:
    ue, net = which_ue(cfg, args, Network.from_config(cfg, "ue_agent", args.peer))
    own = None if ue is None else ue["threshold_dbm"]  # a UE of ues: may keep its own threshold
    threshold = args.threshold_dbm if args.threshold_dbm is not None else (
        own if own is not None else cfg["experiment"]["thresholds_dbm"][0])
    strategy = cfg["controller"]["algorithm"]
    out = Path(args.out)
    positions = scan_positions(cfg)
    continuous = is_continuous(cfg)
    if continuous and _path_follower_class(cfg):
        _refuse_timed_path(cfg)  # before the run directory is touched
    # The run directory's lock comes before anything in it is read or written: a second agent on
    # the same --out stops here (exit 2) and the first keeps its files.
    recorder = RunRecorder(out, note=args.note)
    shell = node = telemetry = sensor = positioner = None
    try:
        sock = await bind_ue(net, ue)
        try:
            checked = recorder.begin(cfg, positions, threshold, fresh=args.fresh, continuous=continuous,
                                     speed_m_s=_speed(cfg) if ue is None else ue["speed_m_s"],
                                     ue_id=None if ue is None else ue["id"])
        except BaseException:
            sock.close()
            raise
        start = checked.start
        if recorder.rundir.moved_to is not None:
            log.info("previous_run_moved", to=str(recorder.rundir.moved_to))
        if start:
            log.info("resuming", after_position=start - 1, out=str(out), dropped_trace_rows=recorder.dropped_trace_rows)
        link = net.endpoint_core(Role.UE, instance=0 if ue is None else ue["instance"])
        link = clocked_link(cfg, net, link)  # several UEs on the emulated clock: the shared virtual clock
        sock_owner = sock
        sensor = _driver(cfg, "power_sensor", net)
        positioner = _driver(cfg, "positioner", net)
        node = build_node(cfg, net, link, recorder, threshold, positions, start, sensor=sensor, positioner=positioner,
                          resume_states=checked.states, telemetry=net.monitor is not None,
                          trajectory=None if ue is None else ue["trajectory"])
        handlers = recorder.handlers() | device_handlers(sensor, positioner)
        shell = clocked_interpreter(cfg, net, node, sock_owner, handlers, name="ue-agent",
                                    index=0 if ue is None else 2 + ue["instance"])
        node.run_telemetry |= {"run_hash": recorder.run_hash, "out_dir": str(out), "algorithm": strategy}
        if ue is not None:  # several UEs: the live view labels this one's marker and trace with its id
            node.run_telemetry["ue_id"] = ue["id"]
        telemetry = telemetry_link(shell, net, "ue_agent", node.telemetry_state)
        if telemetry is not None:
            shell.handlers[Telemetry] = TelemetryEvents(telemetry)
            if start:  # a resumed run: the view shows the positions recorded before
                telemetry.add_all(recorded_positions(out / "results.csv", positions, strategy, threshold, start))
        host, port = shell.local_address
        log.info("started", bound=f"{host}:{port}", threshold_dbm=threshold, positions=len(positions),
                 start_index=start, out=str(out), boot_id=link.boot_id, event_loop=running_loop_name())
        if args.threshold_dbm is None and own is None:
            # Not an error (a unit file may rely on the config), but never silent: the first of
            # several thresholds is rarely the one meant, and at -75 dBm almost nothing adapts.
            print(f"ue-agent: P_TS = {threshold:g} dBm, the first of experiment.thresholds_dbm in {source_of(cfg)} "
                  "(--threshold-dbm not given)", file=sys.stderr, flush=True)
        print(f"ue-agent listening on {host}:{port}", file=sys.stderr, flush=True)
        shell.begin(node.start)  # on the shared clock, as in simulate (ris_core/shell/clocked.py)
        waiters = [asyncio.ensure_future(shell.wait(stop))]
        if recorder.failed is not None:  # a group that could not be written (the timer's): exit 74
            waiters.append(asyncio.ensure_future(recorder.failed.wait()))
        with _progress(node, args, start, len(positions)):
            try:
                await asyncio.wait(waiters, return_when=asyncio.FIRST_COMPLETED)
            finally:
                for waiter in waiters:
                    waiter.cancel()
        if recorder.records is not None and recorder.records.error is not None:
            raise recorder.records.error
        if shell.error is not None:
            raise shell.error
        if node.done:
            return _complete(cfg, net, node, recorder, shell.now() - node.started_at)
        return _interrupted(node, recorder, stop, out, continuous, len(positions))
    except BaseException as exc:
        recorder.abandon(failed=isinstance(exc, (NothingRecorded, WrongExperiment)))
        raise
    finally:
        if telemetry is not None:
            await telemetry.close()
        if shell is not None:
            await shell.close()
        try:
            if node is not None and node.pacing is Pacing.TABLE:
                await stop_table(positioner, node, recorder)
            recorder.close()
        finally:
            for driver in (sensor, positioner):
                if driver is not None:
                    with contextlib.suppress(Exception):
                        await driver.close()
            recorder.rundir.close()


def _complete(cfg, net: Network, node: UeNode, recorder: RunRecorder, scan_s: float) -> int:
    core = node.core
    if node.pacing is not Pacing.STOP_AND_GO and core.counters["samples"] < 2:
        # the path "ended" at its first measurement: the emulator's clock is not this
        # scan's (it runs a stop-and-go config, or another scan): nothing was recorded
        emulator = net.peers["emulator"]
        raise NothingRecorded(f"the scan ended at its first measurement (scan time {core.last_time_s:g} s of a "
                              f"{core.trajectory.duration_s:g} s path), so nothing was recorded: the channel-emulator "
                              f"at {emulator[0]}:{emulator[1]} does not run this continuous scan; start it with the "
                              "same config as the ue-agent")
    recorder.flush()
    groups = {} if recorder.records is None else {"record_groups": recorder.records.groups,
                                                  "record_fsyncs": recorder.records.fsyncs}
    log.info("scan_complete", positions=node.counters["positions"], trials=recorder.trials, scan_s=round(scan_s, 6),
             out=str(recorder.out), counters={k: v for k, v in node.link.counters.items() if v}, **groups)
    # after the run is marked complete: summary.json is derived from results.csv (all of it, a
    # resumed run's earlier positions included), so a disk that fails here (one line, exit 74)
    # leaves the records and the complete run intact
    duration_s = core.trajectory.duration_s if node.pacing is not Pacing.STOP_AND_GO else 0.0
    summary = recorder.complete(scan_s=scan_s, on_table=node.pacing is Pacing.TABLE, duration_s=duration_s)
    print(format_summary(summary), flush=True)
    if recorder.events:
        print(events_line(recorder.events), flush=True)
    return 0


def _interrupted(node: UeNode, recorder: RunRecorder, stop, out: Path, continuous: bool, total: int) -> int:
    sig = getattr(stop, "signal", None)
    name = sig.name if sig is not None else "stop"
    recorded = recorder.interrupted(name)
    log.info("interrupted", recorded=recorded - recorder.start, next_position=node.core.index, signal=name)
    # Ctrl-C is 130: the scan is not done, so `ue-agent ... && ris-testbed plot` must not go on.
    # SIGTERM and SIGHUP (a service manager's stop, a closed session) stop it cleanly with 0,
    # as they stop the other daemons: run.json says interrupted either way.
    again = "run the same command again to resume" if not continuous else "a continuous scan cannot resume: --fresh scans again"
    print(f"ue-agent: interrupted ({name}) after {recorded} of {total} positions; {out} keeps every "
          f"recorded one; {again}", file=sys.stderr, flush=True)
    return 130 if sig == signal.SIGINT else 0


_PROGRESS_S = Num(None, ge=0.05, le=86400)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ue-agent", description="UE agent: scan, measure, single-bit feedback.")
    common_arguments(p)
    p.add_argument("--threshold-dbm", type=option_type(THRESHOLD_DBM, "--threshold-dbm"), default=None,
                   help="P_TS (default: first of experiment.thresholds_dbm)")
    p.add_argument("--ue", default=None, metavar="ID", help="the UE of the config's ues: list this agent is "
                   "(several UEs on one RIS): its path, speed, threshold and address")
    p.add_argument("--out", default="out/ue-agent", help="run directory: run.json, results.csv and trace.csv")
    p.add_argument("--fresh", action="store_true",
                   help="start a new run; a run already in --out is moved aside to <out>.<start time>")
    p.add_argument("--note", default=None, metavar="TEXT", help="a note on this run, kept in run.json "
                   "(`ris-testbed runs` lists it)")
    p.add_argument("--progress-s", type=option_type(_PROGRESS_S, "--progress-s"), default=10.0, metavar="S",
                   help="seconds between progress log lines when stderr is not a terminal (default 10)")
    return p


def main(argv: list[str] | None = None) -> int:
    return run_daemon("ue-agent", build_parser(), serve, argv, network_name="ue_agent")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
