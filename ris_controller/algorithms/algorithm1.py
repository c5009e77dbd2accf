"""Algorithm 1 of the paper: flip one subgroup per trial, keep it or revert it on one bit.

Trial i flips every element of subgroup G^j_l (Switch), the order cycling G^1_1 .. G^1_L1,
G^2_1 .. G^2_L2, ... and again. The subgroups come from the layout (the paper's +-30 degree
lattice lines on the hexagonal RIS, rows and columns on a rectangular one, as in Pei et al. 2021,
or a layout file's own groups). With ``controller.resume_order`` the order continues where the last
adaptation stopped instead of restarting at G^1_1.

More than two states (K > 2). Switch moves every element of the subgroup one state on,
cyclically (state s becomes (s + 1) mod K); for K = 2 that is the paper's toggle, bit for bit. A
trial compares one candidate with the kept configuration, so under one bit of feedback the K
states of a subgroup cost up to K - 1 trials to compare: here one per visit of the subgroup, a
full pass over its L subgroups still costs L trials, and a subgroup whose shift was kept moves on
to the next one at its next visit. The alternative of spending the K - 1 trials of a subgroup at
once (trying +1, +2, .. +(K-1) from where it stood, which ends on its best shift) was measured on
a 2-bit 16 x 16 board (four phases, 32 subgroups, 100 trials, the default scan): the adapted gap
was 10.6-11.0 dB against 10.2 dB for this rule (impairments: 10.2-10.9 against 9.7-10.2 dB):
there one pass of 3 x 32 trials takes the whole budget, where this rule makes three passes.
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

    def begin(self, kept: np.ndarray) -> None:
        if not self.resume_order:
            self.cursor = 0

    def propose(self, kept: np.ndarray, trial: int):
        i = self.cursor % len(self.subgroups)
        self.cursor = (self.cursor + 1) % len(self.subgroups)
        return switch_with(kept, self._steps[i], self.context.num_states), self.subgroups[i][0]

    def state(self) -> dict:
        return {"cursor": self.cursor}

    def restore(self, state: dict) -> None:
        self.cursor = int(state.get("cursor", 0)) % len(self.subgroups)
