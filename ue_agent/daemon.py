"""``ue-agent``: the UE core driving the scan through its positioner and power sensor drivers.

It moves the UE, measures, sends the trigger and one bit per trial to the controller, and records
``results.csv`` and ``trace.csv`` into ``--out``, both flushed and fsynced as each position
completes (a position's trials are written together with the position, so the files always end at
a complete position). Restarted with the same ``--out``, it resumes after the last recorded
position (dropping trials trace.csv holds for a position results.csv does not); ``--fresh`` starts
over. It exits 0 when the scan is done.

Requests to the controller and the emulator are retried as one transaction until
``network.peer_timeout_s`` (a warning naming the address while the peer is silent), then the agent
exits 1 with a message naming it. At start it greets the controller, which ends an adaptation a
crashed predecessor left running; when the emulator restarts (a larger boot id) the UE moves to its
position again before measuring.
"""

from __future__ import annotations

import argparse
import asyncio
import csv
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from ris_core.config import dump_config, source_of
from ris_core.daemon import Network, common_arguments, run_daemon, running_loop_name
from ris_core.drivers import create_driver
from ris_core.errors import DeviceError
from ris_core.log import get_logger
from ris_core.protocol import Feedback, Finished, Nack, Role, StatusReply, StatusRequest, TrialReady, Trigger
from ris_core.results import RESULT_COLUMNS, TRACE_COLUMNS, CsvAppender, ScanLines, write_atomic
from ris_core.scan import scan_positions
from ris_core.udp import PeerTimeout, UdpEndpoint

from . import core as ue

log = get_logger("ue-agent")


def recorded_positions(path: Path, strategy: str, threshold: float) -> int:
    """How many positions of this run ``results.csv`` already holds (whole rows only)."""
    if not path.exists():
        return 0
    with path.open(newline="") as f:
        text = f.read()
    if not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]  # a torn last line is not a recorded position
    rows = list(csv.DictReader(text.splitlines()))
    return sum(1 for r in rows if r.get("strategy") == strategy and r.get("threshold_dbm")
               and math.isclose(float(r["threshold_dbm"]), threshold))


def prune_trace(path: Path, strategy: str, threshold: float, start: int) -> int:
    """Drop this run's trial rows of positions >= ``start`` from ``trace.csv``; returns how many.

    trace.csv is written just before results.csv for each position, so a crash between the two
    leaves the trials of a position that results.csv does not hold; the resumed run measures that
    position again and would record its trials twice. Rewritten atomically, only when needed."""
    if not path.exists():
        return 0
    text = path.read_text()
    if not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]  # a torn last line
    lines = text.splitlines(keepends=True)
    if not lines:
        return 0
    header = next(csv.reader([lines[0]]))
    try:
        i_strategy, i_threshold, i_position = (header.index(c) for c in ("strategy", "threshold_dbm", "position_index"))
    except ValueError:
        return 0  # not our file; CsvAppender refuses to append to it

    def ours_after(line: str) -> bool:
        row = next(csv.reader([line]))
        return (len(row) == len(header) and row[i_strategy] == strategy and bool(row[i_threshold])
                and math.isclose(float(row[i_threshold]), threshold) and int(row[i_position]) >= start)

    kept = [lines[0]] + [ln for ln in lines[1:] if not ours_after(ln)]
    dropped = len(lines) - len(kept)
    if dropped or len(text) != path.stat().st_size:
        write_atomic(path, "".join(kept))
    return dropped


