"""The UE core: stop-and-go scan, power averaging and the single-bit decision, sans-IO.

At each position the UE measures (``repeats`` readings averaged in linear power). Above the
threshold P_TS it records the position and moves on; below it, it triggers one adaptation and waits
until the controller says it has finished, answering every trial with one bit: "worse than the
configuration kept so far". It keeps that reference power itself; no power value ever leaves the
UE. After the adaptation it measures the configuration the controller kept, records the position
and moves on; the RIS configuration carries over to the next position.

Events in (``handle``): ``PositionReached``, ``PowerMeasured``, ``TrialAnnounced``,
``AdaptationEnded``. Actions out, in order: ``MoveTo``, ``TakeMeasurement``, ``RequestAdaptation``,
``ReportBit``, ``RecordTrial``, ``RecordPosition``, ``ScanComplete`` (all in ``ris_core.node.loop``).
"""

from __future__ import annotations

import enum
import math

import numpy as np

from ris_core.node.loop import (
    AdaptationEnded, MoveTo, PositionReached, PowerMeasured, RecordPosition, RecordTrial, ReportBit,
    RequestAdaptation, ScanComplete, TakeMeasurement, TrialAnnounced,
)

__all__ = [
    "UeCore", "PositionReached", "PowerMeasured", "TrialAnnounced", "AdaptationEnded",
    "MoveTo", "TakeMeasurement", "RequestAdaptation", "ReportBit", "RecordTrial", "RecordPosition", "ScanComplete",
    "mean_dbm",
]


def mean_dbm(readings_dbm) -> float:
    """Average of power readings in linear power, in dBm."""
    n = len(readings_dbm)
    if 0 < n < 8:
        # A measurement's few readings cost more in numpy's per-call overhead than in arithmetic.
        # These are the numpy form's IEEE operations, bit for bit: numpy adds fewer than 8 values
        # one after the other from 0.0, and its float64 pow and log10 are libm's, as math's.
        try:
            total = 0.0
            for r in readings_dbm:
                total += 10.0 ** (r / 10.0)
        except OverflowError:  # numpy says inf: leave it to numpy
            total = math.nan
        if total > 0.0:  # math.log10(0) raises where numpy says -inf; NaN goes to numpy too
            return 10.0 * math.log10(total / n)
    r = np.asarray(readings_dbm, dtype=float)
    return float(10.0 * np.log10(np.mean(10.0 ** (r / 10.0))))


# Events in: PositionReached, PowerMeasured, TrialAnnounced, AdaptationEnded. Actions out: MoveTo,
# TakeMeasurement, RequestAdaptation, ReportBit, RecordTrial, RecordPosition, ScanComplete
# (ris_core.node.loop, shared with the controller core, the daemons and simulate).


class Step(enum.Enum):
    MOVING = "moving"
    MEASURING = "measuring"  # the position's first measurement
    HOLD = "hold"  # a continuous scan's hold measurement is pending (ue_agent.mobile)
    TRIGGERED = "triggered"  # waiting for trial 1
    TRIAL = "trial"  # measuring a trial
    WAITING = "waiting"  # bit sent, waiting for the next trial or the end
    FINAL = "final"  # measuring the kept configuration after the adaptation
    DONE = "done"


class AdaptationDialogue:
    """What a stop-and-go and a moving UE share: the dialogue with the controller during one
    adaptation. The controller announces trial n (the UE measures it), the UE answers with one
    bit against the best power it has kept, and the controller ends the adaptation (the UE
    measures what was kept). Subclasses hold ``step``, ``trials``, ``reference_dbm``,
    ``adaptation_id``, ``counters`` and ``_measure()``."""

    _label = ""

    def _on_trial_announced(self, event: TrialAnnounced) -> list:
        ok = self.step in (Step.TRIGGERED, Step.WAITING) and event.adaptation_id == self.adaptation_id
        if not ok or event.trial != self.trials + 1:
            return self._stale()
        self.trials = event.trial
        self._label = event.label
        self.step = Step.TRIAL
        return [self._measure()]

    def _on_adaptation_ended(self, event: AdaptationEnded) -> list:
        if self.step not in (Step.TRIGGERED, Step.WAITING) or event.adaptation_id != self.adaptation_id:
            return self._stale()
        self.step = Step.FINAL
        return [self._measure()]

    def _stale(self) -> list:
        self.counters["stale_events"] += 1
        return []

    def _trial_measured(self, index: int, power_dbm: float, truth_dbm: float, level_dbm: float):
        """A trial's measurement: its record and the bit ("worse than the kept power"), which also
        says whether the kept power is now at or above ``level_dbm`` (the early stop's cue)."""
        worse = power_dbm < self.reference_dbm
        record = RecordTrial(index, self.trials, self._label, worse, power_dbm, self.reference_dbm, truth_dbm)
        if not worse:
            self.reference_dbm = power_dbm
        self.step = Step.WAITING
        self.counters["trials"] += 1
        return record, ReportBit(self.adaptation_id, self.trials, worse, self.reference_dbm >= level_dbm)


