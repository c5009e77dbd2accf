"""What the live view knows of a run, fed by telemetry batches or by a run directory (sans-IO).

:class:`WatchState` takes the daemons' :mod:`ris_core.net.telemetry` batches (``apply``), the monitor's
own view of each daemon (``peer_answered``) and gives ``/api/state`` (``snapshot``) and the values
behind ``/metrics``. ``now`` is passed in everywhere; nothing here reads a clock or a socket.

Events are numbered as they arrive (``cursor``): the page asks for those after the last it has
(``since``), so it draws every trial and every recorded position once, however often it polls.

The view follows one run at a time: the ue-agent's run (its ``run_hash``) in one ue-agent process
(its boot, from the datagram's header). A batch of another one starts a new run (``run["number"]``
goes up, the page redraws): its counters start from zero, each daemon's endpoint counters count
from what they were then (so a series only goes up within a run), and the run's identity (hash,
out directory, algorithm, threshold, mode) is what that ue-agent says. A run is ``finished``
once the ue-agent says it is done: no rate, no ETA, the page says so (not that the UE is silent).

Several UEs (`ues:`): the run shown is the first UE's (instance 0, as above); every other UE's
batches (the wire header's instance) are kept apart in :mod:`ris_testbed.watch.ues`, each with its
own boot, position, power trace (``"ue"`` events) and counters; ``ues`` in the snapshot lists them all.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from typing import Any

import numpy as np

from ris_core.net.telemetry import ENDPOINT_COUNTERS, SOURCES, decode_states, validate_batch
from ris_testbed.watch import progress
from ris_testbed.watch.progress import POSITION_WINDOW_S, RATE_WINDOW_S, SCAN_WINDOW_S, window
from ris_testbed.watch.ues import UeView, ue_state

__all__ = ["WatchState", "SOURCES", "RATE_WINDOW_S", "PEER_SILENT_S"]

PEER_SILENT_S = 2.0  # nothing heard for this long from a daemon that sent before: silent
_MAX_EVENTS_PER_REPLY = 5000
# the daemons' endpoint counters the view sums (silences and send_errors are each daemon's own business)
_ENDPOINT_KEYS = tuple(k for k in ENDPOINT_COUNTERS if k not in ("silences", "send_errors"))


def _finite(v: Any) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None


class WatchState:
    """``num_elements`` and ``positions_total`` come from the config; ``history`` bounds the power
    samples kept for the plot (the run directory keeps them all)."""

    def __init__(self, num_elements: int, positions_total: int, *, threshold_dbm: float | None = None,
                 history: int = 4000, mode: str = "live", positions_xy_m=None, scan_mode: str = "stop_and_go",
                 path_duration_s: float | None = None) -> None:
        self.num_elements = num_elements
        # what the configuration says, restored at each new run
        self._configured = (positions_total, threshold_dbm, scan_mode, path_duration_s)
        self.positions_xy_m = None if positions_xy_m is None else np.asarray(positions_xy_m, dtype=float)[:, :2]
        self.mode = mode  # live | replay
        self.cursor = 0  # never goes back (a new run's events come after the last one's)
        self.events: deque[list] = deque(maxlen=history)  # [cursor, kind, x, ...]
        self.sources: dict[str, dict] = {}
        self.peers: dict[str, dict] = {n: {"heard": None, "answered": None, "state": "unknown"} for n in SOURCES}
        self.lost_batches = 0
        self.bad_batches = 0  # not as the telemetry schema says (or of another RIS): dropped
        self.refused_batches = 0  # from a sender that is not the daemon the batch names: dropped
        self.stale_batches = 0  # from a ue-agent process older than the run shown: dropped
        self.batches = 0
        self.run_number = 0
        self._ue_boot: int | None = None
        self._endpoint_last: dict[tuple[str, str], int] = {}  # each daemon's endpoint counters, as last sent
        self.other_ues: dict[int, UeView] = {}  # instance >= 1 -> that UE (several UEs, `ues:`)
        self.ue_id: str | None = None  # the first UE's label (None: a run of one UE without `ues:`)
        self.ue_instance = 0  # its instance (a replay of some UEs' run directories: the first of them)
        self.ue_batches = 0  # the first UE's batches taken
        self.ue_lost = 0  # and those of its lost on the way
        self._new_run()

    def _new_run(self, ue_boot: int | None = None) -> None:
        """Forget the run shown: what follows is another's (the events' cursor goes on)."""
        positions_total, threshold_dbm, scan_mode, path_duration_s = self._configured
        self.run_number += 1
        self._ue_boot = ue_boot
        self.run: dict[str, Any] = {"number": self.run_number, "run_hash": None, "out_dir": None, "algorithm": None,
                                    "status": "running"}
        self._endpoint_totals = {k: 0 for k in _ENDPOINT_KEYS}  # this run's, from each daemon's increase
        self.events.clear()
        # a continuous scan (scan_mode "continuous"): the UE's samples fill the scan grid's nearest cell
        self.scan_mode = scan_mode
        self.ue_x_m: float | None = None
        self.ue_y_m: float | None = None
        self.scan_time_s: float | None = None
        self.path_duration_s = path_duration_s
        self.samples = 0  # the UE's timeline rows (its count; the events carry a decimated subset)
        self._scan_rate: deque[tuple[float, float]] = deque()
        self.positions_total = positions_total
        self.threshold_dbm = threshold_dbm
        self.recorded: dict[int, float | None] = {}
        self._ue_recorded = 0  # the ue-agent's own count of positions recorded (each batch's state carries it)
        self.position_index = 0
        self.trial = 0
        self.trials = 0
        self.adaptations = 0
        self.kept_flips = 0
        self.reverted = 0
        self._ue_bits: tuple[int, int] | None = None  # the ue-agent's own (kept, reverted) count of this run
        self.last_power_dbm: float | None = None
        self.kept: np.ndarray | None = None  # the UE's news: kept after its last adaptation
        # the controller's pair, sampled together: what the RIS shows and what it keeps (the UE's
        # batches arrive up to a batch late, by when the controller may be adapting at the next
        # position: a subgroup is only ever computed from this pair)
        self.shown: np.ndarray | None = None
        self.controller_kept: np.ndarray | None = None
        self.kept_at: dict[int, str] = {}  # position index -> kept configuration after it (hex)
        self.step = "unknown"
        self.phase = "unknown"
        self._t0: float | None = None
        self._rate: deque[tuple[float, int]] = deque()
        self._pos_rate: deque[tuple[float, int]] = deque()
        self._finished = False
        self._texts: dict[str, str] = {}  # the controller's last configurations, as sent

    # --- input ---------------------------------------------------------------------------------------

    def apply(self, batch: Mapping[str, Any], now: float, *, sender: str | None = None,
              boot: int | None = None, instance: int = 0) -> bool:
        """One telemetry batch; False (and counted) for one this view cannot read, or (with
        ``sender``, the daemon the datagram's role says sent it, "" for a role the monitor does
        not serve) for one whose ``source`` is another daemon. ``boot`` is the sender's boot (the
        datagram's header): a ue-agent's new one is a new run, an older one than the run's is dropped.
        ``instance`` (the header's) tells several UEs apart: 0 is the run's, any other is kept apart."""
        if sender is not None and (not isinstance(batch, Mapping) or batch.get("source") != sender):
            self.refused_batches += 1
            return False
        try:
            batch = validate_batch(batch)
            if batch["source"] == "ue_agent" and instance:
                if not self._apply_other_ue(batch, now, boot, instance):
                    return False
            else:
                if batch["source"] == "ue_agent" and not self._same_run(batch, boot):
                    return False
                self._apply(batch, now)
                if batch["source"] == "ue_agent":
                    self.ue_batches += 1
        except (KeyError, TypeError, ValueError, IndexError):
            self.bad_batches += 1
            return False
        self.batches += 1
        return True

    def _same_run(self, batch: Mapping[str, Any], boot: int | None) -> bool:
        """Whether a ue-agent's batch is of the run shown, after starting a new run for a newer one
        (False: a late batch of an earlier ue-agent process, dropped and counted)."""
        if boot is not None and self._ue_boot is not None and boot < self._ue_boot:
            self.stale_batches += 1
            return False
        state = batch["state"] or {}
        new_hash = state.get("run_hash") not in (None, self.run["run_hash"]) and self.run["run_hash"] is not None
        new_out = state.get("out_dir") not in (None, self.run["out_dir"]) and self.run["out_dir"] is not None
        if (boot is not None and self._ue_boot is not None and boot > self._ue_boot) or new_hash or new_out:
            self._new_run(boot)
            self.sources.pop("ue_agent", None)  # its seq starts again
            if boot is not None:  # another process: its endpoint counters start from zero
                for key in _ENDPOINT_KEYS:
                    self._endpoint_last.pop(("ue_agent", key), None)
        elif boot is not None:
            self._ue_boot = boot
        return True

    def _apply(self, batch: Mapping[str, Any], now: float) -> None:
        """A batch :func:`~ris_core.net.telemetry.validate_batch` returned: its values are as documented."""
        source, seq, t, t_prev, events = batch["source"], batch["seq"], batch["t"], batch["t_prev"], batch["events"]
        src = self.sources.setdefault(source, {"seq": 0, "dropped": 0, "state": {}})
        if src["seq"] and seq > src["seq"] + 1:
            self.lost_batches += seq - src["seq"] - 1
            if source == "ue_agent":
                self.ue_lost += seq - src["seq"] - 1
        src["seq"] = seq
        src["dropped"] = batch["dropped"]
        if self._t0 is None:
            self._t0 = t_prev
        n = len(events)
        for i, ev in enumerate(events):
            # the events of a batch happened between the previous batch and this one, in order
            x = (t_prev + (t - t_prev) * (i + 1) / n) - self._t0
            self.event(ev, x)
        state = batch["state"]
        if state is not None:
            src["state"] = state
            self._count_endpoint(source, state.get("counters", {}))
            self._take_state(source, state, now)
        self.peers[source]["heard"] = now

    def _apply_other_ue(self, batch: Mapping[str, Any], now: float, boot: int | None, instance: int) -> bool:
        """A batch of a UE beyond the first: its own view only (False: a late one of its earlier process)."""
        ue = self.other_ues.get(instance)
        if ue is None:
            ue = self.other_ues[instance] = UeView(instance)
        if not ue.accept(boot, batch["state"]):
            self.stale_batches += 1
            return False
        if self._t0 is None:
            self._t0 = batch["t_prev"]
        t, t_prev = batch["t"], batch["t_prev"]

        def x_of(i: int, n: int, ev: list) -> float:
            # as the first UE's: a sample or a moving UE's trial at its scan time, else wall time
            if ev[0] == "sample":
                return float(ev[2])
            if ev[0] == "trial" and len(ev) > 7 and _finite(ev[7]) is not None:
                return float(ev[7])
            return (t_prev + (t - t_prev) * (i + 1) / n) - self._t0

        for point in ue.apply(batch, now, x_of):
            self._store(point)
        return True

    def add_other_ue(self, ue: UeView, points: list[list]) -> None:
        """A replay: a UE beyond the first, as its batches would have left it, and its power trace."""
        self.other_ues[ue.instance] = ue
        for point in points:
            self._store(point)

    def event(self, ev: list, x: float) -> None:
        """One loop event at abscissa ``x`` (seconds since the first batch; in a replay, the
        event's number)."""
        kind = ev[0]
        if kind == "trial":
            _, pos, trial, label, worse, measured, reference = ev[:7]
            moving = len(ev) > 7 and _finite(ev[7]) is not None
            if moving:  # a moving UE's trial: at its scan time (its tick is the trigger's: progress is by time)
                x = float(ev[7])
            worse = bool(worse)
            measured = _finite(measured)
            self.trials += 1
            self.trial = int(trial)
            if not moving:
                self.position_index = int(pos)
            if worse:
                self.reverted += 1
            else:
                self.kept_flips += 1
            if measured is not None:
                self.last_power_dbm = measured
            self._store(["trial", round(x, 4), measured, _finite(reference), int(pos), int(trial), str(label),
                         0 if worse else 1])
        elif kind == "position":
            _, pos, measured = ev[:3]
            pos = int(pos)
            measured = _finite(measured)
            if not 0 <= pos < self.positions_total:
                raise ValueError("position index out of range")
            self.recorded[pos] = measured
            self.position_index = min(pos + 1, self.positions_total)
            self.trial = 0
            if measured is not None:
                self.last_power_dbm = measured
            self._store(["position", round(x, 4), measured, pos])
        elif kind == "sample":
            # a continuous scan's timeline row: at scan time t_s the UE was at (x_m, y_m)
            _, tick, t_s, x_m, y_m, phase, trial, measured, model = ev[:9]
            t_s, x_m, y_m = _finite(t_s), _finite(x_m), _finite(y_m)
            if t_s is None:
                raise ValueError("a sample needs its scan time")
            measured, model = _finite(measured), _finite(model)
            self.scan_time_s = max(self.scan_time_s or 0.0, t_s)
            cell = None
            if x_m is not None and y_m is not None:
                self.ue_x_m, self.ue_y_m = x_m, y_m
                if self.positions_xy_m is not None and len(self.positions_xy_m) and measured is not None:
                    d2 = (self.positions_xy_m[:, 0] - x_m) ** 2 + (self.positions_xy_m[:, 1] - y_m) ** 2
                    cell = int(np.argmin(d2))
                    self.recorded[cell] = measured  # the nearest cell of the grid: the latest power there
            if measured is not None:
                self.last_power_dbm = measured
            self._store(["sample", round(t_s, 4), measured, model, x_m, y_m, str(phase), int(trial), cell])
        elif kind == "kept":
            _, pos, text = ev[:3]
            if text is None:  # a board too large to send its configurations
                return
            states = decode_states(text)
            if states.size != self.num_elements:
                raise ValueError("kept configuration of another RIS")
            self.kept = states
            self.kept_at[int(pos)] = text
            self._store(["kept", round(x, 4), int(pos)])
        # other kinds: from a newer daemon; ignored

    def _store(self, item: list) -> None:
        self.cursor += 1
        self.events.append([self.cursor, *item])

    def _take_state(self, source: str, st: Mapping[str, Any], now: float) -> None:
        if source == "ue_agent":
            self.step = str(st.get("step", self.step))
            if isinstance(st.get("ue_id"), str):
                self.ue_id = st["ue_id"]
            if st.get("scan_mode") == "continuous":
                self.scan_mode = "continuous"
                for key in ("ue_x_m", "ue_y_m", "path_duration_s"):  # the latest, decimated or not
                    if _finite(st.get(key)) is not None:
                        setattr(self, key, float(st[key]))
                if _finite(st.get("scan_time_s")) is not None:
                    self.scan_time_s = max(self.scan_time_s or 0.0, float(st["scan_time_s"]))
                    window(self._scan_rate, now, self.scan_time_s, SCAN_WINDOW_S)
                self.samples = max(self.samples, int(st.get("samples", 0)))
            if "positions_total" in st:
                self.positions_total = int(st["positions_total"])
            if "position_index" in st:
                self.position_index = int(st["position_index"])
            if "positions_recorded" in st:
                self._ue_recorded = max(self._ue_recorded, int(st["positions_recorded"]))
            if _finite(st.get("threshold_dbm")) is not None:
                self.threshold_dbm = float(st["threshold_dbm"])
            self.trial = int(st.get("trial", self.trial))
            self.adaptations = max(self.adaptations, int(st.get("adaptations", 0)))
            trials = int(st.get("trials", 0))
            self.trials = max(self.trials, trials)  # the UE's count; events lost on the way still count
            if "kept_flips" in st and "reverted" in st:  # its bits of this run, every one it sent
                self._ue_bits = (st["kept_flips"], st["reverted"])
            for key in ("run_hash", "out_dir", "algorithm"):
                if key in st:
                    self.run[key] = st[key]
            if self.step == "done" and self.mode == "live":
                self.run["status"] = "finished"
                self._finished = True
            window(self._rate, now, trials)
            window(self._pos_rate, now, self.position_index, POSITION_WINDOW_S)
        elif source == "controller":
            self.phase = str(st.get("phase", self.phase))
            for key, attr in (("shown", "shown"), ("kept", "controller_kept")):
                text = st.get(key)
                if isinstance(text, str) and text != self._texts.get(key):  # mostly the same as before
                    states = decode_states(text)
                    if states.size == self.num_elements:
                        setattr(self, attr, states)
                        self._texts[key] = text
        self.peers[source]["state"] = str(st.get("step", st.get("phase", "up")))

    def _count_endpoint(self, source: str, counters: Mapping[str, int]) -> None:
        """This run's endpoint counters: each daemon's increase since the run began (a daemon that
        restarted counts from zero again: all it reports is new)."""
        for key in _ENDPOINT_KEYS:
            if key in counters:
                value, last = counters[key], self._endpoint_last.get((source, key))
                self._endpoint_totals[key] += value if last is None or value < last else value - last
                self._endpoint_last[source, key] = value

    def peer_answered(self, name: str, now: float, answered: bool) -> None:
        """The monitor's own Hello to ``name`` was answered (or not)."""
        if answered and name in self.peers:  # (a UE beyond the first is shown by its own batches)
            self.peers[name]["answered"] = now

    def finish(self) -> None:
        """A replay: the run is over (no rate, no ETA)."""
        self._finished = True
        self.run["status"] = "finished"

    # --- output --------------------------------------------------------------------------------------

    def element_states(self) -> np.ndarray | None:
        return self.shown if self.shown is not None else self.kept_states()

    def kept_states(self) -> np.ndarray | None:
        return self.controller_kept if self.controller_kept is not None else self.kept

    def subgroup(self) -> list[int]:
        """Elements under trial: where what the RIS shows differs from what the controller keeps."""
        if self.shown is None or self.controller_kept is None or self.phase != "adapting":
            return []
        return np.flatnonzero(self.shown != self.controller_kept).tolist()

    def positions_recorded(self) -> int:
        """This run's positions recorded: the UE's count where it sends one (a lost batch loses its
        position events, not the rows, and any later batch carries the count), else those whose
        events reached the view (the map's cells with a power)."""
        return max(len(self.recorded), min(self._ue_recorded, self.positions_total))

    def kept_reverted(self) -> tuple[int, int]:
        """This run's kept and reverted bits: the UE's count (every bit it sent), or (an older UE
        that sends none) those whose events reached the view."""
        if self._ue_bits is None:
            return self.kept_flips, self.reverted
        return max(self.kept_flips, self._ue_bits[0]), max(self.reverted, self._ue_bits[1])

    def trials_count(self) -> int:
        """This run's trials: each is kept or reverted, so their sum where the UE counts its bits."""
        if self._ue_bits is None:
            return self.trials
        return sum(self.kept_reverted())

    def trials_per_s(self) -> float:
        return progress.per_s(self._rate, self._finished)

    def eta_s(self) -> float | None:
        if self.scan_mode == "continuous" and self.path_duration_s is not None:
            # what is left of the path, at the rate scan time advances (the emulator's clock may run fast)
            return progress.eta_s(self.path_duration_s - (self.scan_time_s or 0.0), self._scan_rate, self._finished)
        return progress.eta_s(self.positions_total - self.position_index, self._pos_rate, self._finished)

    def peer_states(self, now: float) -> dict[str, dict]:
        out = {}
        for name, p in self.peers.items():
            last = max((t for t in (p["heard"], p["answered"]) if t is not None), default=None)
            if self.mode == "replay":
                state = "replay"
            elif name == "ue_agent" and self.run["status"] == "finished":
                state = "finished"  # it has ended its run (and, usually, exited): not a silence
            elif last is None:
                state = "unknown"
            elif now - last > PEER_SILENT_S:
                state = "silent"
            else:
                state = p["state"] if p["heard"] is not None and now - p["heard"] <= PEER_SILENT_S else "up"
            out[name] = {"state": state, "age_s": None if last is None else round(now - last, 3)}
        return out

    def counters(self) -> dict[str, int]:
        c = dict(self._endpoint_totals)
        c["telemetry_batches"] = self.batches
        c["telemetry_lost"] = self.lost_batches
        c["telemetry_dropped_events"] = sum(s["dropped"] for s in self.sources.values())
        c["telemetry_unreadable"] = self.bad_batches
        c["telemetry_refused"] = self.refused_batches
        c["telemetry_stale"] = self.stale_batches
        return c

    def ues(self, now: float) -> list[dict[str, Any]]:
        """``/api/state``'s ``ues``: every UE heard (the first always), each with its own position,
        last power, state (holding, adapting, finished, silent), counters and progress (its total,
        trials/s, ETA; the first's are the run's above), by instance."""
        kept_flips, reverted = self.kept_reverted()
        first = {"instance": self.ue_instance, "id": self.ue_id, "run": self.run_identity()["id"],
                 "state": "finished" if self.run["status"] == "finished" else
                 ue_state(self.step, self.peers["ue_agent"]["heard"], now, PEER_SILENT_S, self.mode),
                 "step": self.step, "ue_x_m": self.ue_x_m, "ue_y_m": self.ue_y_m, "last_power_dbm": self.last_power_dbm,
                 "trials": self.trials_count(), "kept_flips": kept_flips, "reverted": reverted,
                 "adaptations": self.adaptations, "samples": self.samples,
                 "position_index": min(self.position_index, self.positions_total),
                 "positions_total": self.positions_total,
                 "scan_time_s": None if self.scan_time_s is None else round(self._clamped_scan_time_s(), 4),
                 "path_duration_s": self.path_duration_s, "trials_per_s": round(self.trials_per_s(), 2),
                 "eta_s": None if (eta := self.eta_s()) is None else round(eta, 1), "batches": self.ue_batches,
                 "lost": self.ue_lost, "stale": self.stale_batches - sum(u.stale for u in self.other_ues.values())}
        return [first] + [self.other_ues[i].entry(now, PEER_SILENT_S, self.mode) for i in sorted(self.other_ues)]

    def _clamped_scan_time_s(self) -> float:
        """The scan time, at most the path's duration (an adaptation at the path's end runs past it
        where the UE has stopped: the scan is then at its end)."""
        end = self.path_duration_s
        return self.scan_time_s if end is None or self.scan_time_s is None else min(self.scan_time_s, end)

    def run_identity(self) -> dict[str, Any]:
        """Which run the view shows: ``number`` (1, 2, ... in this view), ``id`` (its ``run``
        label on /metrics), the ue-agent's ``run_hash``, ``out_dir`` and ``algorithm``, the
        ``threshold_dbm`` and scan ``mode``, and ``status`` (running, finished)."""
        short = (self.run["run_hash"] or "")[:12]
        return self.run | {"id": f"{self.run_number}-{short}" if short else str(self.run_number),
                           "threshold_dbm": self.threshold_dbm, "mode": self.scan_mode}

    def snapshot(self, now: float, since: int = 0) -> dict[str, Any]:
        """``/api/state`` (docs/watch.md): the documented keys, and the events after ``since``."""
        states = self.element_states()
        new = [e for e in self.events if e[0] > since] if since < self.cursor else []
        rate = self.trials_per_s()
        eta = self.eta_s()
        kept_flips, reverted = self.kept_reverted()
        return {
            "mode": self.mode,
            "run": self.run_identity(),
            "scan_mode": self.scan_mode,
            "ue_x_m": self.ue_x_m,
            "ue_y_m": self.ue_y_m,
            "scan_time_s": None if self.scan_time_s is None else round(self._clamped_scan_time_s(), 4),
            "path_duration_s": self.path_duration_s,
            "samples_recorded": self.samples,
            "position_index": min(self.position_index, self.positions_total),
            "positions_total": self.positions_total,
            "positions_recorded": self.positions_recorded(),
            "threshold_dbm": self.threshold_dbm,
            "last_power_dbm": self.last_power_dbm,
            "step": self.step,
            "phase": self.phase,
            "trial": self.trial,
            "trials": self.trials_count(),
            "kept_flips": kept_flips,
            "reverted": reverted,
            "adaptations": self.adaptations,
            "trials_per_s": round(rate, 2),
            "eta_s": None if eta is None else round(eta, 1),
            "element_states": None if states is None else states.tolist(),
            "kept_states": None if (kept := self.kept_states()) is None else kept.tolist(),
            "subgroup": self.subgroup(),
            "counters": self.counters(),
            "peers": self.peer_states(now),
            "ues": self.ues(now),
            # live: the newest events (a page that fell behind skips); a replay: the oldest not yet
            # sent, so the page gets the whole run (its time slider) over a few polls
            "cursor": new[_MAX_EVENTS_PER_REPLY - 1][0] if self.mode == "replay" and len(new) > _MAX_EVENTS_PER_REPLY
            else self.cursor,
            "events": new[:_MAX_EVENTS_PER_REPLY] if self.mode == "replay" else new[-_MAX_EVENTS_PER_REPLY:],
            "recorded": [[i, v] for i, v in self.recorded.items()] if since == 0 else None,
        }