class Agent:
    def __init__(self, cfg, net: Network, ep: UdpEndpoint, sensor, positioner, core: ue.UeCore, out: Path,
                 strategy: str, append: bool) -> None:
        self.cfg, self.net, self.ep = cfg, net, ep
        self.sensor, self.positioner = sensor, positioner
        self.core = core
        self.strategy = strategy
        self.threshold = core.threshold_dbm
        self.results = CsvAppender(out / "results.csv", RESULT_COLUMNS, append=append)
        self.trace = CsvAppender(out / "trace.csv", TRACE_COLUMNS, append=append)
        self._lines = ScanLines(strategy, self.threshold, core.positions_m)  # the simulator's format
        self._trials: list[ue.RecordTrial] = []  # this position's, written with it
        self._sensor_measure = getattr(sensor, "measure", None)
        self.counters = {"positions": 0, "controller_nacks": 0, "controller_silent": 0, "re_moves": 0}
        self.done = asyncio.Event()
        self._device_restarted = False
        self._last_move: ue.MoveTo | None = None
        self._silent: dict[type, object] = {}  # the controller-silent warning, per request type
        self._first_move_s: float | None = None  # monotonic; the scan's duration is logged at its end
        self.scan_s = 0.0

    async def _ask_controller(self, message):
        """A request to the controller, retried with a warning while it is silent.

        One transaction until ``network.peer_timeout_s``: a retransmitted Feedback the controller
        has already acted on is answered from its reply cache, so a bit is credited exactly once
        (a fresh request would be refused as stale and end the adaptation early)."""
        addr = self.net.peers["controller"]
        silent = self._silent.get(type(message))
        if silent is None:
            request_name = type(message).__name__

            def silent(waited_s: float) -> None:
                self.counters["controller_silent"] += 1
                log.warning("peer_silent", peer=f"{addr[0]}:{addr[1]}", request=request_name,
                            waited_s=round(waited_s, 1))

            self._silent[type(message)] = silent
        try:
            # The reply waits for the RIS to switch, so allow the full backoff ladder.
            reply = await self.ep.request_persistent(
                addr, message, timeout_s=self.net.peer_timeout_s, rto_s=self.net.rto_s,
                max_tries=self.net.max_tries, peer_role=Role.CONTROLLER, on_silent=silent)
        except PeerTimeout:
            raise DeviceError(f"ris-controller at {addr[0]}:{addr[1]} did not answer for "
                              f"{self.net.peer_timeout_s:g} s") from None
        return reply.message

    async def greet_controller(self) -> None:
        """Tell the controller this UE (re)started before measuring anything.

        The controller ends an adaptation a crashed predecessor left running and answers this
        status request once the kept configuration shows, so the first measurement is of it.
        Best effort: a controller that is down now starts idle anyway."""
        addr = self.net.peers["controller"]
        try:
            await self.ep.request(addr, StatusRequest(), rto_s=self.net.rto_s, max_tries=self.net.max_tries,
                                  timeout_s=self.net.peer_timeout_s, peer_role=Role.CONTROLLER)
        except PeerTimeout:
            log.warning("peer_silent", peer=f"{addr[0]}:{addr[1]}", request="StatusRequest", at="start")

    def on_peer_restart(self, role: Role, boot_id: int) -> None:
        if role == Role.EMULATOR:
            # The positioner may have lost the position (an emulator that restarted has none).
            self._device_restarted = True

    def _controller_reply(self, reply) -> list:
        if isinstance(reply, TrialReady):
            return self.core.handle(ue.TrialReady(reply.adaptation_id, reply.trial, reply.label))
        if isinstance(reply, Finished):
            return self.core.handle(ue.Finished(reply.adaptation_id, reply.trials, int(reply.reason)))
        # A refusal (stale, device error): the adaptation is over for us; measure what the RIS shows.
        self.counters["controller_nacks"] += 1
        log.warning("controller_refused", reply=repr(reply))
        return self.core.handle(ue.Finished(self.core.adaptation_id, self.core.trials, 3))

    async def run(self) -> None:
        await self.greet_controller()
        core = self.core
        todo = list(core.start())
        while todo:
            act = todo.pop(0)
            kind = type(act)
            # most frequent first: two measurements, a bit and a trace row per trial
            if kind is ue.Measure:
                readings, truth = await self._measure(act)
                todo.extend(core.handle(ue.Readings(act.position_index, act.measurement_index,
                                                    tuple(readings), truth)))
            elif kind is ue.SendFeedback:
                reply = await self._ask_controller(Feedback(act.adaptation_id, act.trial, act.worse, act.above_threshold))
                todo.extend(self._controller_reply(reply))
            elif kind is ue.RecordTrial:
                # formatted with the position's other trials when it is recorded, not between
                # a Readings and the Feedback it decides (where every microsecond is the trial's)
                self._trials.append(act)
            elif kind is ue.MoveTo:
                await self._move(act)
                todo.extend(core.handle(ue.Arrived(act.position_index)))
            elif kind is ue.SendTrigger:
                todo.extend(self._controller_reply(await self._ask_controller(Trigger(act.adaptation_id))))
            elif kind is ue.RecordPosition:
                # trace first: a position in results.csv always has its trials on disk
                self.trace.append_text("".join(map(self._lines.trial_line, self._trials)))
                self._trials = []
                self.results.append_text(self._lines.position_line(act))
                self.counters["positions"] += 1
            elif kind is ue.ScanComplete:
                if self._first_move_s is not None:
                    self.scan_s = time.monotonic() - self._first_move_s
                self.done.set()
                return

    async def _move(self, act: ue.MoveTo) -> None:
        self._last_move = act
        self._device_restarted = False
        if self._first_move_s is None:
            self._first_move_s = time.monotonic()
        if _takes(self.positioner.move_to, "position_index"):
            await self.positioner.move_to(act.position_m, position_index=act.position_index)
        else:
            await self.positioner.move_to(act.position_m)

    async def _measure(self, act: ue.Measure) -> tuple[Sequence[float], float]:
        measure = self._sensor_measure
        if measure is not None and not self._device_restarted:
            # the usual case straight to the driver (a coroutine frame less per measurement)
            try:
                return await measure(act.n, act.position_index, act.measurement_index)
            except DeviceError:
                if not self._device_restarted:
                    raise
        for _ in range(3):
            if self._device_restarted and self._last_move is not None:
                # Put the UE back where it is supposed to be before measuring there again.
                self.counters["re_moves"] += 1
                log.warning("device_restarted_moving_again", position_index=self._last_move.position_index)
                await self._move(self._last_move)
            try:
                return await self._measure_once(act)
            except DeviceError:
                if not self._device_restarted:
                    raise
        return await self._measure_once(act)

    async def _measure_once(self, act: ue.Measure) -> tuple[Sequence[float], float]:
        measure = self._sensor_measure
        if measure is not None:
            return await measure(act.n, act.position_index, act.measurement_index)
        readings = await self.sensor.read_dbm(act.n)
        if len(readings) != act.n:
            raise DeviceError(f"power sensor returned {len(readings)} readings, asked for {act.n}")
        return list(readings), math.nan

    def close(self) -> None:
        self.results.close()
        self.trace.close()

    def status(self) -> dict:
        return {"daemon": "ue-agent", "state": self.core.step.value, "position_index": self.core.index,
                "positions_total": len(self.core.positions_m), "trial": self.core.trials,
                "threshold_dbm": self.threshold, **self.counters, **self.core.counters}


