"""The emulated RIS board, channel sounder and xy positioner as one sans-IO state machine.

``EmulatorCore`` is what the ``channel-emulator`` daemon serves and what ``ris-testbed simulate``
drives in process, so both see the same object: the same configuration sequence, the same channel
and the same noise, hence the same readings bit for bit. It has no socket, no clock and no asyncio;
every request takes ``now`` (seconds, any monotonic time base: the daemon passes its event loop's
clock, the simulator a virtual clock it advances itself).

What it models
--------------
- **RIS board**: ``apply`` shows a configuration (one alphabet index per element, any alphabet
  size K). The board takes ``switching_time_s`` to switch.
- **Channel sounder**: ``measure`` takes ``n_readings`` readings of the channel the current
  configuration gives at the UE's current position, ``measurement_time_s`` each. The noise is keyed
  by (position index, measurement index) (``EmulatedSounder``), never by time or request count, so
  the same request gives the same readings whenever and however often it is asked.
- **xy positioner**: ``move`` carries the UE to ``position_m`` at ``positioner_speed_m_s`` in a
  straight line (0 = instantaneous; the first move after start is instantaneous too, as the table's
  position before it is unknown).
- **One request at a time on the hardware**: a request starts at ``max(now, busy_until)`` and holds
  the hardware until ``done_at = start + duration``; the next one starts after it. So a measurement
  never sees half a switch, and requests are served in the order they are asked. The state a
  request leaves (the configuration shown, the position) is the core's at once: a later request
  cannot start before ``done_at``, so nothing can observe the state in between. A caller that
  answers over a network delays the reply until ``done_at``.
- **Start**: until the first ``apply`` the RIS shows nothing anyone chose (after a crash: not what
  the controller believes), so ``measure`` is refused (``NOT_CONFIGURED``); with no position yet,
  too (``NO_POSITION``). A refusal touches no hardware: ``done_at`` is ``now``.

- **Continuous mobility** (``scan.mode: continuous``, a ``Motion``): the UE moves along a
  trajectory in scan time and ``measure`` sees the channel at the UE's position at the instant the
  measurement starts (its readings all see that instant: 5 readings of 1 ms at 1 m/s span 5 mm).
  Scan time 0 is the start of the UE's first measurement (``Measure`` of hold tick 0, measurement
  0); a ``Measure`` of tick k never starts before ``k * hold_period_s`` (the ``position_index`` of a
  continuous scan is its hold tick), which paces the UE's hold period. The feedback link costs
  ``link_latency_s`` one way, charged where the emulator can tell a message crossed it: an
  ``Apply`` after a ``Measure`` (the UE's trigger or bit reached the controller first), a
  ``Measure`` after an ``Apply`` (the controller told the UE to measure), and twice a ``Measure``
  of a tick's later measurement right after another ``Measure`` (a bit, then the end of the
  adaptation). With ``clock: emulated`` the core owns the clock: ``now`` is ignored, every request
  starts when the previous one is done plus those costs, so any caller, fast or slow, sees the same
  timeline; with ``wall`` it starts at ``max(now, ...)`` (real delays count).

What it does not model
----------------------
- Motion *during* one measurement (see above) and during a stop-and-go ``move``.
- The link between peers (latency, loss): that is the endpoint's; peer roles (who may ask what) are
  checked by the daemon, as they are about peers, not physics.
- Positioner acceleration, limits and path planning; the board's serial framing; sounder
  calibration drift. The true impairments are the signal model's (``SignalModel``), fixed at start.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import NamedTuple, Union

import numpy as np

from ris_core.model.mobility import Trajectory, is_continuous, resolve_timings
from ris_core.model.signal_model import SignalModel, layout_from_config

from .channel import EmulatedChannel
from .sounder import EmulatedSounder

__all__ = [
    "EmulatorCore", "EmulatorTimings", "Measured", "Motion", "Clock", "Outcome", "Reached", "Refusal", "Refused",
    "Shown",
]


@dataclass(frozen=True, slots=True)
class EmulatorTimings:
    """How long the modelled hardware takes (the ``emulator`` config section); 0 = instantaneous."""

    switching_time_s: float = 0.0  # the RIS board, per configuration
    measurement_time_s: float = 0.0  # the sounder, per reading
    positioner_speed_m_s: float = 0.0  # the xy table's travel speed; 0 = it teleports
    link_latency_s: float = 0.0  # the UE-controller feedback link, one way (continuous mode)

    def __post_init__(self) -> None:
        for name in ("switching_time_s", "measurement_time_s", "positioner_speed_m_s", "link_latency_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"emulator.{name} must be a finite number >= 0, got {value!r}")

    @classmethod
    def from_config(cls, cfg: Mapping) -> "EmulatorTimings":
        em = cfg["emulator"]
        t = resolve_timings(cfg)
        return cls(t.switching_time_s, t.measurement_time_s, float(em["positioner_speed_m_s"]), t.link_latency_s)


class _Served(enum.Enum):
    """The kind of the last request served (which link crossings the next one implies)."""

    APPLY = "apply"
    MEASURE = "measure"


class Clock(enum.Enum):
    EMULATED = "emulated"  # the core's own clock: every request advances it by its modelled cost
    WALL = "wall"  # the caller's clock: a request starts no earlier than ``now``


@dataclass(frozen=True)
class Motion:
    """A continuous scan: the UE's trajectory in scan time, its hold period and the clock."""

    trajectory: Trajectory
    hold_period_s: float
    clock: Clock = Clock.EMULATED

    @classmethod
    def from_config(cls, cfg: Mapping, *, speed_m_s: float | None = None) -> "Motion | None":
        """None for a stop-and-go scan."""
        if not is_continuous(cfg):
            return None
        return cls(Trajectory.from_config(cfg, speed_m_s=speed_m_s), float(cfg["scan"]["hold_period_s"]),
                   Clock(cfg["emulator"]["clock"]))


