"""A UE's progress as the live view shows it: its rate and its ETA (sans-IO, ``now`` passed in).

One set of rules for every UE (the first, :class:`~ris_testbed.watch.state.WatchState`'s, and each
one beyond it, :class:`~ris_testbed.watch.ues.UeView`): a window of ``(now, count)`` pairs over
the last seconds gives the current rate (trials/s; positions or scan seconds per wall second),
and what is left divided by that rate is the ETA. A finished run has no rate and an ETA of 0
once it is over (none if it ended short of its end).
"""

from __future__ import annotations

from collections import deque

__all__ = ["RATE_WINDOW_S", "POSITION_WINDOW_S", "SCAN_WINDOW_S", "window", "per_s", "eta_s"]

RATE_WINDOW_S = 3.0  # trials/s over the last few seconds: the current rate, not the run's mean
POSITION_WINDOW_S = 30.0  # a stop-and-go ETA: positions recorded over the last 30 s
SCAN_WINDOW_S = 10.0  # a continuous ETA: scan time advanced over the last 10 s (the emulator's clock may run fast)


def window(q: deque, now: float, value: float, span_s: float = RATE_WINDOW_S) -> None:
    """Add ``(now, value)``; keep the pairs of the last ``span_s`` (at least two)."""
    q.append((now, value))
    while len(q) > 2 and q[1][0] <= now - span_s:
        q.popleft()


def per_s(q: deque, finished: bool) -> float:
    """How fast the windowed count went up (0: finished, or too few pairs to say)."""
    if finished or len(q) < 2 or q[-1][0] <= q[0][0]:
        return 0.0
    return max(q[-1][1] - q[0][1], 0) / (q[-1][0] - q[0][0])


def eta_s(remaining: float, q: deque, finished: bool) -> float | None:
    """Seconds until ``remaining`` (positions, or scan seconds) is done at the windowed rate:
    0 once nothing remains; None while the rate is unknown or the run ended short."""
    if finished or remaining <= 0:
        return 0.0 if remaining <= 0 else None
    if len(q) < 2 or q[-1][1] <= q[0][1] or q[-1][0] <= q[0][0]:
        return None
    return remaining / ((q[-1][1] - q[0][1]) / (q[-1][0] - q[0][0]))
