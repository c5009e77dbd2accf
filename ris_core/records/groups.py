"""The stop-and-go records of a ue-agent run, made durable in groups of positions.

Each position gives trace.csv rows (its trials), a results.csv row, and the configuration the
controller kept after it (kept.json for a resume, a kept.csv row where it changed). Written and
fsynced one position at a time this cost four fsyncs a position (4-55 ms each on a loaded disk,
more than the loop itself). Here the positions of a group wait in memory and are written together
when the group is ``GROUP_MAX_POSITIONS`` positions or ``GROUP_WINDOW_S`` old, whichever comes first
(a timer closes a group the scan does not add to, e.g. during a long adaptation or a silent peer),
and at every end of the scan (complete, stopped, failed). The first position of each process is a
group of its own, so a run's records show as soon as it has one.

A group is written in the order a single position was (ris_core/records/resume.py), each file fsynced
before the next is written, so at every instant, after ``kill -9`` or a power cut, the files are
the previous groups complete plus a prefix of these steps:

1. trace.csv: the group's trials (one append, fsync);
2. kept.json (temporary file, fsync, rename): the configuration kept after the group's last
   position, the one its first position began from (``kept_before``, ``first_position``), and
   the group's kept.csv rows (``log``);
3. results.csv: the group's rows (one append, fsync): from here the group is recorded;
4. kept.csv: the group's rows (one append, fsync).

So a crash loses at most the group being written and the one filling (about two windows of scan:
``GROUP_WINDOW_S`` each, or ``GROUP_MAX_POSITIONS`` positions), and what it leaves is what a resume
accepts: trials of at most one group of unrecorded positions (dropped), a kept.json describing the
group being written (which configuration each of its positions began from), and kept.csv rows a
crash took that kept.json still holds (written again).

The groups are written by one writer thread, in order, so the scan does not wait for the disk
(fsync releases the GIL); a group that fails to write stops every later one (no gap in the
records), and the error reaches the shell (``failed``, or the next ``add`` / ``flush``).
"""

from __future__ import annotations

import asyncio
import time
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

from ris_core.records.results import CsvAppender, write_json_atomic
from ris_core.net.telemetry import encode_states

__all__ = ["PositionRecords", "GROUP_WINDOW_S", "GROUP_MAX_POSITIONS"]

GROUP_WINDOW_S = 0.1  # the longest a recorded position waits in memory before it is written
GROUP_MAX_POSITIONS = 64  # ... and the most positions one group holds (the resume's bound too)


