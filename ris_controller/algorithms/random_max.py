"""``random_max``: random configurations, the best kept by the single bit.

The feedback-only twin of the paper's Monte Carlo benchmark (``mc`` in ``simulate``): where ``mc``
knows the UE position and picks the best of ``mc_iterations`` random configurations with the model,
this proposes one independent, uniformly random configuration per trial and lets the UE's bit
("worse than the best so far") keep the best measured one. It is the random-max sampling baseline
of the blind-beamforming literature (Ren, Shen et al., "Configuring intelligent reflecting surface
with performance guarantees: blind beamforming", IEEE Trans. Wireless Commun. 22(5), 2023), whose
SNR boost grows only linearly in the number of elements.
"""

from __future__ import annotations

import numpy as np

from .base import Algorithm


class RandomMax(Algorithm):
    name = "random_max"

    def propose(self, kept: np.ndarray, trial: int):
        ctx = self.context
        states = ctx.rng.integers(0, ctx.num_states, ctx.layout.num_elements).astype(np.uint8)
        return states, f"R{trial}"
