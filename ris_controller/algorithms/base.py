"""The algorithm interface behind the controller core."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from ris_core.model.layout import Layout


@dataclass
class AlgorithmContext:
    """What a controller may know: the RIS, never the UE.

    ``config`` is the validated configuration, for algorithms that use the scenario (where the BS
    stands); ``rng`` is the controller's seeded generator.
    """

    layout: Layout
    num_states: int
    rng: np.random.Generator
    config: dict = field(default_factory=dict)


class Algorithm(ABC):
    """Proposes candidates; learns one bit per trial.

    ``begin`` is called on every trigger with the configuration the RIS shows (the one kept so
    far). Then, per trial, ``propose`` returns the next candidate (states, label) or ``None`` when
    it has nothing left to try, and ``observe`` gets the bit: ``worse`` = the candidate was worse
    than the kept configuration, which the core then restores; otherwise the candidate becomes the
    kept configuration.
    """

    name: ClassVar[str] = "abstract"

    def __init__(self, context: AlgorithmContext, options: dict[str, Any]) -> None:
        self.context = context
        self.options = options

    def begin(self, kept: np.ndarray) -> None:  # noqa: B027 - optional hook
        """A new adaptation starts from ``kept``."""

    @abstractmethod
    def propose(self, kept: np.ndarray, trial: int) -> tuple[np.ndarray, str] | None:
        """Candidate for trial ``trial`` (1-based) given the kept configuration."""

    def observe(self, worse: bool) -> None:  # noqa: B027 - optional hook
        """The bit for the last proposal."""

    def state(self) -> dict:
        """What must survive a controller restart (JSON-serialisable)."""
        return {}

    def restore(self, state: dict) -> None:  # noqa: B027
        """Inverse of ``state``."""


def switch_vector(mask: np.ndarray) -> np.ndarray:
    """A mask as the 0/1 uint8 vector ``switch_with`` takes (precompute it for masks used often)."""
    return np.asarray(mask, dtype=bool).astype(np.uint8)


def switch_with(states: np.ndarray, step: np.ndarray, num_states: int) -> np.ndarray:
    """``switch(states, mask, num_states)`` for ``step = switch_vector(mask)``, in one array operation
    instead of a copy and a masked assignment. ``states`` must be uint8 alphabet indices."""
    if num_states == 2:
        return states ^ step
    return (states + step) % num_states  # untouched elements: s % K == s for s < K


def switch(states: np.ndarray, mask: np.ndarray, num_states: int) -> np.ndarray:
    """Switch(gamma_k) of Algorithm 1 on the masked elements: toggles the two states of a 1-bit RIS
    (for a larger alphabet, steps to the next state cyclically). ``mask`` is a boolean mask or
    the distinct indices of the elements."""
    out = states.copy()
    if num_states == 2:
        out[mask] ^= 1
    else:
        out[mask] = (out[mask] + 1) % num_states
    return out
