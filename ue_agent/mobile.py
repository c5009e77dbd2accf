"""The UE core of a continuous scan: the UE moves while the loop runs, sans-IO.

The UE measures on the hold grid (tick k at scan time ``k * hold_period_s``, see
``ris_core.model.mobility``) while its power is at or above the trigger level (P_TS, plus
``scan.trigger_margin_db`` when set). Below it, it triggers an adaptation and answers every trial
with one bit, exactly as the stop-and-go UE (``ue_agent.core``) does, while the trajectory goes on:
each trial's measurement sees the channel where the UE is then, so a bit compares two
measurements taken at different places. After the adaptation it measures the kept configuration;
below the trigger level it triggers again at once, else it goes back to the hold grid. The scan
ends at the first measurement at or after the end of the trajectory.

With ``scan.trigger_lookahead_s`` > 0 it also triggers while still above the level when the power's
slope since the last measurement of the same configuration would take it below within that time:
a probe before the link drops, earlier the faster the power falls (with ``controller.early_stop`` a
probe that loses ends after one trial, and the UE is still above the level). With
``scan.age_reference`` the reference a trial is compared with (the kept configuration's power)
is moved on at that slope to the trial's instant: the UE moves on, and the kept configuration's
power where it was is not what it gives where it is. Both use only what the UE measures; the bit
and the messages are unchanged.

With ``scan.sequential_readings`` > 0 a measurement is a sequential test: the UE first takes that
many readings and decides at once when their mean is ``scan.sequential_margin_db`` or more from
what it is compared with (a trial: the kept power; a hold measurement: the trigger level), else it
takes the rest of ``scan.repeats`` and decides on them all. Each reading is a millisecond of the
lab's sounder, in a trial that shows a candidate which may be worse; a clear difference needs
fewer of them. The extra readings are a second ``TakeMeasurement`` of the same tick (the next
``measurement_index``), so the emulator and its noise keys are unchanged.

Measurement keys: ``position_index`` = the hold tick of the measurement (of the trigger, for the
trials and the final measurement of an adaptation), ``measurement_index`` = its number within the
tick (0 for the hold measurement). The emulator keys its noise by them and paces tick k to
``k * hold_period_s``. Adaptation ids count from 1.

Every measurement becomes a ``RecordSample`` (a timeline.csv row) with its scan time (the
emulator's, from ``PowerMeasured.time_s``) and where the UE was then (the trajectory's).

On a real table that follows the path itself (``table_path``, a GRBL ``PathFollower``) the model
says nothing about where the UE is: the table accelerates, brakes into corners and may lag. Then
time is the shell's (from when the table's path started), the scan ends at the first hold
measurement after the table reports the path done (``PowerMeasured.path_done``), and a sample's
position is left to the shell (None), which looks up the table's status reports for its instant.
"""

from __future__ import annotations

import math

from ris_core.node.loop import (
    AdaptationEnded, PowerMeasured, RecordSample, RequestAdaptation, ScanComplete,
    TakeMeasurement, TrialAnnounced,
)
from ris_core.model.mobility import Trajectory

from .core import AdaptationDialogue, Step, mean_dbm

__all__ = ["MovingUeCore"]


