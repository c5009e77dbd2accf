"""The emulated channel sounder: power readings estimated from noisy samples, as in the lab.

A reading is not the model power. The sounder receives y_i = sqrt(P_BS) h s + n_i for
``samples`` unit symbols s, with n_i ~ CN(0, P_N) (eq. 1), and reports the sample mean of |y_i|^2.
Its expectation is exactly P_UE of eq. (3), and its spread makes the UE's comparisons err when two
configurations differ by less than the estimate's noise, which is how wrong feedback bits arise.

The sum over N samples is drawn exactly, without generating the samples:
sum_i |a + n_i|^2 = |sqrt(N) a + z|^2 + Q with z ~ CN(0, P_N) (the component along the mean) and
Q ~ Gamma(N - 1, P_N) (the rest), both independent of the signal a.

Noise is keyed by (seed, position index, measurement index) and drawn in blocks, so a reading
depends only on what is measured and where, not on how many requests came before: a retransmitted
request, a restarted emulator and the in-process simulator all see the same noise.
"""

from __future__ import annotations

import numpy as np

__all__ = ["EmulatedSounder"]

_BLOCK = 32  # measurements per noise block


class EmulatedSounder:
    def __init__(self, noise_mw: float, samples: int, seed: int) -> None:
        if samples < 1:
            raise ValueError("samples must be >= 1")
        self.noise_mw = float(noise_mw)
        self.samples = int(samples)
        self.seed = int(seed)
        self._cache: dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray]] = {}

    def _block(self, position_index: int, block: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        key = (position_index, block, n)
        hit = self._cache.get(key)
        if hit is None:
            if len(self._cache) > 8:
                self._cache.clear()
            rng = np.random.Generator(np.random.Philox(key=[self.seed, (position_index << 32) | (block << 12) | n]))
            size = (_BLOCK, n)
            z = (rng.standard_normal(size) + 1j * rng.standard_normal(size)) * np.sqrt(self.noise_mw / 2.0)
            q = rng.gamma(self.samples - 1, self.noise_mw, size) if self.samples > 1 else np.zeros(size)
            hit = self._cache[key] = (z, q)
        return hit

    def readings_mw(self, signal_mw: float, position_index: int, measurement_index: int, n: int) -> np.ndarray:
        """``n`` power readings (mW) of a signal of power ``signal_mw`` = P_BS |h|^2."""
        if not (0 <= position_index < 2**32 and 0 <= measurement_index < _BLOCK << 20 and 1 <= n < 4096):
            raise ValueError("position index, measurement index or reading count out of range")
        block, row = divmod(measurement_index, _BLOCK)
        z, q = self._block(position_index, block, n)
        a = np.sqrt(self.samples * max(signal_mw, 0.0))
        return (np.abs(a + z[row]) ** 2 + q[row]) / self.samples

    def readings_dbm(self, signal_mw: float, position_index: int, measurement_index: int, n: int) -> np.ndarray:
        return 10.0 * np.log10(self.readings_mw(signal_mw, position_index, measurement_index, n))
