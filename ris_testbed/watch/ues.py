"""Several UEs (`ues:`) in the live view: one :class:`UeView` per UE beyond the first (sans-IO).

Each UE is its own ue-agent process, told apart by the wire header's instance (its index in
``ues:``) and labelled by the ``ue_id`` its telemetry carries. The first UE (instance 0) is the one
:class:`~ris_testbed.watch.state.WatchState` has always followed: the run's identity, its events and
counters are that UE's, exactly as for a run of one UE. Every other UE's batches come here and are
kept apart: their own boot (a late batch of an earlier process of *that* UE is stale; another UE's
boot never is), their own seq, position, power trace and counters, so no UE's numbers mix with another's.
Each has its own progress too (positions or scan time done of its total, trials/s and ETA), by the
first UE's rules (:mod:`ris_testbed.watch.progress`), from its own batches.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from typing import Any

from ris_testbed.watch.progress import POSITION_WINDOW_S, SCAN_WINDOW_S, eta_s, per_s, window

__all__ = ["UeView", "ue_state", "ADAPTING_STEPS"]

# the ue-agent's steps (ue_agent.core.Step) while an adaptation runs: the UE is under trial
ADAPTING_STEPS = frozenset({"triggered", "trial", "waiting", "final"})


def _finite(v: Any) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None


def ue_state(step: str, heard: float | None, now: float, silent_s: float, mode: str = "live") -> str:
    """What the page says of a UE: finished (its run is done), silent (nothing heard for ``silent_s``,
    or never), adapting (an adaptation runs) or holding (it measures and holds the configuration)."""
    if step == "done":
        return "finished"
    if mode == "replay":
        return "replay"
    if heard is None or now - heard > silent_s:
        return "silent"
    return "adapting" if step in ADAPTING_STEPS else "holding"


class UeView:
    """What the view knows of one UE beyond the first, from its own batches only."""

    def __init__(self, instance: int) -> None:
        self.instance = instance
        self.ue_id: str | None = None
        self.boot: int | None = None
        self.seq = 0
        self.batches = 0
        self.lost = 0
        self.stale = 0
        self.shown = 0  # how many of its processes or runs this view has shown (its series' label)
        self._reset()

    def _reset(self) -> None:
        """A new process of this UE: its counters start from zero (each only goes up within one,
        so each has its own ``run`` label on /metrics)."""
        self.shown += 1
        self.heard: float | None = None
        self.step = "unknown"
        self.x_m: float | None = None
        self.y_m: float | None = None
        self.last_power_dbm: float | None = None
        self.trials = self.kept_flips = self.reverted = self.adaptations = self.samples = 0
        self.position_index = 0
        self.run_hash: str | None = None
        # its progress: what it has done of its total, and how fast (windows of (now, count))
        self.scan_mode = "stop_and_go"
        self.positions_total: int | None = None
        self.scan_time_s: float | None = None
        self.path_duration_s: float | None = None
        self.finished = False  # a replay: its run is over (live: its step says done)
        self._rate: deque[tuple[float, float]] = deque()
        self._pos_rate: deque[tuple[float, float]] = deque()
        self._scan_rate: deque[tuple[float, float]] = deque()

    def accept(self, boot: int | None, state: Mapping[str, Any] | None) -> bool:
        """Whether a batch (with its sender's ``boot``) is of this UE's process shown: False for a
        late one of an earlier process (counted stale); a newer process starts the UE afresh."""
        if boot is not None and self.boot is not None and boot < self.boot:
            self.stale += 1
            return False
        new_hash = (state or {}).get("run_hash") not in (None, self.run_hash) and self.run_hash is not None
        if (boot is not None and self.boot is not None and boot > self.boot) or new_hash:
            self._reset()
            self.seq = 0  # its seq starts again
        if boot is not None:
            self.boot = boot
        return True

    def apply(self, batch: Mapping[str, Any], now: float, x_of) -> list[list]:
        """A validated batch; returns the power trace points it adds,
        ``["ue", x, power_dbm, instance, x_m, y_m]`` (its place for a sample, else None, None)
        (``x_of(i, n, ev)`` places the batch's i-th of n events on the plot's abscissa)."""
        seq = batch["seq"]
        if self.seq and seq > self.seq + 1:
            self.lost += seq - self.seq - 1
        self.seq = seq
        points = []
        events = batch["events"]
        for i, ev in enumerate(events):
            kind, measured, where = ev[0], None, (None, None)
            if kind == "trial":
                measured = _finite(ev[5])
                self.trials += 1
                if ev[4]:
                    self.reverted += 1
                else:
                    self.kept_flips += 1
            elif kind == "position":
                measured = _finite(ev[2])
                self.position_index = max(self.position_index, int(ev[1]) + 1)
            elif kind == "sample":
                measured = _finite(ev[7])
                if _finite(ev[3]) is not None and _finite(ev[4]) is not None:
                    self.x_m, self.y_m = where = float(ev[3]), float(ev[4])
                if _finite(ev[2]) is not None:  # its scan time (a decimated sample still carries it)
                    self.scan_time_s = max(self.scan_time_s or 0.0, float(ev[2]))
            if measured is not None:
                self.last_power_dbm = measured
                # where it was (a sample's place: a replay's slider moves its marker there)
                points.append(["ue", round(x_of(i, len(events), ev), 4), measured, self.instance, *where])
        st = batch["state"]
        if st is not None:
            self.step = str(st.get("step", self.step))
            if isinstance(st.get("ue_id"), str):
                self.ue_id = st["ue_id"]
            if isinstance(st.get("run_hash"), str):
                self.run_hash = st["run_hash"]
            for key in ("ue_x_m", "ue_y_m"):
                if _finite(st.get(key)) is not None:
                    setattr(self, key[3:], float(st[key]))
            # the UE's own counts (events lost on the way still count); each only goes up
            self.trials = max(self.trials, int(st.get("trials", 0)))
            self.adaptations = max(self.adaptations, int(st.get("adaptations", 0)))
            self.kept_flips = max(self.kept_flips, int(st.get("kept_flips", 0)))
            self.reverted = max(self.reverted, int(st.get("reverted", 0)))
            self.samples = max(self.samples, int(st.get("samples", 0)))
            self.position_index = max(self.position_index, int(st.get("position_index", 0)))
            self._take_progress(st, now)
        self.heard = now
        self.batches += 1
        return points

    def _take_progress(self, st: Mapping[str, Any], now: float) -> None:
        """Its total and its rates, as the first UE's (WatchState._take_state) from its state."""
        if st.get("scan_mode") == "continuous":
            self.scan_mode = "continuous"
        if isinstance(st.get("positions_total"), int) and not isinstance(st["positions_total"], bool):
            self.positions_total = st["positions_total"]
        if _finite(st.get("path_duration_s")) is not None:
            self.path_duration_s = float(st["path_duration_s"])
        if _finite(st.get("scan_time_s")) is not None:
            self.scan_time_s = max(self.scan_time_s or 0.0, float(st["scan_time_s"]))
        if self.step == "done":
            self.finished = True
        window(self._rate, now, int(st.get("trials", 0)))
        window(self._pos_rate, now, self.position_index, POSITION_WINDOW_S)
        if self.scan_time_s is not None:
            window(self._scan_rate, now, self.scan_time_s, SCAN_WINDOW_S)

    def finish(self) -> None:
        """A replay: its run is over (no rate; an ETA of 0 where it reached its end)."""
        self.finished = True

    def trials_per_s(self) -> float:
        return per_s(self._rate, self.finished)

    def eta_s(self) -> float | None:
        if self.scan_mode == "continuous" and self.path_duration_s is not None:
            return eta_s(self.path_duration_s - (self.scan_time_s or 0.0), self._scan_rate, self.finished)
        if self.positions_total is None:
            return None  # its total not heard yet
        return eta_s(self.positions_total - self.position_index, self._pos_rate, self.finished)

    def entry(self, now: float, silent_s: float, mode: str) -> dict[str, Any]:
        """This UE's row of ``/api/state``'s ``ues`` list."""
        run = f"{self.shown}-{self.run_hash[:8]}" if self.run_hash else str(self.shown)
        end, eta = self.path_duration_s, self.eta_s()
        scan_time_s = self.scan_time_s if end is None or self.scan_time_s is None else min(self.scan_time_s, end)
        total = self.positions_total
        state = "finished" if self.finished else ue_state(self.step, self.heard, now, silent_s, mode)
        return {"instance": self.instance, "id": self.ue_id, "run": run, "state": state,
                "step": self.step, "ue_x_m": self.x_m, "ue_y_m": self.y_m, "last_power_dbm": self.last_power_dbm,
                "trials": max(self.trials, self.kept_flips + self.reverted), "kept_flips": self.kept_flips,
                "reverted": self.reverted, "adaptations": self.adaptations, "samples": self.samples,
                "position_index": self.position_index if total is None else min(self.position_index, total),
                "positions_total": total, "scan_time_s": None if scan_time_s is None else round(scan_time_s, 4),
                "path_duration_s": end, "trials_per_s": round(self.trials_per_s(), 2),
                "eta_s": None if eta is None else round(eta, 1),
                "batches": self.batches, "lost": self.lost, "stale": self.stale}
