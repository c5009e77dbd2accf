"""Algorithm 1 of the paper: flip one subgroup per trial, keep it or revert it on one bit.

Trial i flips every element of subgroup G^j_l (Switch), the order cycling G^1_1 .. G^1_L1,
G^2_1 .. G^2_L2, ... and again. The subgroups come from the layout (the paper's +-30 degree
lattice lines on the hexagonal RIS, rows and columns on a rectangular one, as in Pei et al. 2021,
or a layout file's own groups). With ``controller.resume_order`` the order continues where the last
adaptation stopped instead of restarting at G^1_1.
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