class UeCore(AdaptationDialogue):
    """One stop-and-go scan at one threshold."""

    def __init__(self, positions_m, threshold_dbm: float, repeats: int, *, start_index: int = 0) -> None:
        self.positions_m = np.asarray(positions_m, dtype=float)
        # the tuples MoveTo and RecordPosition carry, made once (tolist gives the same floats)
        self._position_tuples = [tuple(p) for p in self.positions_m.tolist()]
        self.threshold_dbm = float(threshold_dbm)
        self.repeats = int(repeats)
        self.index = int(start_index)
        self.step = Step.MOVING
        self.reference_dbm = math.nan
        self.trials = 0
        self._measurement = 0
        self._pending: tuple[int, int] | None = None  # the measurement we wait for
        self.counters = {"triggers": 0, "trials": 0, "stale_events": 0}

    @property
    def adaptation_id(self) -> int:
        """One adaptation at most per position, so the position's number (from 1) identifies it."""
        return self.index + 1

    def start(self) -> list:
        if self.index >= len(self.positions_m):
            self.step = Step.DONE
            return [ScanComplete()]
        return [self._move()]

    def _move(self) -> MoveTo:
        self.step = Step.MOVING
        self.trials = 0
        self._measurement = 0
        self.reference_dbm = math.nan
        return MoveTo(self.index, self._position_tuples[self.index])

    def _measure(self) -> TakeMeasurement:
        self._pending = (self.index, self._measurement)
        self._measurement += 1
        return TakeMeasurement(self.index, self._pending[1], self.repeats)

    def handle(self, event) -> list:
        # most frequent first: a measurement's readings, then the next trial
        if isinstance(event, PowerMeasured):
            if self._pending != (event.position_index, event.measurement_index):
                return self._stale()
            self._pending = None
            return self._on_readings(mean_dbm(event.readings_dbm), event.truth_dbm)
        if isinstance(event, TrialAnnounced):
            return self._on_trial_announced(event)
        if isinstance(event, PositionReached):
            if self.step != Step.MOVING or event.position_index != self.index:
                return self._stale()
            self.step = Step.MEASURING
            return [self._measure()]
        if isinstance(event, AdaptationEnded):
            return self._on_adaptation_ended(event)
        raise TypeError(f"unknown event {event!r}")

    def _on_readings(self, power_dbm: float, truth_dbm: float) -> list:
        if self.step == Step.MEASURING:
            if power_dbm >= self.threshold_dbm:
                return self._record(power_dbm, truth_dbm)
            self.reference_dbm = power_dbm
            self.step = Step.TRIGGERED
            self.counters["triggers"] += 1
            return [RequestAdaptation(self.adaptation_id)]
        if self.step == Step.TRIAL:
            return list(self._trial_measured(self.index, power_dbm, truth_dbm, self.threshold_dbm))
        if self.step == Step.FINAL:
            return self._record(power_dbm, truth_dbm)
        return self._stale()

    def _record(self, power_dbm: float, truth_dbm: float) -> list:
        out: list = [RecordPosition(self.index, self._position_tuples[self.index], power_dbm, truth_dbm, self.trials)]
        self.index += 1
        if self.index >= len(self.positions_m):
            self.step = Step.DONE
            out.append(ScanComplete())
        else:
            out.append(self._move())
        return out