class Refusal(enum.Enum):
    """Why a request was not carried out (the daemon maps each to one Nack code)."""

    WRONG_ELEMENT_COUNT = "wrong element count"
    STATE_OUT_OF_ALPHABET = "state outside the alphabet"
    NO_POSITION = "no position yet"
    NOT_CONFIGURED = "not configured since start"
    OUT_OF_RANGE = "index or value out of range"


# Outcomes. Tuples (NamedTuple) because the simulator makes two per trial, tens of thousands a
# scan: a tuple is the cheapest immutable record Python builds. Arrays in them are the core's state
# after that request; later requests replace them, never write them, and neither may the caller.

class Shown(NamedTuple):
    """``apply`` done: the RIS shows ``states`` (configuration ``config_id``) from ``done_at`` on."""

    config_id: int
    states: np.ndarray
    done_at: float


class Measured(NamedTuple):
    """``measure`` done. ``time_s``: when the first reading began (reading i covers
    ``[time_s + i T, time_s + (i + 1) T]``, T the measurement time); ``position_m``: where the UE
    was; ``truth_dbm``: the noise-free model power, for evaluation only."""

    position_index: int
    measurement_index: int
    readings_dbm: tuple[float, ...]
    truth_dbm: float
    time_s: float
    position_m: np.ndarray
    done_at: float


class Reached(NamedTuple):
    """``move`` done: the UE is at ``position_m`` from ``done_at`` on."""

    position_index: int
    position_m: np.ndarray
    done_at: float


class Refused(NamedTuple):
    """A request not carried out; nothing changed but the counters. ``done_at`` is its ``now``."""

    refusal: Refusal
    text: str
    done_at: float


Outcome = Union[Shown, Measured, Reached, Refused]

# The hot path builds its outcomes as namedtuple's own constructor does, tuple.__new__ on the
# fields (the arity is right by construction), without the Python frame of calling the class:
# the simulator makes two per trial.
_new = tuple.__new__
_log10 = math.log10  # libm's, as the channel's power_dbm and numpy's float64 log10
_isfinite = math.isfinite



