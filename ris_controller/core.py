"""The controller core: the feedback loop of Algorithm 1 as a sans-IO state machine.

No sockets, no clock, no asyncio. Events go in (``handle``), actions come out, in the order the
shell must carry them out: ``ShowConfiguration`` (push to the RIS and wait until it shows it),
then ``AnnounceTrial`` (tell the UE to measure) or ``EndAdaptation`` (``ris_core.node.loop``). The daemon and the offline
simulator drive the same object, so what the simulator reports is what the daemon does.

The controller learns nothing from the UE but bits: a trigger, and per trial whether the candidate
was worse than the configuration kept so far. It never sees a power value or a position.
"""

from __future__ import annotations

import enum
from collections.abc import Hashable
from dataclasses import dataclass, field

import numpy as np

from ris_core.node.loop import (
    Abort, AdaptationRequested, AnnounceTrial, BitReceived, EndAdaptation, FinishReason, Reset, ShowConfiguration,
)

from .algorithms import Algorithm

__all__ = [
    "ControllerCore", "AdaptationRequested", "BitReceived", "Reset", "Abort",
    "ShowConfiguration", "AnnounceTrial", "EndAdaptation", "FinishReason", "Phase", "build_controller",
]


# Events in: AdaptationRequested, BitReceived, Reset, Abort. Actions out: ShowConfiguration,
# AnnounceTrial, EndAdaptation (ris_core.node.loop, shared with the UE core, the daemons and simulate).


class Phase(enum.Enum):
    IDLE = "idle"
    ADAPTING = "adapting"


@dataclass
class Counters:
    triggers: int = 0
    duplicate_triggers: int = 0
    trials: int = 0
    kept: int = 0
    reverted: int = 0
    stale_feedback: int = 0
    adaptations: int = 0
    aborted: int = 0


@dataclass
class _Adaptation:
    key: Hashable
    trial: int = 0
    candidate: np.ndarray | None = None
    label: str = ""
    history: list = field(default_factory=list)