def _takes(fn, name: str) -> bool:
    import inspect

    try:
        return name in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


async def serve(args, cfg, stop: asyncio.Event) -> int:
    net = Network.from_config(cfg, "ue_agent", args.peer)
    threshold = args.threshold_dbm if args.threshold_dbm is not None else cfg["experiment"]["thresholds_dbm"][0]
    strategy = cfg["controller"]["algorithm"]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    positions = scan_positions(cfg)
    start = 0 if args.fresh else recorded_positions(out / "results.csv", strategy, threshold)
    if start:
        dropped = prune_trace(out / "trace.csv", strategy, threshold, start)
        log.info("resuming", after_position=start - 1, out=str(out), dropped_trace_rows=dropped)
    core = ue.UeCore(positions, threshold, cfg["scan"]["repeats"], start_index=start)
    ep = await UdpEndpoint.create(*net.bind, Role.UE, key=net.key, require_auth=net.require_auth)
    agent = None
    try:
        context = {"config": cfg, "endpoint": ep, "emulator_address": net.peers["emulator"], "network": net}
        sensor = create_driver("power_sensor", cfg["drivers"]["power_sensor"], source=source_of(cfg), context=context)
        positioner = create_driver("positioner", cfg["drivers"]["positioner"], source=source_of(cfg), context=context)
        if not start:
            write_atomic(out / "config.yaml", dump_config(cfg))
        agent = Agent(cfg, net, ep, sensor, positioner, core, out, strategy, append=bool(start))
        ep.on_peer_restart = agent.on_peer_restart

        async def handler(dg, addr):
            if isinstance(dg.message, StatusRequest):
                return StatusReply(agent.status() | {"counters": dict(ep.counters)})
            return Nack(6, f"{type(dg.message).__name__} is not served here")

        ep.serve(handler, net.reply_address)
        host, port = ep.local_address
        log.info("started", bound=f"{host}:{port}", threshold_dbm=threshold, positions=len(positions),
                 start_index=start, out=str(out), boot_id=ep.boot_id, event_loop=running_loop_name())
        print(f"ue-agent listening on {host}:{port}", file=sys.stderr, flush=True)
        runner = asyncio.ensure_future(agent.run())
        stopper = asyncio.ensure_future(stop.wait())
        done, _ = await asyncio.wait({runner, stopper}, return_when=asyncio.FIRST_COMPLETED)
        if runner in done:
            runner.result()
            # trials and scan_s (first Move to ScanComplete): what `ris-testbed bench` reads
            log.info("scan_complete", positions=agent.counters["positions"], out=str(out),
                     trials=core.counters["trials"], scan_s=round(agent.scan_s, 6),
                     counters={k: v for k, v in ep.counters.items() if v})
            return 0
        runner.cancel()
        await asyncio.gather(runner, return_exceptions=True)
        log.info("interrupted", recorded=agent.counters["positions"], next_position=core.index)
        return 0
    finally:
        if agent is not None:
            agent.close()
            await sensor.close()
            await positioner.close()
        await ep.close()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ue-agent", description="UE agent: scan, measure, single-bit feedback.")
    common_arguments(p)
    p.add_argument("--threshold-dbm", type=float, default=None, help="P_TS (default: first of experiment.thresholds_dbm)")
    p.add_argument("--out", default="out/ue-agent", help="directory for results.csv and trace.csv")
    p.add_argument("--fresh", action="store_true", help="start over instead of resuming a recorded scan")
    return p


def main(argv: list[str] | None = None) -> int:
    return run_daemon("ue-agent", build_parser(), serve, argv, network_name="ue_agent")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
