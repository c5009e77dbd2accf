"""Algorithm 1 of the paper: flip one subgroup per trial, keep it or revert it on one bit.

Trial i flips every element of subgroup G^j_l (Switch), the order cycling G^1_1 .. G^1_L1,
G^2_1 .. G^2_L2, ... and again. The subgroups come from the layout (the paper's +-30 degree
lattice lines on the hexagonal RIS, rows and columns on a rectangular one, as in Pei et al. 2021,
or a layout file's own groups). With ``controller.resume_order`` the order continues where the last
adaptation stopped instead of restarting at G^1_1.

More than two states (K > 2). The paper's Switch toggles a 1-bit element; here a subgroup's turn
is K - 1 trials: trial t (t = 1 .. K-1) shows the subgroup with every element moved t states on
cyclically from where it stood when the turn began (state (s + t) mod K; the rest of the RIS as
kept), labelled ``G1_3+t``. So each trial moves the subgroup to the next state after the last
candidate, and since the bit compares each candidate with the best kept so far, after the turn
the subgroup shows the best of its K shifts. That is what one bit of feedback costs: a subgroup
whose K shifts are to be compared takes K - 1 trials (a trial budget may cut a turn short), against
one for K = 2, where the turn is the paper's single toggle, bit for bit. Moving the subgroup only
one state per turn would not do: once that shift is reverted, the next turn proposes the same
candidate and the other K - 2 shifts are never seen. An adaptation that starts in the middle of a
turn (``resume_order``, or a restart) begins that subgroup's turn again from the kept states.
"""

from __future__ import annotations

import numpy as np

from .base import Algorithm, AlgorithmContext, switch_vector, switch_with


class Algorithm1(Algorithm):
    name = "algorithm1"

    def __init__(self, context: AlgorithmContext, options: dict) -> None:
        super().__init__(context, options)
        self.subgroups = context.layout.subgroup_masks()
        if not self.subgroups:
            raise ValueError("algorithm1 needs a layout with group sets")
        self._steps = [switch_vector(mask) for _, mask in self.subgroups]  # one numpy op per trial
        self.resume_order = bool(options.get("resume_order", False))
        self.cursor = 0
        self._shift = 0  # K > 2: trials of the current subgroup's turn already proposed
        self._turn_start: np.ndarray | None = None

    def begin(self, kept: np.ndarray) -> None:
        if not self.resume_order:
            self.cursor = 0
        self._shift = 0

    def propose(self, kept: np.ndarray, trial: int):
        k = self.context.num_states
        i = self.cursor % len(self.subgroups)
        if k == 2:
            self.cursor = (self.cursor + 1) % len(self.subgroups)
            return switch_with(kept, self._steps[i], k), self.subgroups[i][0]
        if self._shift == 0:
            self._turn_start = kept.copy()
        self._shift += 1
        t = self._shift
        if t == k - 1:  # the turn is over after this trial
            self.cursor = (self.cursor + 1) % len(self.subgroups)
            self._shift = 0
        # the subgroup at its turn-start states + t, everything else as kept (only this subgroup
        # changed since the turn began, so kept differs from the start on the subgroup only)
        label, mask = self.subgroups[i]
        cand = np.where(mask, (self._turn_start + t) % k, kept).astype(np.uint8)
        return cand, f"{label}+{t}"

    def state(self) -> dict:
        return {"cursor": self.cursor}

    def restore(self, state: dict) -> None:
        self.cursor = int(state.get("cursor", 0)) % len(self.subgroups)
        self._shift = 0