class ControllerCore:
    """Algorithm 1's loop around a pluggable candidate generator."""

    def __init__(
        self,
        algorithm: Algorithm,
        *,
        num_elements: int,
        num_states: int,
        max_trials: int,
        early_stop: bool = False,
        rng: np.random.Generator,
    ) -> None:
        if max_trials < 1:
            raise ValueError("max_trials must be >= 1")
        self.algorithm = algorithm
        self.num_elements = num_elements
        self.num_states = num_states
        self.max_trials = max_trials
        self.early_stop = early_stop
        self.rng = rng
        self.counters = Counters()
        self.phase = Phase.IDLE
        self._adaptation: _Adaptation | None = None
        self._config_id = 0
        self.kept = self._random_configuration()
        self.applied = self.kept  # what the last ShowConfiguration asked the RIS to show

    # --- helpers -------------------------------------------------------------------------------------

    def _random_configuration(self) -> np.ndarray:
        return self.rng.integers(0, self.num_states, self.num_elements).astype(np.uint8)

    def _apply(self, states: np.ndarray) -> ShowConfiguration:
        self._config_id += 1
        self.applied = states
        return ShowConfiguration(self._config_id, states)

    @property
    def config_id(self) -> int:
        return self._config_id

    def continue_ids_after(self, config_id: int) -> None:
        """Number configurations on from ``config_id``: a new run on the same RIS keeps the ids
        unique over the daemon's life, so the RIS's count and ours stay comparable."""
        self._config_id = int(config_id)

    @property
    def adaptation(self) -> Hashable | None:
        return self._adaptation.key if self._adaptation else None

    @property
    def trial(self) -> int:
        return self._adaptation.trial if self._adaptation else 0

    # --- API -------------------------------------------------------------------------------------------

    def start(self) -> list:
        """Actions at power-up: show the (random, seeded) initial configuration."""
        return [self._apply(self.kept)]

    def handle(self, event) -> list:
        if isinstance(event, BitReceived):  # the most frequent event first
            return self._on_feedback(event)
        if isinstance(event, AdaptationRequested):
            return self._on_trigger(event)
        if isinstance(event, Abort):
            return self._finish(FinishReason.ABORTED) if self._adaptation else []
        if isinstance(event, Reset):
            self._adaptation = None
            self.phase = Phase.IDLE
            self.kept = self._random_configuration()
            return [self._apply(self.kept)]
        raise TypeError(f"unknown event {event!r}")

    def _on_trigger(self, ev: AdaptationRequested) -> list:
        if self._adaptation is not None:
            if ev.adaptation == self._adaptation.key:
                self.counters.duplicate_triggers += 1
                return []
            # A new request while one runs: the UE restarted or lost track. Restore what was kept
            # and serve the new request; the old one is over.
            self._finish(FinishReason.ABORTED)
        self.counters.triggers += 1
        self.counters.adaptations += 1
        self.phase = Phase.ADAPTING
        self._adaptation = _Adaptation(ev.adaptation)
        self.algorithm.begin(self.kept)
        return self._next_trial()

    def _next_trial(self) -> list:
        a = self._adaptation
        assert a is not None
        proposal = self.algorithm.propose(self.kept, a.trial + 1)
        if proposal is None:
            return self._finish(FinishReason.EXHAUSTED)
        states, label = proposal
        a.trial += 1
        a.candidate = np.asarray(states, dtype=np.uint8)
        a.label = label
        self.counters.trials += 1
        return [self._apply(a.candidate), AnnounceTrial(a.key, a.trial, label)]

    def _on_feedback(self, ev: BitReceived) -> list:
        a = self._adaptation
        if a is None or ev.adaptation != a.key or ev.trial != a.trial:
            self.counters.stale_feedback += 1
            return []
        self.algorithm.observe(ev.worse)
        if ev.worse:
            self.counters.reverted += 1
        else:
            self.kept = a.candidate
            self.counters.kept += 1
        if a.trial >= self.max_trials:
            return self._finish(FinishReason.BUDGET)
        if self.early_stop and ev.above_threshold:
            return self._finish(FinishReason.EARLY_STOP)
        return self._next_trial()

    def _finish(self, reason: FinishReason) -> list:
        a = self._adaptation
        assert a is not None
        self._adaptation = None
        self.phase = Phase.IDLE
        if reason == FinishReason.ABORTED:
            self.counters.aborted += 1
        actions = []
        # the last candidate was reverted (the same object is the kept one: no need to compare)
        if self.applied is not self.kept and not np.array_equal(self.applied, self.kept):
            actions.append(self._apply(self.kept))
        actions.append(EndAdaptation(a.key, a.trial, reason, self._config_id, self.kept))
        return actions

    # --- persistence (the daemon writes this atomically; see issue on restarts) ---------------------

    def snapshot(self) -> dict:
        return {
            "kept": self.kept.tolist(),
            "config_id": self._config_id,
            "algorithm": self.algorithm.state(),
            "rng": self.rng.bit_generator.state,
        }

    def restore(self, snap: dict) -> None:
        kept = np.asarray(snap["kept"], dtype=np.uint8)
        if kept.shape != (self.num_elements,) or np.any(kept >= self.num_states):
            raise ValueError("snapshot does not match this RIS")
        self.kept = kept
        self.applied = kept
        self._config_id = int(snap.get("config_id", 0))
        self.algorithm.restore(snap.get("algorithm", {}))
        if "rng" in snap:
            self.rng.bit_generator.state = snap["rng"]
        self._adaptation = None
        self.phase = Phase.IDLE


def build_controller(cfg: dict, layout, *, algorithm: str | None = None, instance: int = 0) -> ControllerCore:
    """A controller core for a validated config (what the daemon and the simulator both use).
    ``instance``: the UE it serves alone (time-shared UEs: each its own seeded start; UE 0's is
    the one-UE controller's)."""
    from .algorithms import AlgorithmContext, create_algorithm

    ctl = cfg["controller"]
    num_states = len(cfg["scenario"]["ris"]["alphabet"])
    rng = np.random.default_rng([ctl["seed"], 0xC0] if not instance else [ctl["seed"], 0xC0, instance])
    context = AlgorithmContext(layout=layout, num_states=num_states, rng=rng, config=cfg)
    alg = create_algorithm(algorithm or ctl["algorithm"], context, ctl)
    return ControllerCore(
        alg,
        num_elements=layout.num_elements,
        num_states=num_states,
        max_trials=ctl["max_trials"],
        early_stop=ctl["early_stop"],
        rng=rng,
    )
