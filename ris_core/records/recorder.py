"""One ue-agent run directory's files, owned by one :class:`RunRecorder`.

The files and their order:

- ``run.json`` (:class:`~ris_core.records.rundir.RunDir`): locked before anything in the directory
  is read or written (a second agent exits 2), written only once the records a resume builds on
  are checked (:mod:`ris_core.records.resume`: a record that does not hold is one line, exit 2,
  nothing rewritten); ``events`` gets every peer that restarted mid-scan; ``finish`` its status.
- ``config.yaml``: a new run's config (a resume keeps the one it began with).
- a stop-and-go scan: ``trace.csv`` (the trials), ``kept.json``, ``results.csv`` (the positions),
  ``kept.csv`` (a row where the kept configuration changed), written and fsynced in groups of
  positions in that order (:mod:`ris_core.records.groups`), so the files always end at a complete
  position;
- a continuous scan: ``timeline.csv`` (a row per measurement, in batches of 1000) and ``kept.csv``
  (a row by scan time where the kept configuration changed, after the timeline rows it follows);
- ``summary.json`` last, derived from the records (all of them, a resumed run's earlier positions
  included), after run.json says ``complete``: a disk that fails there leaves the run intact.

Rows are keyed by the run (run.json's ``run_hash``) and the position index; the strategy and
threshold are the run's, written by :class:`~ris_core.records.results.ScanLines` into each row.
The UE node emits the record commands (:mod:`ris_core.node.commands`); :meth:`RunRecorder.handlers`
are their handlers.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import numpy as np

from ris_core.config import dump_config, source_of
from ris_core.model.mobility import TIMELINE_COLUMNS, TimelineLines
from ris_core.net.telemetry import encode_states
from ris_core.node import loop
from ris_core.node.commands import KeptConfiguration, RecordPeerRestart

from .groups import PositionRecords
from .results import (
    KEPT_COLUMNS, KEPT_TIMELINE_COLUMNS, RESULT_COLUMNS, TRACE_COLUMNS, CsvAppender, ScanLines, csv_cell, read_rows,
    write_atomic, write_json_atomic,
)
from .resume import Resume, begin_run, prune_trace
from .rundir import RunDir, Status, run_id
from .summary import add_mobility, run_arrays, summarise

__all__ = ["RunRecorder", "timeline_arrays", "TIMELINE_BATCH"]

TIMELINE_BATCH = 1000  # timeline.csv rows per write and fsync


def timeline_arrays(rows, end_s: float) -> dict:
    """timeline.csv rows (``csv.DictReader``) as the arrays ``ris_core.records.summary.mobile_entry`` takes."""
    rows = list(rows)

    def col(name):
        return np.array([float(r[name]) if r[name] != "" else np.nan for r in rows], dtype=float)

    return {"t_s": col("t_s"), "power_dbm": col("power_dbm"), "measured_dbm": col("measured_dbm"),
            "trial": col("trial"), "phase": np.array([r["phase"] for r in rows]), "end_s": end_s}


class RunRecorder:
    """The run directory ``out`` of one ue-agent process (see the module docstring)."""

    def __init__(self, out, *, note: str | None = None) -> None:
        self.out = Path(out)
        # the lock comes before anything in it is read or written; claimed once the records hold
        self.rundir = RunDir(self.out).lock(claim=False)
        self.rundir.note = note  # run.json's note (a resume without --note keeps the one recorded)
        self.start = 0
        self.positions_total = 0
        self.continuous = False
        self.events: list[dict] = []  # this process's run.json events, for the summary
        self.trials = 0  # trials recorded by this process
        self.records: PositionRecords | None = None
        self.run_hash = ""
        self.run_id = 0
        self._files: list[CsvAppender] = []
        self.timeline: CsvAppender | None = None
        self._timeline: list[str] = []
        self._ue_tail: str | None = None  # ",<ue_id>\n" for a UE of ues:
        self._kept_rows: list[str] = []
        self._kept_logged: str | None = None
        self._kept = self._kept_before = None
        self._trials: list[loop.RecordTrial] = []  # this position's, written with it

    # --- the start -------------------------------------------------------------------------------

    def begin(self, cfg, positions, threshold_dbm: float, *, fresh: bool, continuous: bool,
              speed_m_s: float = 0.0, ue_id: str | None = None) -> Resume:
        """Check what is there (a resume's records), claim the directory and open the files.
        ``ue_id``: this agent is that UE of the config's ``ues:``; its timeline rows end with it,
        as ``simulate``'s rows of several UEs do (their ``ue_id`` column)."""
        out, strategy = self.out, cfg["controller"]["algorithm"]
        self.cfg, self.positions, self.threshold, self.strategy = cfg, positions, float(threshold_dbm), strategy
        self.positions_total, self.continuous, self.speed_m_s = len(positions), continuous, speed_m_s
        # nothing in --out is written until its records are checked (a refused resume, exit 2)
        checked = begin_run(self.rundir, cfg, positions, threshold_dbm, fresh=fresh)
        self.start = start = checked.start
        self.dropped_trace_rows = 0
        if start and checked.unrecorded_trials:  # (else: a torn last line the appender cuts off itself)
            self.dropped_trace_rows = prune_trace(out / "trace.csv", strategy, threshold_dbm, start)
        if not start:
            write_atomic(out / "config.yaml", dump_config(cfg))
        append = bool(start)
        self.run_hash = self.rundir.manifest["run_hash"]
        self.run_id = run_id(self.run_hash)  # what the controller starts the run from
        self.kept_log = self._open("kept.csv", KEPT_TIMELINE_COLUMNS if continuous else KEPT_COLUMNS, append)
        if continuous:
            columns = TIMELINE_COLUMNS + (("ue_id",) if ue_id is not None else ())
            self.timeline = self._open("timeline.csv", columns, False)
            self._timeline_lines = TimelineLines(strategy, self.threshold, speed_m_s)
            self._ue_tail = None if ue_id is None else "," + csv_cell(ue_id) + "\n"
        else:
            self._lines = ScanLines(strategy, self.threshold, positions)  # the simulator's format
            self.records = PositionRecords(self._open("trace.csv", TRACE_COLUMNS, append),
                                           self._open("results.csv", RESULT_COLUMNS, append),
                                           self.kept_log, out / "kept.json", self.run_id)
        if checked.kept_row:  # the kept configuration of the last recorded position, which a crash took
            self.kept_log.append_text(checked.kept_row)
        return checked

    def _open(self, name: str, columns, append: bool) -> CsvAppender:
        f = CsvAppender(self.out / name, columns, append=append)
        self._files.append(f)
        return f

    @property
    def failed(self):
        """Set when a group could not be written (the writer thread's): the shell stops, exit 74."""
        return None if self.records is None else self.records.failed

    @property
    def recorded(self) -> int:
        """Positions this process has on disk (a stop-and-go scan's are written in groups)."""
        return self.records.written if self.records is not None else 0

    # --- the record commands -----------------------------------------------------------------------

    def handlers(self) -> dict:
        return {loop.RecordTrial: self.trial, loop.RecordPosition: self.position, loop.RecordSample: self.sample,
                KeptConfiguration: self.kept, RecordPeerRestart: self.peer_restarted}

    def trial(self, act: loop.RecordTrial) -> None:
        if self.continuous:  # a continuous scan's trials are timeline rows
            self.trials += 1
        else:
            self._trials.append(act)

    def position(self, act: loop.RecordPosition) -> None:
        # written in groups, trace first: a position in results.csv always has its trials on
        # disk, and kept.json the configuration to resume from (ris_core/records/groups.py)
        trials, self._trials = self._trials, []
        self.trials += len(trials)
        before, self._kept_before = self._kept_before, self._kept
        self.records.add(act.position_index, "".join(map(self._lines.trial_line, trials)),
                         self._lines.position_line(act), self._kept, before)

    def sample(self, act: loop.RecordSample) -> None:
        line = self._timeline_lines.line(act.t_s, act.position_m, act.phase, act.trial, act.truth_dbm,
                                         act.measured_dbm)
        self._timeline.append(line if self._ue_tail is None else line[:-1] + self._ue_tail)
        if len(self._timeline) >= TIMELINE_BATCH:  # one write and fsync per batch
            self.flush_timeline()

    def kept(self, cmd: KeptConfiguration) -> None:
        self._kept = cmd.states
        if cmd.initial:
            self._kept_before = cmd.states
        if self.continuous:  # from the last measurement's scan time on
            text = encode_states(cmd.states)
            if text != self._kept_logged:
                self._kept_rows.append(f"{cmd.t_s!r},{cmd.tick},{text}\n")
                self._kept_logged = text

    def peer_restarted(self, cmd: RecordPeerRestart) -> None:
        with contextlib.suppress(OSError):  # the records matter more than this note of them
            self.events.append(self.rundir.add_event("peer_restarted", peer=cmd.peer, boot_id=cmd.boot_id,
                                                     position_index=cmd.position_index,
                                                     positions_recorded=self.start + self.recorded))

    def flush_timeline(self) -> None:
        if self.timeline is not None and self._timeline:
            self.timeline.append_text("".join(self._timeline))
            self._timeline = []
        if self._kept_rows:  # after the rows it follows (the node emits them in that order)
            self.kept_log.append_text("".join(self._kept_rows))
            self._kept_rows = []

    def flush(self) -> None:
        """Everything measured so far onto disk (a group that failed raises here)."""
        self.flush_timeline()
        if self.records is not None:
            self.records.flush()

    # --- the end ---------------------------------------------------------------------------------

    def complete(self, *, scan_s: float, on_table: bool = False, duration_s: float = 0.0,
                 mode: str = "ue-agent") -> dict:
        """The scan is done: its records flushed, run.json ``complete``, then summary.json."""
        self.flush()
        self.rundir.finish(Status.COMPLETE, positions_recorded=self.start + self.recorded,
                           positions_total=self.positions_total)
        out, cfg, key = self.out, self.cfg, (self.strategy, self.threshold)
        if self.continuous:
            summary = summarise(self.positions, {})
            # on a table the scan lasts as long as the table took (its last row)
            add_mobility(summary, {(*key, self.speed_m_s): timeline_arrays(
                read_rows(out / "timeline.csv"), 0.0 if on_table else duration_s)})
            summary["trials"] = self.trials
            # a table's path runs on the wall clock whatever the emulator's setting says
            summary["mobility"]["clock"] = "wall" if on_table else cfg["emulator"]["clock"]
        else:
            arrays = run_arrays(read_rows(out / "results.csv"), self.positions, *key)
            summary = summarise(self.positions, {key: arrays})
            summary["trials"] = int(np.nansum(arrays["trials"]))
        summary["scan_time_s"] = round(scan_s, 3)
        summary["config"] = source_of(cfg)
        summary["mode"] = mode
        summary["events"] = self.events  # this process's: peers that restarted mid-scan
        write_json_atomic(out / "summary.json", summary)
        return summary

    def interrupted(self, signal_name: str) -> int:
        """Stopped (a signal): what was measured is kept, run.json ``interrupted``; the positions recorded."""
        self.flush()  # the positions measured before the stop are kept
        recorded = self.start + self.recorded
        with contextlib.suppress(OSError):
            self.rundir.add_event("stopped", signal=signal_name, positions_recorded=recorded)
        self.rundir.finish(Status.INTERRUPTED, positions_recorded=recorded, positions_total=self.positions_total)
        return recorded

    def abandon(self, failed: bool) -> None:
        """An error ended the scan: best effort (the disk may be what failed). A scan that recorded
        nothing is ``failed``, never complete; anything else (a silent peer, a full disk) leaves
        what it recorded, resumable: ``interrupted``."""
        manifest = self.rundir.manifest
        if manifest is None or manifest["status"] != Status.RUNNING:
            return
        with contextlib.suppress(Exception):  # what was measured, if the disk still takes it
            self.flush()
        with contextlib.suppress(Exception):
            self.rundir.finish(Status.FAILED if failed else Status.INTERRUPTED, positions_total=self.positions_total,
                               positions_recorded=self.start + self.recorded)

    def close(self) -> None:
        try:
            self.flush()  # the rows measured before a stop are kept
        finally:
            try:
                if self.records is not None:
                    self.records.close()  # the writer thread, once it has written what it holds
            finally:
                for f in self._files:
                    f.close()
                self.rundir.close()
