"""``track``: made for a moving UE. Acquire once with the codebook, then follow with its neighbours.

A UE that moves needs a neighbour of what it had, not a fresh search: 2 cm on, the best direction
has moved by a degree or two, and one codeword of the ``codebook`` algorithm's grid (1 deg apart) is
the step that follows it. So:

1. **acquisition** (first trigger, or after ``controller.track.acquire_after_misses`` adaptations
   in a row in which no neighbour won): the codebook's tournament (coarse azimuth pass, then the
   pattern search; no refinement flips, which cost trials and gain fractions of a dB), about 30
   trials;
2. **tracking** (every later trigger): a compass search around the kept codeword, in azimuth and
   elevation, the direction that won last first (the UE keeps going the way it went), starting
   ``controller.track.step_codewords`` codewords away: a win moves the centre and the search goes
   on from there with the same step; a round without a win, or
   ``controller.track.max_local_trials`` trials, end it. Each adaptation in a row without a win
   doubles the first step (up to 4x), as the UE may have moved further.

Why start 4 codewords (4 deg) away rather than 1: measured on the default scenario at 0.5 m/s with
the lab timings, a 3 dB trigger margin and ``controller.early_stop``, a first step of 1, 2, 3, 4, 6
codewords gave 14.4, 5.0, 4.9, 3.5, 9.2 % outage (halving the step after a losing round, from 4:
9.6 %, as the small steps cost trials below the threshold). A codeword a few degrees ahead of
the UE stays good longer than its nearest neighbour, which it passes within one trial or two.

Ending early matters more than the last dB: under the paper's trigger rule every trial is spent
below P_TS, so the fewer the trials, the shorter the outage (see docs/algorithms.md, "Tracking a
moving UE"). A UE still below P_TS after the adaptation triggers again at once and the search
continues from the new centre.
"""

from __future__ import annotations

from collections.abc import Generator

import numpy as np

from .base import AlgorithmContext
from .codebook import CodebookAlgorithm, Index

__all__ = ["TrackAlgorithm"]


class TrackAlgorithm(CodebookAlgorithm):
    name = "track"

    def __init__(self, context: AlgorithmContext, options: dict) -> None:
        super().__init__(context, options)
        track = context.config["controller"].get("track", {})
        self.max_local_trials = int(track.get("max_local_trials", 8))
        self.acquire_after = int(track.get("acquire_after_misses", 3))
        self.step = int(track.get("step_codewords", 4))
        self.refine = "none"  # acquisition without refinement flips (module docstring)
        self.misses = 0
        self.acquired = False
        self.direction = {1: 1, 2: 1}  # the sign that won last, per axis (azimuth, elevation)
        self.mode = "acquire"

    def begin(self, kept: np.ndarray) -> None:
        self.champion_index = None
        if not self.acquired or self.center is None or self.misses >= self.acquire_after:
            self.mode = "acquire"
            self.misses = 0
            self._plan = self._acquire(kept.copy())
        else:
            self.mode = "track"
            self._plan = self._local(kept.copy())
        self._started = False

    def _acquire(self, kept: np.ndarray) -> Generator:
        yield from self._tournament(kept)
        self.acquired = self.center is not None

    def observe(self, worse: bool) -> None:
        super().observe(worse)
        if not worse and self.last_index is not None:
            # a codeword won: the UE is served by one, so the next adaptation can follow it (an
            # adaptation ended early, by controller.early_stop, counts as well)
            self.acquired = True

    def _local(self, kept: np.ndarray) -> Generator:
        """Compass search around the kept codeword (module docstring)."""
        center: Index = self.center  # type: ignore[assignment]
        seen = {kept.tobytes()}
        step = self.step << min(self.misses, 2)
        trials = 0
        won_any = False
        while trials < self.max_local_trials:
            moved = False
            for axis, sign in ((1, self.direction[1]), (1, -self.direction[1]),
                               (2, self.direction[2]), (2, -self.direction[2])):
                idx = list(center)
                idx[axis] += sign * step
                idx = tuple(idx)
                if not self._valid(idx):
                    continue
                states = self.codebook.states[idx]
                key = states.tobytes()
                if key in seen:
                    continue
                seen.add(key)
                trials += 1
                won = yield states.copy(), self._label(idx), idx
                if won:
                    center, moved, won_any = idx, True, True
                    self.direction[axis] = sign
                    break
                if trials >= self.max_local_trials:
                    break
            if not moved:
                break  # a round without a win
        self.misses = 0 if won_any else self.misses + 1

    def state(self) -> dict:
        return {**super().state(), "acquired": self.acquired, "misses": self.misses,
                "direction": [self.direction[1], self.direction[2]]}

    def restore(self, state: dict) -> None:
        super().restore(state)
        self.acquired = bool(state.get("acquired", False)) and self.center is not None
        self.misses = int(state.get("misses", 0))
        d = state.get("direction") or [1, 1]
        self.direction = {1: 1 if d[0] >= 0 else -1, 2: 1 if d[1] >= 0 else -1}