class EmulatorCore:
    """The emulated RIS, sounder and positioner; see the module docstring.

    ``sounder`` is an ``EmulatedSounder`` or any object with ``readings_dbm(signal_mw,
    position_index, measurement_index, n)`` (the tests' noise-free sounder).
    """

    def __init__(self, model: SignalModel, sounder: EmulatedSounder, timings: EmulatorTimings | None = None,
                 motion: Motion | None = None) -> None:
        self.model = model
        self.motion = motion
        self._link_s = (timings or EmulatorTimings()).link_latency_s
        self._last_kind: _Served | None = None  # what the previous request served was (link costs)
        self._scan_t0 = 0.0  # the caller's time of scan time 0 (continuous mode)
        self.sounder = sounder
        self.timings = timings = timings or EmulatorTimings()
        self.channel = EmulatedChannel(model)
        self.num_states = self.channel.num_states
        read = getattr(sounder, "readings_dbm_tuple", None)
        if read is None:
            def read(signal_mw, position_index, measurement_index, n, _readings=sounder.readings_dbm):
                return tuple(_readings(signal_mw, position_index, measurement_index, n))
        self._read = read
        self._switching_time_s = timings.switching_time_s
        self._measurement_time_s = timings.measurement_time_s
        self._speed_m_s = timings.positioner_speed_m_s
        # When the modelled hardware is free again; nothing has run yet.
        self.busy_until = -math.inf
        self.config_id = 0
        # Whether a configuration has been shown since start (Measure is refused until then).
        self.configured = False
        # Status counters (see ``counters``); applied configurations are the channel's count.
        self._measurements = self._moves = self._rejected = self._busy = 0
        self._bs_power_mw = model.bs_power_mw
        self._noise_mw = model.noise_mw
        self._state_text = f"RIS has {model.m} elements with {self.num_states} states"

    @classmethod
    def from_config(cls, cfg: Mapping, *, model: SignalModel | None = None,
                    sounder: EmulatedSounder | None = None) -> "EmulatorCore":
        """The core of the ``emulator``, ``sounder`` and ``scenario`` config sections (``model`` and
        ``sounder`` may be given to share them, as the simulator shares one sounder per run)."""
        if model is None:
            model = SignalModel.from_config(cfg, layout=layout_from_config(cfg))
        if sounder is None:
            sounder = EmulatedSounder(model.noise_mw, cfg["sounder"]["samples"], cfg["sounder"]["seed"])
        return cls(model, sounder, EmulatorTimings.from_config(cfg), Motion.from_config(cfg))

    @property
    def emulated_clock(self) -> bool:
        """Whether the core owns the clock (a continuous scan in emulated time): its ``done_at``
        is then its own time, and a caller answers at once instead of waiting for it."""
        return self.motion is not None and self.motion.clock is Clock.EMULATED

    @property
    def counters(self) -> dict[str, int]:
        """Requests served and refused: ``busy`` counts ``NOT_CONFIGURED``, ``rejected`` the other
        refusals (a request of a role that may not send it never gets here: the endpoint counts it)."""
        return {"applied": self.channel.applied, "measurements": self._measurements, "moves": self._moves,
                "rejected": self._rejected, "busy": self._busy}

    # --- requests --------------------------------------------------------------------------------

    def _refuse(self, refusal: Refusal, text: str, now: float) -> Refused:
        if refusal is Refusal.NOT_CONFIGURED:
            self._busy += 1
        else:
            self._rejected += 1
        return Refused(refusal, text, now)

    def apply(self, config_id: int, states: np.ndarray, now: float) -> Shown | Refused:
        """Show configuration ``states`` (uint8 alphabet indices, layout order) as ``config_id``."""
        channel = self.channel
        try:
            channel.apply(states)  # checks before it changes anything
        except ValueError:  # not one state per element
            return self._refuse(Refusal.WRONG_ELEMENT_COUNT, self._state_text, now)
        except IndexError:  # a state the board does not have (the wire allows 2**bits)
            return self._refuse(Refusal.STATE_OUT_OF_ALPHABET, self._state_text, now)
        busy = self.busy_until
        if self.motion is not None:
            start = self._start_continuous(busy + (self._link_s if self._last_kind is _Served.MEASURE else 0.0), now)
            self._last_kind = _Served.APPLY
            self.busy_until = done = start + self._switching_time_s
        else:
            self.busy_until = done = (now if now > busy else busy) + self._switching_time_s
        self.config_id = config_id
        self.configured = True
        return _new(Shown, (config_id, channel.states, done))

    def measure(self, position_index: int, measurement_index: int, n_readings: int, now: float) -> Measured | Refused:
        """Take ``n_readings`` readings; their noise is keyed by the two indices."""
        if self.motion is not None:
            return self._measure_moving(position_index, measurement_index, n_readings, now)
        channel = self.channel
        position = channel.position_m
        if position is None or not self.configured:
            return self._refuse_measure(position, now)
        # P_BS |h|^2 and P_UE of eq. (3), the same operations as the channel's signal_mw and
        # power_dbm (so the same bits), computed once
        signal_mw = self._bs_power_mw * abs(channel.h) ** 2
        try:
            readings = self._read(signal_mw, position_index, measurement_index, n_readings)
        except ValueError as exc:  # beyond the sounder's noise key space
            return self._refuse(Refusal.OUT_OF_RANGE, str(exc), now)
        busy = self.busy_until
        start = now if now > busy else busy
        self.busy_until = done = start + self._measurement_time_s * n_readings
        self._measurements += 1
        truth_dbm = 10.0 * _log10(signal_mw + self._noise_mw)
        return _new(Measured, (position_index, measurement_index, readings, truth_dbm, start, position, done))

    def _start_continuous(self, earliest: float, now: float) -> float:
        """When a request of a continuous scan may start: at ``earliest`` on the emulated clock,
        no earlier than ``now`` on the wall clock."""
        if self.motion.clock is Clock.EMULATED:
            return earliest if earliest > -math.inf else 0.0
        return now if now > earliest else earliest

    def _measure_moving(self, tick: int, measurement_index: int, n_readings: int, now: float) -> Measured | Refused:
        """``measure`` of a continuous scan: ``tick`` is the hold tick (see the module docstring)."""
        if not self.configured:
            return self._refuse_measure(np.zeros(3), now)
        motion = self.motion
        if tick == 0 and measurement_index == 0:
            # the scan starts (again): scan time 0 is now, after whatever the hardware still does
            busy = self.busy_until
            t0 = (busy if busy > -math.inf else 0.0) if motion.clock is Clock.EMULATED else max(now, busy)
            self._scan_t0 = t0
            start = t0
        else:
            extra = 0.0
            if measurement_index > 0:  # a trial or the end of an adaptation: the link was crossed
                extra = self._link_s if self._last_kind is _Served.APPLY else 2.0 * self._link_s
            start = self._start_continuous(self.busy_until + extra, now)
            tick_at = self._scan_t0 + tick * motion.hold_period_s
            if tick_at > start:
                start = tick_at
        time_s = start - self._scan_t0
        position = np.array(motion.trajectory.position_at(time_s))
        channel = self.channel
        channel.move(position, self.model.element_phasors(position[None, :])[0])
        signal_mw = self._bs_power_mw * abs(channel.h) ** 2
        try:
            readings = self._read(signal_mw, tick, measurement_index, n_readings)
        except ValueError as exc:  # beyond the sounder's noise key space
            return self._refuse(Refusal.OUT_OF_RANGE, str(exc), now)
        self.busy_until = done = start + self._measurement_time_s * n_readings
        self._last_kind = _Served.MEASURE
        self._measurements += 1
        truth_dbm = 10.0 * _log10(signal_mw + self._noise_mw)
        return _new(Measured, (tick, measurement_index, readings, truth_dbm, time_s, channel.position_m, done))

    def _refuse_measure(self, position, now: float) -> Refused:
        if position is None:
            return self._refuse(Refusal.NO_POSITION, "no position yet: send Move first", now)
        return self._refuse(
            Refusal.NOT_CONFIGURED, "RIS not configured since the emulator started; waiting for the controller", now
        )

    def move(self, position_index: int, position_m, now: float, *, phasors: np.ndarray | None = None
             ) -> Reached | Refused:
        """Carry the UE to ``position_m`` (x, y, z in m). ``phasors`` may give the model's element
        phasors v for that position, precomputed (the simulator computes all of a scan's at once)."""
        try:
            x, y, z = position_m
            finite = _isfinite(x) and _isfinite(y) and _isfinite(z)
        except (TypeError, ValueError):  # not three numbers
            finite = False
        if not finite:
            return self._refuse(Refusal.OUT_OF_RANGE, "position_m must be three finite coordinates", now)
        target = np.array((x, y, z), dtype=float)  # our own: it becomes the core's state
        channel = self.channel
        travel_s = 0.0
        if self._speed_m_s and channel.position_m is not None:
            travel_s = math.dist(target.tolist(), channel.position_m.tolist()) / self._speed_m_s
        busy = self.busy_until
        done = (now if now > busy else busy) + travel_s
        self.busy_until = done
        channel.move(target, phasors)
        self._moves += 1
        return Reached(position_index, channel.position_m, done)

    # --- state -----------------------------------------------------------------------------------

    def status(self) -> dict:
        """What the daemon reports: the configuration shown (packed bits for a 1-bit RIS, one byte
        per element otherwise, in hex), the position and the counters."""
        channel = self.channel
        states = channel.states
        packed = np.packbits(states.astype(bool)) if self.num_states == 2 else states
        return {
            "state": ("unconfigured" if not self.configured else
                      "ready" if channel.position_m is not None else "no-position"),
            "config_id": self.config_id,
            "configuration": bytes(packed).hex(),
            "position_m": None if channel.position_m is None else channel.position_m.tolist(),
            **self.counters,
        }