class MovingUeCore(AdaptationDialogue):
    """One continuous scan at one threshold (see the module docstring)."""

    def __init__(self, trajectory: Trajectory, threshold_dbm: float, repeats: int, hold_period_s: float, *,
                 trigger_margin_db: float = 0.0, trigger_lookahead_s: float = 0.0, age_reference: bool = False,
                 sequential_readings: int = 0, sequential_margin_db: float = 1.0,
                 table_path: bool = False) -> None:
        self.trajectory = trajectory
        self.table_path = bool(table_path)
        self.threshold_dbm = float(threshold_dbm)
        self.trigger_dbm = self.threshold_dbm + float(trigger_margin_db)
        self.trigger_lookahead_s = float(trigger_lookahead_s)
        # the last measurement of the configuration shown now (time, power), for the power's slope
        self._previous: tuple[float, float] | None = None
        self.age_reference = bool(age_reference)
        self._slope_db_s = 0.0  # the kept configuration's power slope when it triggered (<= 0)
        self._reference_t_s = 0.0  # when the reference power was measured
        self.repeats = int(repeats)
        self.sequential_readings = min(int(sequential_readings), self.repeats)
        self.sequential_margin_db = float(sequential_margin_db)
        self._readings: list[float] = []  # a sequential test's readings so far
        self.hold_period_s = float(hold_period_s)
        self.step = Step.HOLD
        self.tick = 0
        self.adaptation_id = 0
        self.trials = 0
        self.reference_dbm = math.nan
        self.kept_changed = False  # a trial of the current adaptation won (the RIS shows another configuration)
        self._measurement = 0
        self._pending: tuple[int, int] | None = None
        self.invited = False  # joint sharing: join the next adaptation at the next hold measurement
        self.last_time_s = 0.0
        self.counters = {"triggers": 0, "trials": 0, "stale_events": 0, "samples": 0}
        # stop-and-go compatibility for the agent's status and progress
        self.positions_m = trajectory.points_m
        self.index = 0

    @classmethod
    def from_config(cls, trajectory: Trajectory, threshold_dbm: float, scan, *, table_path: bool = False) -> "MovingUeCore":
        """The core of a validated config's ``scan`` section (what the agent and simulate both build)."""
        return cls(trajectory, threshold_dbm, scan["repeats"], scan["hold_period_s"],
                   trigger_margin_db=scan["trigger_margin_db"], trigger_lookahead_s=scan["trigger_lookahead_s"],
                   age_reference=scan["age_reference"], sequential_readings=scan["sequential_readings"],
                   sequential_margin_db=scan["sequential_margin_db"], table_path=table_path)

    def _triggers(self, power_dbm: float, t_s: float) -> bool:
        """Below the trigger level now, or (``trigger_lookahead_s``) heading below it within the
        lookahead at the slope since the last measurement of the same configuration: the UE then
        asks for a probe while it is still above the level, sooner the faster its power falls."""
        prev, self._previous = self._previous, (t_s, power_dbm)
        slope_db_s = (power_dbm - prev[1]) / (t_s - prev[0]) if prev is not None and t_s > prev[0] else 0.0
        self._slope_db_s = min(0.0, slope_db_s)
        if power_dbm < self.trigger_dbm:
            return True
        if self.trigger_lookahead_s <= 0:
            return False
        return power_dbm + slope_db_s * self.trigger_lookahead_s < self.trigger_dbm

    def start(self) -> list:
        self.tick, self._measurement = 0, 0
        self.step = Step.HOLD
        return [self._measure()]

    def _measure(self, n: int | None = None) -> TakeMeasurement:
        if n is None:  # a new measurement: a sequential test starts with its first look
            self._readings = []
            n = self.sequential_readings or self.repeats
        self._pending = (self.tick, self._measurement)
        self._measurement += 1
        return TakeMeasurement(self.tick, self._pending[1], n)

    def _undecided(self, readings_dbm) -> bool:
        """Sequential test: True when the readings so far are too close to call and more are due."""
        if not self.sequential_readings:
            return False
        self._readings.extend(readings_dbm)
        if len(self._readings) >= self.repeats:
            return False
        compared = self.reference_dbm if self.step == Step.TRIAL else self.trigger_dbm
        return abs(mean_dbm(self._readings) - compared) < self.sequential_margin_db

    def handle(self, event) -> list:
        if isinstance(event, PowerMeasured):
            if self._pending != (event.position_index, event.measurement_index):
                return self._stale()
            self._pending = None
            if self.table_path:
                if event.path_done is None:
                    raise ValueError("a table's path needs path_done with every measurement")
                end = event.path_done
            else:
                end = event.time_s >= self.trajectory.duration_s
            if self._undecided(event.readings_dbm) and not end:
                return [self._measure(self.repeats - len(self._readings))]
            readings = self._readings if self.sequential_readings else event.readings_dbm
            return self._on_readings(mean_dbm(readings), event.truth_dbm, event.time_s, end)
        if isinstance(event, TrialAnnounced):
            return self._on_trial_announced(event)
        if isinstance(event, AdaptationEnded):
            return self._on_adaptation_ended(event)
        raise TypeError(f"unknown event {event!r}")

    def _sample(self, t_s: float, phase: str, trial: int, power_dbm: float, truth_dbm: float) -> RecordSample:
        self.counters["samples"] += 1
        self.last_time_s = t_s
        position = None if self.table_path else self.trajectory.position_at(t_s)
        return RecordSample(t_s, position, phase, trial, power_dbm, truth_dbm)

    def _on_readings(self, power_dbm: float, truth_dbm: float, t_s: float, end: bool) -> list:
        if t_s != t_s:  # no time from the sounder: the shell must give one
            raise ValueError("a continuous scan needs the time of every measurement")
        step = self.step
        if step == Step.TRIAL:
            sample = self._sample(t_s, "trial", self.trials, power_dbm, truth_dbm)
            if self.age_reference:
                # the kept configuration's power where the UE is now, not where it triggered: it
                # was falling at the trigger's slope (a stale reference makes every candidate "worse")
                self.reference_dbm += self._slope_db_s * (t_s - self._reference_t_s)
                self._reference_t_s = t_s
            self.kept_changed = self.kept_changed or not power_dbm < self.reference_dbm
            return [sample, *self._trial_measured(self.tick, power_dbm, truth_dbm, self.trigger_dbm)]
        if step == Step.HOLD or step == Step.FINAL:
            out: list = [self._sample(t_s, "hold", 0, power_dbm, truth_dbm)]
            if end:
                self.step = Step.DONE
                out.append(ScanComplete())
                return out
            if step == Step.FINAL and self.kept_changed:
                self._previous = None  # another configuration: its power has no slope yet
            # joint sharing (several UEs, one configuration): the controller invited this UE into
            # an adaptation another UE asked for; it joins at this measurement, its reference
            triggered = self._triggers(power_dbm, t_s)
            if triggered or self.invited:
                self.invited = False
                self.reference_dbm = power_dbm
                self._reference_t_s = t_s
                self.kept_changed = False
                self.adaptation_id += 1
                self.trials = 0
                self.step = Step.TRIGGERED
                self.counters["triggers"] += 1
                out.append(RequestAdaptation(self.adaptation_id))
                return out
            # back to the hold grid: the first tick after this measurement began
            self.tick = max(self.tick + 1, int(math.floor(t_s / self.hold_period_s)) + 1)
            self._measurement = 0
            self.step = Step.HOLD
            out.append(self._measure())
            return out
        return self._stale()
