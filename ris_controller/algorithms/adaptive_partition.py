"""``adaptive_partition``: random-subset flips whose size adapts to the success rate.

Each trial flips a fresh random subset of k elements of the kept configuration; the UE's bit keeps
or reverts it, as in Algorithm 1. This is the partitioning algorithm of feedback-only wavefront
shaping (I. M. Vellekoop and A. P. Mosk, "Phase control algorithms for focusing light through
turbid media", Optics Communications 281(11), 3071-3080, 2008), which toggles a random part of
the modulator per measurement and keeps what raises the target intensity; it tolerates noisy
feedback better than element-by-element scans because every trial changes the signal by a lot.

Here the subset size is not fixed but multi-resolution: it adapts with Rechenberg's 1/5 success
rule (I. Rechenberg, "Evolutionsstrategie", Frommann-Holzboog, 1973). A kept flip multiplies k by
``GROW``, a reverted one by ``GROW ** -0.25``, so k is stationary when one trial in five succeeds:
large random flips while the configuration is poor (right after the UE moved), down to single
elements near a local optimum. Every adaptation starts again from
``controller.partition.initial_fraction`` of the elements, because a trigger means the kept
configuration no longer fits. The subsets come from the controller's seeded generator, so a run is
reproducible for a seed.
"""

from __future__ import annotations

import numpy as np

from .base import Algorithm, AlgorithmContext, switch

GROW = 1.5


class AdaptivePartition(Algorithm):
    name = "adaptive_partition"

    def __init__(self, context: AlgorithmContext, options: dict) -> None:
        super().__init__(context, options)
        frac = float((options.get("partition") or {}).get("initial_fraction", 0.25))
        self.m = context.layout.num_elements
        self.k_max = max(1, self.m // 2)  # flipping more than half is flipping the complement
        self.k_initial = float(min(self.k_max, max(1, round(frac * self.m))))
        self.k = self.k_initial

    def begin(self, kept: np.ndarray) -> None:
        self.k = self.k_initial

    def propose(self, kept: np.ndarray, trial: int):
        k = int(round(self.k))
        which = self.context.rng.choice(self.m, size=k, replace=False)
        # distinct indices select what the boolean mask of them would, without building it
        return switch(kept, which, self.context.num_states), f"P{k}"

    def observe(self, worse: bool) -> None:
        self.k *= GROW ** -0.25 if worse else GROW
        self.k = min(float(self.k_max), max(1.0, self.k))

    def state(self) -> dict:
        return {"k": self.k}

    def restore(self, state: dict) -> None:
        self.k = min(float(self.k_max), max(1.0, float(state.get("k", self.k_initial))))
