"""What the stop-and-go and the continuous simulations share around their scans: the progress of
scans finished (a line on a terminal, events when redirected) and the end of a run (summary.json,
then the figures, which an install without the [plots] extra skips with one line)."""

from __future__ import annotations

import importlib
import time
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from ris_core.config import source_of
from ris_core.extras import MissingExtra
from ris_core.log import get_logger
from ris_core.records.results import write_json_atomic
from ris_core.shell.progress import ProgressReporter, is_interactive

__all__ = ["ScanProgress", "result_showing_progress", "finish_run", "draw_figures"]


class ScanProgress:
    """Scans finished of all, with their trials, adaptations and positions, for the progress
    line (``progress``: None draws it on a terminal and logs events elsewhere; False: nothing).
    A scan runs whole in a worker, so this counts finished scans, not positions within one."""

    def __init__(self, scans: int, positions: int, progress: bool | None, *,
                 arrays_of=lambda result: result[2]) -> None:
        self.positions = positions
        self.arrays_of = arrays_of  # a worker's result: the scan's arrays
        self.finished: dict[int, tuple[int, int]] = {}  # task index: its trials and adaptations
        self.reporter = None if progress is False else ProgressReporter(
            "simulate", scans, unit="scan", interactive=is_interactive() if progress is None else progress,
            log=get_logger("ris-testbed simulate"))
        self.show()

    @staticmethod
    def counts(arrays: Mapping[str, np.ndarray]) -> tuple[int, int]:
        """Trials and adaptations of one scan: stop-and-go, its trials per position; continuous,
        its timeline (a sample per measurement, an adaptation's first trial numbered 1)."""
        if "trials" in arrays:
            return int(np.nansum(arrays["trials"])), int(np.sum(arrays["trials"] > 0))
        trial = arrays["phase"] == "trial"
        return int(np.sum(trial)), int(np.sum(trial & (arrays["trial"] == 1)))

    def done(self, i: int, arrays: Mapping[str, np.ndarray]) -> None:
        self.finished[i] = self.counts(arrays)
        self.show()

    def show(self, scans: Mapping[int, object] = {}) -> None:
        if self.reporter is None:
            return
        for i, f in scans.items():  # a worker's scan that finished before its turn to be written
            if i not in self.finished and f.done() and f.exception() is None:
                self.finished[i] = self.counts(self.arrays_of(f.result()))
        t = list(self.finished.values())
        extra = {"positions": len(t) * self.positions} if self.positions else {}
        self.reporter.update(len(t), sum(n for n, _ in t), sum(a for _, a in t), **extra)

    def close(self) -> None:
        if self.reporter is not None:
            self.reporter.close()


def result_showing_progress(future, scans: Mapping[int, object], progress: ScanProgress):
    while True:
        try:
            return future.result(timeout=0.25)
        except TimeoutError:
            progress.show(scans)


def finish_run(out_dir: Path, summary: dict, cfg: Mapping, t0: float, workers: int,
               figures: tuple[str, str] | None) -> dict:
    """Write a run's summary.json (with its wall time, workers and config source), then its
    figures: ``figures`` is (module in this package, function drawing a run directory), or None."""
    summary["wall_time_s"] = round(time.perf_counter() - t0, 3)
    summary["workers"] = workers
    summary["config"] = source_of(cfg)
    write_json_atomic(out_dir / "summary.json", summary)
    if figures:
        draw_figures(getattr(importlib.import_module(figures[0], __package__), figures[1]), out_dir, "simulate")
    return summary


def draw_figures(draw: Callable[[Path], object], out_dir: Path, command: str) -> None:
    """``draw(out_dir)``; on an install without the [plots] extra the run's records stand and
    one warning line names the extra."""
    try:
        draw(out_dir)
    except MissingExtra as exc:
        get_logger(f"ris-testbed {command}").warning("figures_skipped", reason=f"{exc}; --no-plots skips them")
