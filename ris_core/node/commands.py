"""What a node asks its shell to do: frozen commands, carried out by the interpreter.

Device commands carry an ``id``; the interpreter answers each with
``node.complete(id, result, now)`` or ``node.fail(id, DeviceError, now)``. The result of each:

- :class:`ShowStates` (the RIS shows ``states``): None;
- :class:`ReadPower` (the sensor reads ``n`` times): ``(readings_dbm, truth_dbm, time_s)``, where
  ``truth_dbm`` is the emulator's ground truth (NaN with hardware) and ``time_s`` the instant on the
  shell's clock the readings were taken (the middle of the read);
- :class:`MoveUe` (the positioner goes to ``position_m``): None;
- :class:`StartPath`, :class:`PositionAt`, :class:`PathDone`, :class:`StopPath`: a table that
  follows a path itself (:class:`~ris_core.drivers.interfaces.PathFollower`).

The others need no answer: :class:`Log` is a log line; the UE core's record actions
(:class:`~ris_core.node.loop.RecordTrial`, ``RecordPosition``, ``RecordSample``) are commands too,
written by the run's recorder (:class:`~ris_core.records.recorder.RunRecorder`), with
:class:`KeptConfiguration` (what the controller keeps now) and :class:`RecordPeerRestart` (run.json's
``events``); :class:`Telemetry` is one event for the live view.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["ShowStates", "ReadPower", "MoveUe", "StartPath", "PositionAt", "PathDone", "StopPath", "Log",
           "KeptConfiguration", "RecordPeerRestart", "Telemetry"]


@dataclass(frozen=True, slots=True, eq=False)
class ShowStates:
    id: int
    states: np.ndarray  # alphabet index per element, layout order


@dataclass(frozen=True, slots=True)
class ReadPower:
    id: int
    n: int
    position_index: int
    measurement_index: int


@dataclass(frozen=True, slots=True)
class MoveUe:
    id: int
    position_index: int
    position_m: tuple[float, float, float]


@dataclass(frozen=True, slots=True, eq=False)
class StartPath:
    id: int
    waypoints_m: Any
    speed_m_s: float


@dataclass(frozen=True, slots=True)
class PositionAt:
    id: int
    t_s: float  # on the shell's clock


@dataclass(frozen=True, slots=True)
class PathDone:
    id: int


@dataclass(frozen=True, slots=True)
class StopPath:
    id: int


@dataclass(frozen=True, slots=True)
class Log:
    level: str  # debug, info, warning, error
    event: str
    fields: dict = field(default_factory=dict)


@dataclass(frozen=True, slots=True, eq=False)
class KeptConfiguration:
    """The configuration the controller keeps from now on, as it said (``initial``: the run's
    start, which the first position is measured from); a continuous scan's at scan time ``t_s``,
    hold tick ``tick``."""

    states: np.ndarray
    initial: bool = False
    t_s: float = 0.0
    tick: int = 0


@dataclass(frozen=True, slots=True)
class RecordPeerRestart:
    """A peer restarted mid-scan (run.json ``events``): rows after it may differ from an undisturbed run."""

    peer: str
    boot_id: int
    position_index: int


@dataclass(frozen=True, slots=True)
class Telemetry:
    event: list  # the live view's event, its kind first (ris_core.net.telemetry)
