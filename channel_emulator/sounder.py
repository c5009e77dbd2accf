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

import math

import numpy as np

__all__ = ["EmulatedSounder"]

_BLOCK = 32  # measurements per noise block


class EmulatedSounder:
    """Noisy power readings. ``cache_blocks`` noise blocks are kept (least recently drawn go
    first): the daemon needs the current position's few; the simulator, which revisits every
    position once per scan, keeps a whole scan's so that later scans do not draw them again."""

    def __init__(self, noise_mw: float, samples: int, seed: int, *, cache_blocks: int = 16) -> None:
        if samples < 1:
            raise ValueError("samples must be >= 1")
        self.noise_mw = float(noise_mw)
        self.samples = int(samples)
        self.seed = int(seed)
        self.cache_blocks = max(1, int(cache_blocks))
        self._cache: dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray]] = {}  # about 4 kB a block
        # One generator, re-keyed per block: setting a Philox state is 5x cheaper than making one
        # and gives the same stream as Philox(key=...) (counter 0, empty buffers).
        self._bitgen = np.random.Philox(key=[self.seed, 0])
        self._rng = np.random.Generator(self._bitgen)

    def _block(self, position_index: int, block: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        key = (position_index, block, n)
        hit = self._cache.get(key)
        if hit is None:
            while len(self._cache) >= self.cache_blocks:
                del self._cache[next(iter(self._cache))]  # dicts keep insertion order: oldest first
            # the key converted as Philox(key=[...]) converts it: through np.asarray, so a key
            # beyond int64 goes through float64 and rounds, as it always did
            philox_key = np.asarray([self.seed, (position_index << 32) | (block << 12) | n]).astype(np.uint64)
            self._bitgen.state = {
                "bit_generator": "Philox",
                "state": {"counter": np.zeros(4, np.uint64), "key": philox_key},
                "buffer": np.zeros(4, np.uint64), "buffer_pos": 4, "has_uint32": 0, "uinteger": 0,
            }
            rng = self._rng
            size = (_BLOCK, n)
            z = (rng.standard_normal(size) + 1j * rng.standard_normal(size)) * np.sqrt(self.noise_mw / 2.0)
            q = rng.gamma(self.samples - 1, self.noise_mw, size) if self.samples > 1 else np.zeros(size)
            hit = self._cache[key] = (z, q)
        return hit

    @staticmethod
    def _check(position_index: int, measurement_index: int, n: int) -> None:
        if not (0 <= position_index < 2**32 and 0 <= measurement_index < _BLOCK << 20 and 1 <= n < 4096):
            raise ValueError("position index, measurement index or reading count out of range")

    def readings_mw(self, signal_mw: float, position_index: int, measurement_index: int, n: int) -> np.ndarray:
        """``n`` power readings (mW) of a signal of power ``signal_mw`` = P_BS |h|^2."""
        self._check(position_index, measurement_index, n)
        block, row = divmod(measurement_index, _BLOCK)
        z, q = self._block(position_index, block, n)
        a = np.sqrt(self.samples * max(signal_mw, 0.0))
        return (np.abs(a + z[row]) ** 2 + q[row]) / self.samples

    def readings_dbm(self, signal_mw: float, position_index: int, measurement_index: int, n: int) -> np.ndarray:
        """The readings of ``readings_mw`` in dBm."""
        return np.array(self.readings_dbm_tuple(signal_mw, position_index, measurement_index, n))

    def readings_dbm_tuple(
        self, signal_mw: float, position_index: int, measurement_index: int, n: int
    ) -> tuple[float, ...]:
        """``readings_dbm`` as a tuple of floats, bit for bit (what goes on the wire).

        A handful of readings costs more in numpy's per-call overhead than in arithmetic, so only
        |a + z| stays in numpy (its complex abs is not libm's hypot, and must not change); the
        rest is the same IEEE operations in plain floats: x * x is what numpy's ``** 2`` does, and
        math.log10 is the libm function numpy's float64 log10 calls.
        """
        self._check(position_index, measurement_index, n)
        block, row = divmod(measurement_index, _BLOCK)
        z, q = self._block(position_index, block, n)
        a = math.sqrt(self.samples * max(signal_mw, 0.0))
        s = self.samples
        log10 = math.log10
        return tuple([10.0 * log10((m * m + e) / s) for m, e in zip(np.abs(z[row] + a).tolist(), q[row].tolist())])
