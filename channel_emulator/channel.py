"""The emulated RIS and radio channel at the UE's current position.

Holds the configuration the RIS shows and the channel h it produces at the UE. A new
configuration updates h by the changed elements' terms only (h += sum over changed m of
v_m (Gamma_m,new - Gamma_m,old)), so a subgroup flip costs O(|G^j_l|), not O(M). Used by the
channel-emulator daemon and, in process, by ``ris-testbed simulate``.
"""

from __future__ import annotations

import numpy as np

from ris_core.signal_model import SignalModel

__all__ = ["EmulatedChannel"]


class EmulatedChannel:
    def __init__(self, model: SignalModel, initial_states=None) -> None:
        self.model = model
        self.gamma = model.state_coefficients()  # (M, K), impairments applied
        self._rows = np.arange(model.m)
        self.states = np.zeros(model.m, dtype=np.uint8) if initial_states is None else np.array(initial_states, np.uint8)
        self.position_m = None
        self._v = None
        self.h = 0j
        self.applied = 0  # configurations applied, for counters

    def move(self, position_m, phasors: np.ndarray | None = None) -> None:
        """Put the UE at ``position_m``; ``phasors`` may pass a precomputed v for that position."""
        self.position_m = np.asarray(position_m, dtype=float)
        self._v = self.model.element_phasors(self.position_m)[0] if phasors is None else phasors
        self.h = complex(self._v @ self.gamma[self._rows, self.states])

    def apply(self, states) -> None:
        new = np.asarray(states, dtype=np.uint8)
        if new.shape != self.states.shape:
            raise ValueError(f"configuration has {new.size} states, the RIS {self.states.size}")
        if self._v is not None:
            changed = np.flatnonzero(new != self.states)
            if changed.size:
                self.h += complex(self._v[changed] @ (self.gamma[changed, new[changed]] - self.gamma[changed, self.states[changed]]))
        self.states = new.copy()
        self.applied += 1

    @property
    def signal_mw(self) -> float:
        """P_BS |h|^2: the signal part of eq. (3)."""
        return self.model.bs_power_mw * abs(self.h) ** 2

    @property
    def power_dbm(self) -> float:
        """Noise-free model power P_UE of eq. (3) for the current configuration and position."""
        return float(10.0 * np.log10(self.signal_mw + self.model.noise_mw))
