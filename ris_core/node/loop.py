"""The vocabulary of the feedback loop: the events and actions of the controller and UE cores.

These are the cores' own words, named apart from the wire messages of :mod:`ris_core.net.protocol`
(a ``TrialReady`` datagram becomes a :class:`TrialAnnounced` event for the UE core; the
controller's :class:`AnnounceTrial` action becomes a ``TrialReady`` datagram):
:mod:`ris_core.node.translate` is the one place where the two meet. They live in ``ris_core`` because
both cores, the daemons and the offline simulator share them, and the daemons share nothing else.

Events and actions are plain slotted dataclasses, treated as values and never changed after they
are made.
"""

from __future__ import annotations

import math
from collections.abc import Hashable
from dataclasses import dataclass

import numpy as np

from ris_core.net.protocol import FinishReason

__all__ = [
    # controller core
    "AdaptationRequested", "BitReceived", "Reset", "Abort", "ShowConfiguration", "AnnounceTrial", "EndAdaptation",
    # UE core
    "PositionReached", "PowerMeasured", "TrialAnnounced", "AdaptationEnded",
    "MoveTo", "TakeMeasurement", "RequestAdaptation", "ReportBit", "RecordTrial", "RecordPosition", "ScanComplete",
    "RecordSample", "FinishReason",
]


# --- controller core: events in ----------------------------------------------------------------------


@dataclass(slots=True)
class AdaptationRequested:
    """The UE's power is below its threshold. ``adaptation`` identifies this request (opaque)."""

    adaptation: Hashable


@dataclass(slots=True)
class BitReceived:
    """The bit for trial ``trial``: ``worse`` = the candidate is worse than the kept configuration.
    ``above_threshold`` is read only with ``early_stop``."""

    adaptation: Hashable
    trial: int
    worse: bool
    above_threshold: bool = False


@dataclass(slots=True)
class Reset:
    """Start over from the seeded initial configuration (a new run)."""


@dataclass(slots=True)
class Abort:
    """Give up the running adaptation (e.g. the UE went silent): restore the kept configuration."""


# --- controller core: actions out ---------------------------------------------------------------------


@dataclass(slots=True, eq=False)
class ShowConfiguration:
    """Push configuration ``config_id`` to the RIS and wait until it shows it."""

    config_id: int
    states: np.ndarray  # alphabet index per element, layout order


@dataclass(slots=True)
class AnnounceTrial:
    """Tell the UE that trial ``trial`` shows on the RIS: measure now."""

    adaptation: Hashable
    trial: int
    label: str


@dataclass(slots=True, eq=False)
class EndAdaptation:
    """Tell the UE the adaptation is over; ``kept`` (configuration ``config_id``) shows on the RIS."""

    adaptation: Hashable
    trials: int
    reason: FinishReason
    config_id: int = 0
    kept: np.ndarray | None = None


# --- UE core: events in --------------------------------------------------------------------------------


@dataclass(slots=True)
class PositionReached:
    position_index: int


@dataclass(slots=True)
class PowerMeasured:
    """Readings of measurement (position_index, measurement_index); ``truth_dbm`` is ground truth
    from an emulator (recorded, never used for a decision), NaN with real hardware; ``time_s`` the
    instant they were taken on the sounder's clock (NaN: unknown); ``path_done`` whether a table
    that follows the path itself had arrived at its end by then (None: no such table, the
    trajectory's duration rules)."""

    position_index: int
    measurement_index: int
    readings_dbm: tuple[float, ...]
    truth_dbm: float = math.nan
    time_s: float = math.nan
    path_done: bool | None = None


@dataclass(slots=True)
class TrialAnnounced:
    adaptation_id: int
    trial: int
    label: str = ""


@dataclass(slots=True, eq=False)
class AdaptationEnded:
    adaptation_id: int
    trials: int
    reason: FinishReason = FinishReason.BUDGET
    kept: np.ndarray | None = None  # the configuration the controller kept, when it says


# --- UE core: actions out -------------------------------------------------------------------------------


@dataclass(slots=True)
class MoveTo:
    position_index: int
    position_m: tuple[float, float, float]


@dataclass(slots=True)
class TakeMeasurement:
    position_index: int
    measurement_index: int
    n: int


@dataclass(slots=True)
class RequestAdaptation:
    adaptation_id: int


@dataclass(slots=True)
class ReportBit:
    adaptation_id: int
    trial: int
    worse: bool
    above_threshold: bool


@dataclass(slots=True)
class RecordTrial:
    position_index: int
    trial: int
    label: str
    worse: bool
    measured_dbm: float
    reference_dbm: float
    truth_dbm: float

    @property
    def kept(self) -> bool:
        return not self.worse


@dataclass(slots=True)
class RecordPosition:
    position_index: int
    position_m: tuple[float, float, float]
    measured_dbm: float
    truth_dbm: float
    trials: int


@dataclass(slots=True)
class RecordSample:
    """A continuous scan's measurement, one timeline.csv row: at scan time ``t_s`` the UE was at
    ``position_m``; ``phase`` is ``hold`` (the kept configuration) or ``trial`` (trial ``trial``).
    ``position_m`` is None when a table follows the path: the shell looks up where the table
    reported it was at ``t_s``."""

    t_s: float
    position_m: tuple[float, float, float] | None
    phase: str
    trial: int
    measured_dbm: float
    truth_dbm: float


@dataclass(slots=True)
class ScanComplete:
    pass
