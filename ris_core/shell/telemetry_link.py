"""The asyncio shell of :mod:`ris_core.net.telemetry`: a daemon's batches sent to ``network.monitor``.

:func:`telemetry_link` gives None when the config names no monitor: the daemons then test one
``is not None`` per event and send nothing. Otherwise a timer task flushes the batcher every
``network.telemetry_interval_s`` through the daemon's own endpoint (authenticated like every other
datagram, fire and forget).

Every notification must name the monitor's boot (docs/protocol.md §5), which the daemon learns from
the monitor's ``Hello`` (four times a second until the daemon answers, then once a second; the
endpoint core answers it). Until then the link sends nothing and holds the events (the latest
``max_pending``), so a monitor started before the scan sees it from its first trial and one
started later the latest events and, from then on, all. (The daemon does not greet the monitor
itself: a Hello to a monitor that is not running would count as a failed request, a ``timeouts``
the operator would take for trouble in the loop.)
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable, Mapping
from typing import Any

from ris_core.log import get_logger
from ris_core.records.results import read_rows
from ris_core.records.summary import run_arrays
from ris_core.net.protocol import Role
from ris_core.net.telemetry import ENDPOINT_COUNTERS, ENDPOINT_DROPS, TelemetryBatcher, num

__all__ = ["TelemetryLink", "telemetry_link", "endpoint_summary", "recorded_positions"]

log = get_logger("telemetry")


def endpoint_summary(counters: Mapping[str, int]) -> dict[str, int]:
    """The endpoint counters the live view shows (``ENDPOINT_COUNTERS``): retransmissions, drops
    (datagrams refused on arrival, summed), timeouts, silent peers, send errors and the Acks'."""
    return {k: sum(counters.get(d, 0) for d in ENDPOINT_DROPS) if k == "drops" else counters.get(k, 0)
            for k in ENDPOINT_COUNTERS}


def recorded_positions(results_csv, positions, strategy: str, threshold_dbm: float, start: int) -> list[list]:
    """A resumed run's positions before ``start`` as the ``position`` events they were, from its
    results.csv (already checked by the resume): the live view shows the whole map, not only what
    this process records. Nothing for an unreadable file: the view then shows less, the run goes on."""
    try:
        arrays = run_arrays(read_rows(results_csv), positions, strategy, float(threshold_dbm))
    except (OSError, UnicodeDecodeError, ValueError, KeyError) as exc:
        log.warning("telemetry_resume_unreadable", error=f"{type(exc).__name__}: {exc}")
        return []
    return [["position", i, num(float(arrays["measured_dbm"][i])), num(float(arrays["power_dbm"][i]))]
            for i in range(min(start, len(arrays["measured_dbm"])))]


class TelemetryLink:
    def __init__(self, endpoint, address: tuple[str, int], source: str, state: Callable[[], Mapping[str, Any]],
                 interval_s: float) -> None:
        self.endpoint = endpoint
        self.address = address
        self.state = state
        self.interval_s = interval_s
        self.batcher = TelemetryBatcher(source)
        self._task: asyncio.Task | None = None
        self._failed = False

    def add(self, event: list) -> None:
        """One loop event (a list, its kind first). Cheap: an append, and a send once a batch is full."""
        if self.batcher.add(event):
            self.flush()

    def add_all(self, events: list[list]) -> None:
        for event in events:
            self.add(event)

    def flush(self) -> None:
        if Role.MONITOR not in self.endpoint.peer_boot_ids:
            return  # no monitor has greeted us yet: hold the events
        try:
            state = self.state()
            for message in self.batcher.flush(time.time(), state):
                self.endpoint.notify(self.address, message)
        except Exception as exc:  # the view must never stop the loop
            if not self._failed:
                self._failed = True
                log.warning("telemetry_failed", error=f"{type(exc).__name__}: {exc}")

    def start(self) -> "TelemetryLink":
        self._task = asyncio.ensure_future(self._run())
        return self

    async def _run(self) -> None:
        while True:
            await asyncio.sleep(self.interval_s)
            self.flush()

    async def close(self) -> None:
        """Stop the timer, after a last batch (the final state: a finished scan shows as finished)."""
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        if not self.endpoint.closed:
            self.flush()


def telemetry_link(endpoint, network, source: str, state: Callable[[], Mapping[str, Any]], *,
                   interval_s: float | None = None) -> TelemetryLink | None:
    """A started link to the configured monitor, or None where ``network.monitor`` is not set.
    ``interval_s`` overrides ``network.telemetry_interval_s`` (a daemon with little to say)."""
    if network.monitor is None:
        return None
    every = network.telemetry_interval_s if interval_s is None else interval_s
    return TelemetryLink(endpoint, network.monitor, source, state, every).start()