class PositionRecords:
    """Positions of a stop-and-go scan, written in groups (see the module's docstring).

    ``add`` takes one position's lines; ``flush`` writes what waits and returns once every group
    is on disk (the shell calls it at the end of the scan, however it ends). A write that fails
    is kept in ``error`` and sets ``failed`` for the shell to stop on, and ``add`` and ``flush``
    raise it (nothing of the failed group counts as recorded)."""

    def __init__(self, trace: CsvAppender, results: CsvAppender, kept_log: CsvAppender, kept_file: Path | None,
                 run_id: int, *, window_s: float = GROUP_WINDOW_S, max_positions: int = GROUP_MAX_POSITIONS) -> None:
        self.trace, self.results, self.kept_log, self.kept_file = trace, results, kept_log, kept_file
        self.run_id = run_id
        self.window_s, self.max_positions = window_s, max_positions
        self.written = 0  # positions on disk (results.csv) by this process
        self.groups = 0
        self.fsyncs = 0  # one per file written (the scan's log line reports it)
        self.kept_logged: str | None = None  # the last kept.csv row's configuration
        self.error: BaseException | None = None
        self.failed = asyncio.Event()
        self._writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="records")
        self._writes: list[Future] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._started = False
        self._reset()

    def _reset(self) -> None:
        self._trace: list[str] = []
        self._results: list[str] = []
        self._log: list[tuple[int, str]] = []
        self._first: int | None = None
        self._began = None  # the configuration the group's first position was measured from
        self._last: tuple[int, object] | None = None  # (position index, kept after it)
        self._opened = 0.0
        self._timer: asyncio.TimerHandle | None = None

    @property
    def pending(self) -> int:
        return len(self._results)

    def add(self, position_index: int, trace_text: str, result_line: str, kept, kept_before) -> None:
        """One recorded position: its trace lines, its results line, the configuration the
        controller kept after it and the one it was measured from (None: not known)."""
        self._raise()
        if self._first is None:
            self._first, self._began, self._opened = position_index, kept_before, time.monotonic()
            if self.window_s > 0:
                with _no_loop():
                    self._loop = asyncio.get_running_loop()
                    self._timer = self._loop.call_later(self.window_s, self._on_timer)
        self._trace.append(trace_text)
        self._results.append(result_line)
        if kept is not None:
            self._last = (position_index, kept)
            # after results.csv, a row where the configuration changed (the first of each
            # process always: a resumed run's history is whole)
            text = encode_states(kept)
            if text != self.kept_logged:
                self._log.append((position_index, text))
                self.kept_logged = text
        # the first position of each process is a group of its own: the run's records (and a
        # resume's first new row) show at once, for the operator, `demo`'s progress and `status`
        if (not self._started or len(self._results) >= self.max_positions
                or time.monotonic() - self._opened >= self.window_s):
            self._started = True
            self._submit()

    def _on_timer(self) -> None:
        self._timer = None
        self._submit()

    def _raise(self) -> None:
        if self.error is not None:
            raise self.error

    def _submit(self) -> None:
        """Hand the group to the writer thread (in order after the groups before it)."""
        if self._timer is not None:
            self._timer.cancel()
        if not self._results:
            self._reset()
            return
        group = (self._trace, self._results, self._log, self._first, self._began, self._last)
        self._reset()
        self._writes = [f for f in self._writes if not f.done()]
        self._writes.append(self._writer.submit(self._write_group, *group))

    def flush(self) -> None:
        """Write the group waiting, if any, and wait until every group is on disk (the end of a
        scan, however it ends); a write that failed raises here."""
        self._submit()
        for write in self._writes:
            write.result()
        self._writes = []
        self._raise()

    def close(self) -> None:
        self._writer.shutdown(wait=True)

    def _write_group(self, trace, results, log, first, began, last) -> None:
        if self.error is not None:
            return  # a group before failed: writing this one would leave a gap in the records
        try:
            self._write(trace, results, log, first, began, last)
        except BaseException as exc:  # a full or failing disk: the shell stops on it (exit 74)
            self.error = exc
            if self._loop is not None and not self._loop.is_closed():
                self._loop.call_soon_threadsafe(self.failed.set)
            raise

    def _write(self, trace, results, log, first, began, last) -> None:
        """The group's four steps, in order, each fsynced before the next."""
        self.trace.append_text("".join(trace))
        self.fsyncs += 1
        if last is not None and self.kept_file is not None:
            after, kept = last
            before = kept if began is None else began
            write_json_atomic(self.kept_file, {
                "run_id": f"{self.run_id:016x}", "after_position": after, "kept": kept.tolist(),
                "kept_before": before.tolist(), "first_position": first,
                "log": [[p, text] for p, text in log]})
            self.fsyncs += 1
        self.results.append_text("".join(results))
        self.fsyncs += 1
        self.written += len(results)
        self.groups += 1
        if log:
            self.kept_log.append_text("".join(f"{p},{text}\n" for p, text in log))
            self.fsyncs += 1


class _no_loop:
    """Outside a running event loop (a test, a synchronous caller) the group waits for the
    next ``add`` or ``flush`` instead of a timer."""

    def __enter__(self) -> None:
        return None

    def __exit__(self, kind, exc, tb) -> bool:
        return kind is RuntimeError
