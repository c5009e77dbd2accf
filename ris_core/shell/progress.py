"""Progress of a long run (a scan, a set of scans): positions n/N, trials, adaptations, rate, ETA.

On a terminal it is one line at the bottom of stderr, drawn with rich, that log lines scroll
above; elsewhere (a file, a pipe, systemd) it is a structured ``progress`` log event every
``interval_s`` and one at the end. The caller feeds it counts whenever it likes (from a timer,
at position boundaries); it redraws at most ``refresh_hz`` times per second, so feeding it costs
a clock read. It never touches the sans-IO cores: the daemon shells and commands own it.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable

__all__ = ["ProgressReporter", "rate_and_eta", "is_interactive"]


def is_interactive(log_format: str | None = None) -> bool:
    """Draw a progress line only where a person watches: stderr is a terminal and the logs
    are not asked to be JSON there."""
    return log_format != "json" and sys.stderr.isatty()


def rate_and_eta(done: int, total: int, start_done: int, trials: int, elapsed_s: float) -> tuple[float, float | None]:
    """(trials per second, seconds left or None) since this process started.

    The ETA extrapolates the positions finished per second so far (a resumed run counts only
    what this process did), so a stretch of adaptations slows it as it slows the scan."""
    if elapsed_s <= 0:
        return 0.0, None
    per_s = (done - start_done) / elapsed_s
    eta = (total - done) / per_s if per_s > 0 else None
    return trials / elapsed_s, eta


def _clock(seconds: float | None) -> str:
    if seconds is None or not math.isfinite(seconds):
        return "-:--"
    s = int(round(seconds))
    h, rest = divmod(s, 3600)
    return f"{h}:{rest // 60:02d}:{rest % 60:02d}" if h else f"{rest // 60}:{rest % 60:02d}"


class ProgressReporter:
    """``update(done, trials, adaptations)`` as often as convenient; ``close()`` once at the end.

    ``unit`` names what ``done`` counts ("position", "scan"): the log event has ``<unit>`` and
    ``<unit>s_total``; ``extra`` fields passed to ``update`` go into the event and the line."""

    def __init__(self, label: str, total: int, *, unit: str = "position", start: int = 0,
                 interactive: bool = False, log=None, interval_s: float = 10.0, refresh_hz: float = 4.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.label, self.total, self.unit, self.start_done = label, int(total), unit, int(start)
        self.interactive, self.log, self.interval_s = interactive, log, float(interval_s)
        self._min_redraw_s = 1.0 / refresh_hz
        self._clock = clock
        self._t0 = clock()
        self._last = -math.inf
        self._counts: tuple[int, int, int, dict] = (self.start_done, 0, 0, {})
        self._progress = self._task = None
        self._closed = False
        if interactive:
            from rich.console import Console
            from rich.progress import BarColumn, Progress, TextColumn

            # stderr, as the logs: stdout carries a command's results (tables, paths). No refresh
            # thread (auto_refresh off): a daemon's loop redraws from its own timer, and a command
            # that forks workers must not hold a thread when it forks.
            # most wanted first (n/N, ETA, rate): on a narrow terminal the end is cut
            self._progress = Progress(TextColumn("{task.description} {task.completed}/{task.total} " + unit + "s"),
                                      BarColumn(bar_width=12), TextColumn("{task.fields[stats]}"),
                                      console=Console(stderr=True), auto_refresh=False, redirect_stderr=True,
                                      redirect_stdout=False)
            self._task = self._progress.add_task(label, total=self.total, completed=self.start_done, stats="")
            self._progress.start()

    def __enter__(self) -> "ProgressReporter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def fields(self, now: float | None = None) -> dict:
        """What the line and the event show, at ``now`` (the reporter's clock)."""
        done, trials, adaptations, extra = self._counts
        elapsed = (self._clock() if now is None else now) - self._t0
        trials_per_s, eta = rate_and_eta(done, self.total, self.start_done, trials, elapsed)
        return {self.unit: done, f"{self.unit}s_total": self.total, "trials": trials, "adaptations": adaptations,
                **extra, "trials_per_s": round(trials_per_s, 1), "eta_s": None if eta is None else round(eta, 1),
                "elapsed_s": round(elapsed, 1)}

    def update(self, done: int, trials: int, adaptations: int, **extra) -> None:
        self._counts = (int(done), int(trials), int(adaptations), extra)
        if self._closed:
            return
        now = self._clock()
        if now - self._last >= (self._min_redraw_s if self.interactive else self.interval_s):
            self._emit(now)

    def _emit(self, now: float) -> None:
        self._last = now
        f = self.fields(now)
        if self._progress is not None:
            more = "".join(f" · {v:,} {k.replace('_', ' ')}" for k, v in f.items()
                           if k not in (self.unit, f"{self.unit}s_total", "trials", "adaptations", "trials_per_s",
                                        "eta_s", "elapsed_s"))
            stats = (f"ETA {_clock(f['eta_s'])} · {f['trials_per_s']:,.0f} trials/s · {f['trials']:,} trials · "
                     f"{f['adaptations']:,} adaptations{more}")
            self._progress.update(self._task, completed=f[self.unit], stats=stats)
            self._progress.refresh()
        elif self.log is not None:
            self.log.info("progress", **f)

    def close(self) -> None:
        """The last line (left on the terminal) or the last event, then the terminal is released."""
        if self._closed:
            return
        self._closed = True
        self._emit(self._clock())
        if self._progress is not None:
            self._progress.stop()
