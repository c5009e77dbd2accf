"""``predict``: follow a moving UE by trying the codeword it is heading for, one trial at a time.

Measured where the time goes (docs/algorithms.md, "Where the time goes"): with ``codebook``, a 3 dB
trigger margin and the early stop at 1.5 m/s on the default scenario, two thirds of the outage is
time spent showing a *worse* candidate below P_TS. The tournament's first candidates are the coarse
pass's neighbours, 6 codewords (6 deg) from the kept one, about 3 dB down, and on the wrong side
half the time. A UE that moves smoothly is better served by the next codeword on its way:

1. **direction**: the kept codewords of the last adaptations have a direction in index space
   (azimuth, elevation); the sign of the last change per axis is remembered (azimuth +1 at first);
2. **lead**: the first candidate is ``controller.predict.lead_codewords`` (5) codewords ahead in
   azimuth (a codeword ahead of the UE stays good longer than the nearest, which the UE passes
   within a trial), then the same behind (the path turned), then ``2 x lead`` ahead and behind,
   then one codeword nearer and farther in range (with ``controller.predict.elevation_probes``
   also one up and down in elevation, after the first two);
3. **probing**: when the UE triggers early (``scan.trigger_margin_db``, and the slope-adaptive
   ``scan.trigger_lookahead_s`` of ``ue_agent.mobile``) with ``controller.early_stop``, a probe
   that loses leaves the UE above the stop level, so the adaptation ends after that one trial. The
   next trigger (the UE is still below its trigger level) resumes the same plan at its next
   candidate instead of starting over, so consecutive probes walk the list above;
4. **fallback**: when the local list is used up without a win (or at the first trigger), the
   ``codebook`` tournament runs (coarse pass, pattern search, no refinement flips).

Only the single bit and the kept configuration are used: the controller still never learns a power
or a position. The memory (centre, direction) is the algorithm's ``state()``.
"""

from __future__ import annotations

from collections.abc import Generator

import numpy as np

from .base import AlgorithmContext
from .codebook import CodebookAlgorithm, Index

__all__ = ["PredictAlgorithm"]


class PredictAlgorithm(CodebookAlgorithm):
    name = "predict"

    def __init__(self, context: AlgorithmContext, options: dict) -> None:
        super().__init__(context, options)
        opts = context.config["controller"].get("predict", {})
        self.lead = int(opts.get("lead_codewords", 5))
        self.elevation_probes = bool(opts.get("elevation_probes", False))
        self.refine = "none"  # the fallback tournament without refinement flips (module docstring)
        self.direction = {1: 1, 2: 1}  # sign of the last change of the kept codeword per axis
        self._resume: tuple[bytes, Generator] | None = None  # a plan to continue (kept bytes, plan)

    def begin(self, kept: np.ndarray) -> None:
        self.champion_index = None
        key = kept.tobytes()
        if self._resume is not None and self._resume[0] == key:
            # nothing won since: walk on down the same list, telling the plan its last trial lost
            self._plan = self._resume[1]
            self._started = True
        else:
            self._plan = self._predicted(kept.copy())
            self._started = False
        self._resume = None

    def propose(self, kept: np.ndarray, trial: int):
        proposal = super().propose(kept, trial)
        if proposal is not None and self._plan is not None:
            self._resume = (kept.tobytes(), self._plan)
        return proposal

    def observe(self, worse: bool) -> None:
        before = self.center
        super().observe(worse)
        if not worse:
            self._resume = None  # the kept configuration changed: the next plan starts from it
            if before is not None and self.center is not None:
                for axis in (1, 2):
                    step = self.center[axis] - before[axis]
                    if step:
                        self.direction[axis] = 1 if step > 0 else -1

    def _predicted(self, kept: np.ndarray) -> Generator:
        if self.center is None:
            yield from self._tournament(kept)
            return
        seen = {kept.tobytes()}
        c = self.center
        da, de = self.direction[1], self.direction[2]
        lead = self.lead
        if self.elevation_probes:
            order = [(0, da * lead, 0), (0, -da * lead, 0), (0, 0, de), (0, 0, -de), (1, 0, 0), (-1, 0, 0),
                     (0, 2 * da * lead, 0), (0, -2 * da * lead, 0)]
        else:
            # azimuth and range only: on a path in one plane seen from the RIS an elevation probe
            # is a loss, and one that wins by noise on the broad elevation lobe makes the guesses
            # drift off the plane (measured: docs/algorithms.md); the tournament still searches it
            order = [(0, da * lead, 0), (0, -da * lead, 0), (0, 2 * da * lead, 0), (0, -2 * da * lead, 0),
                     (1, 0, 0), (-1, 0, 0)]
        for dr, d_az, d_el in order:
            idx: Index = (c[0] + dr, c[1] + d_az, c[2] + d_el)
            if not self._valid(idx):
                continue
            states = self.codebook.states[idx]
            k = states.tobytes()
            if k in seen:
                continue
            seen.add(k)
            won = yield states.copy(), self._label(idx), idx
            if won:
                return  # the next trigger plans again from the new centre and direction
        # nothing near won: the UE is lost or the codebook's guess is off; search widely
        yield from self._tournament(kept)

    def state(self) -> dict:
        return {**super().state(), "direction": [self.direction[1], self.direction[2]]}

    def restore(self, state: dict) -> None:
        super().restore(state)
        d = state.get("direction") or [1, 1]
        self.direction = {1: 1 if d[0] >= 0 else -1, 2: 1 if d[1] >= 0 else -1}
