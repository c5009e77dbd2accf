"""The emulated RIS and radio channel at the UE's current position.

Holds the configuration the RIS shows and the channel h it produces at the UE. A new
configuration updates h by the changed elements' terms only (h += sum over changed m of
v_m (Gamma_m,new - Gamma_m,old)), so a subgroup flip costs O(|G^j_l|), not O(M). Used by the
channel-emulator daemon and, in process, by ``ris-testbed simulate``.
"""

from __future__ import annotations

import math

import numpy as np

from ris_core.model.signal_model import SignalModel

__all__ = ["EmulatedChannel"]


class EmulatedChannel:
    def __init__(self, model: SignalModel, initial_states=None) -> None:
        self.model = model
        self.gamma = model.state_coefficients()  # (M, K), impairments applied
        m, self.num_states = self.gamma.shape
        self._rows = np.arange(m)
        # Gamma[m, new] - Gamma[m, old] for every (m, new, old), flat at (m K + new) K + old: larger
        # alphabets gather an update's terms with one take.
        self._delta = (self.gamma[:, :, None] - self.gamma[:, None, :]).ravel()
        self._alphabet = bytes(range(self.num_states))  # the valid uint8 states, for bytes.translate
        self.position_m = None
        self._v = None
        self.h = 0j
        self.applied = 0  # configurations applied, for counters
        self.states = np.zeros(m, dtype=np.uint8) if initial_states is None else np.array(initial_states, np.uint8)

    @property
    def states(self) -> np.ndarray:
        """The configuration the RIS shows (alphabet index per element, layout order)."""
        return self._states

    @states.setter
    def states(self, value) -> None:
        self._states = np.array(value, dtype=np.uint8)
        if self.num_states == 2:
            # A 1-bit element can only flip, so keep each element's term for its next flip,
            # Gamma[m, 1 - s] - Gamma[m, s]: an update then gathers from one vector.
            s = self._states.astype(np.intp)
            self._flip = self.gamma[self._rows, 1 - s] - self.gamma[self._rows, s]

    def move(self, position_m, phasors: np.ndarray | None = None) -> None:
        """Put the UE at ``position_m``; ``phasors`` may pass a precomputed v for that position."""
        self.position_m = np.asarray(position_m, dtype=float)
        self._v = self.model.element_phasors(self.position_m)[0] if phasors is None else phasors
        self.h = complex(self._v @ self.gamma[self._rows, self._states])

    def apply(self, states) -> None:
        """Show configuration ``states``; h changes by the changed elements' terms only."""
        new = np.asarray(states, dtype=np.uint8)
        old = self._states
        if new.shape != old.shape:
            raise ValueError(f"configuration has {new.size} states, the RIS {old.size}")
        if new.tobytes().translate(None, self._alphabet):  # what is left is not a state (C speed)
            raise IndexError(f"state {int(new.max())} outside the alphabet of {self.num_states}")
        changed = (new != old).nonzero()[0]
        if changed.size:
            k = self.num_states
            if k == 2:
                terms = self._flip[changed]
                self._flip[changed] = -terms  # the other subtraction, exactly: a - b == -(b - a)
            else:
                terms = self._delta.take((changed * k + new[changed]) * k + old[changed])
            if self._v is not None:
                # The same values in the same order as v[c] @ (Gamma[c, new] - Gamma[c, old]), one
                # BLAS dot, so h is bit for bit what the direct form gives.
                self.h += complex(self._v[changed].dot(terms))
        # a read-only array that owns its data (a decoded message's) cannot change under us
        self._states = new if not new.flags.writeable and new.base is None else new.copy()
        self.applied += 1

    @property
    def signal_mw(self) -> float:
        """P_BS |h|^2: the signal part of eq. (3)."""
        return self.model.bs_power_mw * abs(self.h) ** 2

    @property
    def power_dbm(self) -> float:
        """Noise-free model power P_UE of eq. (3) for the current configuration and position."""
        # math.log10 and numpy's float64 log10 are both libm's (tests/test_simperf.py checks it)
        return 10.0 * math.log10(self.signal_mw + self.model.noise_mw)
