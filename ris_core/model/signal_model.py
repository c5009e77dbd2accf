"""The paper's signal model, eqs. (1)-(3), vectorised over UE positions and RIS configurations.

    h = sqrt(G_BS G_UE) d_y d_z / (4 pi) * sum_m Gamma_m sqrt(F_m) exp(-j 2 pi (|a-u_m| + |b-u_m|) / lambda)
                                                    / (|a-u_m| |b-u_m|)                           (2)
    P_UE = P_BS |h|^2 + P_N                                                                        (3)

with the combined pattern F_m = F_BS(theta_BS,m) F_el(theta_a,m) F_el(theta_b,m) F_UE(eps_m) and
F(theta) = max(cos theta, 0)^q (see ``element_phasors``).

The model is written as h = sum_m v_m(b) Gamma_m: ``element_phasors`` gives v (N positions x M
elements) once per position, so any number of configurations costs one matrix product, and the
change of one flip is the flipped elements' terms only.

It lives in ``ris_core`` rather than in the emulator because the controller's position-free
algorithms that know the scenario (the codebook) evaluate the same physics, and the daemons share
only ``ris_core``. The emulator instantiates it with the true impairments; a controller
instantiates it with what it believes.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ris_core.errors import ConfigError
from ris_core.model.layout import Layout, load_layout

__all__ = ["SignalModel", "Impairments", "ScanPhasors", "layout_from_config", "db_to_lin", "lin_to_db", "C0_M_S"]

C0_M_S = 299_792_458.0


def db_to_lin(db):
    return 10.0 ** (np.asarray(db, dtype=float) / 10.0)


def lin_to_db(lin):
    with np.errstate(divide="ignore"):
        return 10.0 * np.log10(np.asarray(lin, dtype=float))


def _cos_pattern(cos_theta: np.ndarray, q: float) -> np.ndarray:
    """F(theta) = max(cos theta, 0)^q; q = 0 is isotropic (including behind, by convention)."""
    if q == 0:
        return np.ones_like(cos_theta)
    return np.maximum(cos_theta, 0.0) ** q


@dataclass(frozen=True)
class Impairments:
    """Per-element hardware errors, drawn once from a seed.

    ``gain[m]`` multiplies every state of element m (amplitude and phase error); ``stuck[m]`` is the
    alphabet index a failed element shows whatever it is told, or -1.
    """

    gain: np.ndarray  # (M,) complex
    stuck: np.ndarray  # (M,) int, -1 = working

    @classmethod
    def none(cls, m: int) -> "Impairments":
        return cls(np.ones(m, dtype=complex), np.full(m, -1, dtype=np.int64))

    @classmethod
    def draw(cls, m: int, k: int, amplitude_std_db: float, phase_std_deg: float, failed_share: float, seed: int):
        rng = np.random.default_rng([seed, 0x1A9A])
        amp_db = rng.normal(0.0, amplitude_std_db, m) if amplitude_std_db > 0 else np.zeros(m)
        phase = np.radians(rng.normal(0.0, phase_std_deg, m)) if phase_std_deg > 0 else np.zeros(m)
        stuck = np.full(m, -1, dtype=np.int64)
        n_failed = int(round(failed_share * m))
        if n_failed:
            which = rng.choice(m, size=n_failed, replace=False)
            stuck[which] = rng.integers(0, k, size=n_failed)
        return cls(10.0 ** (amp_db / 20.0) * np.exp(1j * phase), stuck)

    @property
    def any(self) -> bool:
        return bool(np.any(self.stuck >= 0) or np.any(self.gain != 1))


def layout_from_config(cfg: Mapping) -> Layout:
    """The RIS layout named in the config; a layout file path is relative to the config file."""
    ris = cfg["scenario"]["ris"]
    name = ris["layout"]
    if Path(name).suffix.lower() in (".yaml", ".yml", ".csv") and not Path(name).is_absolute():
        src = cfg.get("_source")
        if src and not src.startswith("<"):
            name = str(Path(src).parent / name)
    try:
        return load_layout(name, element_spacing_m=ris["element_spacing_m"])
    except ConfigError as exc:
        raise ConfigError(f"{cfg.get('_source', '<config>')}: scenario.ris.layout: {exc}") from None


class SignalModel:
    """Received power of eq. (3) for a layout, a scenario and (optionally) impairments."""

    def __init__(
        self,
        layout: Layout,
        *,
        frequency_hz: float,
        bs_position_m,
        bs_aim_m,
        bs_power_dbm: float,
        bs_gain_db: float,
        ue_gain_db: float,
        ue_pattern_q: float,
        element_size_m,
        element_pattern_q: float,
        alphabet: np.ndarray,
        off_state: complex,
        noise_dbm: float,
        impairments: Impairments | None = None,
    ) -> None:
        self.layout = layout
        self.positions_m = np.asarray(layout.positions_m, dtype=float)
        self.m = len(self.positions_m)
        self.wavelength_m = C0_M_S / frequency_hz
        self.bs_position_m = np.asarray(bs_position_m, dtype=float)
        self.bs_aim_m = np.asarray(bs_aim_m, dtype=float)
        self.bs_power_mw = float(db_to_lin(bs_power_dbm))
        g_bs = float(db_to_lin(bs_gain_db))
        self.q_bs = g_bs / 2.0 - 1.0  # a cos^q pattern has directivity 2 (q + 1)
        self.ue_pattern_q = float(ue_pattern_q)
        self.element_pattern_q = float(element_pattern_q)
        dy, dz = element_size_m
        self.scale = np.sqrt(g_bs * float(db_to_lin(ue_gain_db))) * dy * dz / (4.0 * np.pi)
        self.alphabet = np.asarray(alphabet, dtype=complex)
        self.off_state = complex(off_state)
        self.noise_mw = float(db_to_lin(noise_dbm))
        self.noise_dbm = float(noise_dbm)
        self.impairments = impairments or Impairments.none(self.m)
        self._bs_side = self._bs_terms()

    @classmethod
    def from_config(
        cls,
        cfg: Mapping,
        *,
        layout: Layout | None = None,
        with_impairments: bool = True,
        bs_offset_m=None,
    ) -> "SignalModel":
        """The model of a validated config. ``with_impairments=False`` and ``bs_offset_m`` give the
        model a controller believes in (it does not know the RIS's faults, and may misplace the BS)."""
        sc = cfg["scenario"]
        ris = sc["ris"]
        layout = layout or layout_from_config(cfg)
        alphabet = np.array([_coef(a) for a in ris["alphabet"]])
        imp = sc["impairments"]
        impairments = None
        if with_impairments:
            impairments = Impairments.draw(
                layout.num_elements, len(alphabet), imp["amplitude_std_db"], imp["phase_std_deg"],
                imp["failed_elements"], imp["seed"],
            )
        bs = np.asarray(sc["bs"]["position_m"], dtype=float)
        if bs_offset_m is not None:
            bs = bs + np.asarray(bs_offset_m, dtype=float)
        return cls(
            layout,
            frequency_hz=sc["frequency_hz"],
            bs_position_m=bs,
            bs_aim_m=sc["bs"]["aim_m"],
            bs_power_dbm=sc["bs"]["power_dbm"],
            bs_gain_db=sc["bs"]["gain_db"],
            ue_gain_db=sc["ue"]["gain_db"],
            ue_pattern_q=sc["ue"]["pattern_q"],
            element_size_m=ris["element_size_m"],
            element_pattern_q=ris["element_pattern_q"],
            alphabet=alphabet,
            off_state=_coef(ris["off_state"]),
            noise_dbm=sc["noise_dbm"],
            impairments=impairments,
        )

    # --- geometry --------------------------------------------------------------------------------

    def _bs_terms(self) -> tuple[np.ndarray, np.ndarray]:
        """Distance |a - u_m| and the position-independent part of sqrt(F_m) on the BS side."""
        to_bs = self.bs_position_m - self.positions_m  # u_m -> a
        d_a = np.linalg.norm(to_bs, axis=1)
        f_el_a = _cos_pattern(to_bs[:, 0] / d_a, self.element_pattern_q)  # RIS normal is +x
        boresight = self.bs_aim_m - self.bs_position_m
        norm = np.linalg.norm(boresight)
        if norm == 0:
            raise ValueError("bs.aim_m must differ from bs.position_m")
        to_el = -to_bs
        cos_bs = (to_el @ boresight) / (d_a * norm)
        f_bs = _cos_pattern(cos_bs, self.q_bs)
        return d_a, np.sqrt(f_bs * f_el_a)

    def element_phasors(self, ue_positions_m) -> np.ndarray:
        """v[n, m] such that h(b_n) = sum_m v[n, m] Gamma_m (without impairments), shape (N, M)."""
        b = np.atleast_2d(np.asarray(ue_positions_m, dtype=float))
        d_a, sqrt_f_bs = self._bs_side
        to_ue = b[:, None, :] - self.positions_m[None, :, :]  # u_m -> b, (N, M, 3)
        d_b = np.sqrt(np.einsum("nmk,nmk->nm", to_ue, to_ue))
        f_el_b = _cos_pattern(to_ue[..., 0] / d_b, self.element_pattern_q)
        # elevation of u_m seen from the UE: sin(eps) = (u_m - b)_z / |u_m - b|
        cos_eps = np.sqrt(np.maximum(0.0, 1.0 - (to_ue[..., 2] / d_b) ** 2))
        f_ue = _cos_pattern(cos_eps, self.ue_pattern_q)
        amp = self.scale * sqrt_f_bs[None, :] * np.sqrt(f_el_b * f_ue) / (d_a[None, :] * d_b)
        return amp * np.exp(-2j * np.pi * (d_a[None, :] + d_b) / self.wavelength_m)

    # --- reflection coefficients -----------------------------------------------------------------

    def coefficients(self, states) -> np.ndarray:
        """Gamma for configurations of alphabet indices, (K, M) -> (K, M) complex, impairments applied."""
        s = np.atleast_2d(np.asarray(states))
        if s.shape[-1] != self.m:
            raise ValueError(f"a configuration has {self.m} states, got {s.shape[-1]}")
        stuck = self.impairments.stuck
        if np.any(stuck >= 0):
            s = np.where(stuck >= 0, stuck, s)
        return self.alphabet[s] * self.impairments.gain

    def state_coefficients(self) -> np.ndarray:
        """Gamma of every element in every state, (M, K), impairments applied (failed elements
        show their stuck state whatever they are told)."""
        g = np.broadcast_to(self.alphabet, (self.m, len(self.alphabet))).copy()
        stuck = self.impairments.stuck
        failed = stuck >= 0
        g[failed] = self.alphabet[stuck[failed]][:, None]
        return g * self.impairments.gain[:, None]

    def off_coefficients(self) -> np.ndarray:
        """Gamma of a powered-off RIS: every element reflects ``off_state`` (no impairments, since
        the control circuit that fails or errs is not driving it)."""
        return np.full(self.m, self.off_state, dtype=complex)

    # --- power -------------------------------------------------------------------------------------

    def channel(self, ue_positions_m, states=None, *, coefficients=None, phasors=None) -> np.ndarray:
        """h for N positions x K configurations, shape (N, K)."""
        v = self.element_phasors(ue_positions_m) if phasors is None else phasors
        g = self.coefficients(states) if coefficients is None else np.atleast_2d(coefficients)
        return v @ g.T

    def power_mw(self, ue_positions_m=None, states=None, *, coefficients=None, phasors=None) -> np.ndarray:
        """P_UE of eq. (3) in mW, shape (N, K)."""
        h = self.channel(ue_positions_m, states, coefficients=coefficients, phasors=phasors)
        return self.bs_power_mw * np.abs(h) ** 2 + self.noise_mw

    def power_dbm(self, ue_positions_m=None, states=None, *, coefficients=None, phasors=None) -> np.ndarray:
        """P_UE of eq. (3) in dBm, shape (N, K): the noise-free model power."""
        return lin_to_db(self.power_mw(ue_positions_m, states, coefficients=coefficients, phasors=phasors))

    def signal_mw_from_h(self, h) -> np.ndarray:
        return self.bs_power_mw * np.abs(h) ** 2


def _coef(entry: Mapping) -> complex:
    return entry["amplitude"] * np.exp(1j * np.radians(entry["phase_deg"]))


# Memory of a scan's phasors (complex128, positions x elements). Up to WHOLE_MAX_BYTES the whole
# matrix is kept (filled block by block, so the geometry's temporaries stay one block's); above,
# only the block in use is: a 16,384-element RIS over 1,380 positions would need 362 MB for the
# matrix alone and about six times that while computing it at once.
WHOLE_MAX_BYTES = 128 * 2**20
BLOCK_BYTES = 16 * 2**20


class ScanPhasors:
    """The element phasors v (N positions x M elements) of a scan, kept whole or in blocks.

    ``element_phasors`` treats every position on its own, so the values are the same bit for bit
    whatever the blocks. ``rows(lo, hi)`` and ``[i]`` give positions in scan order (the closed loop
    walks them in order, so the block in use is kept); ``blocks()`` yields ``(lo, hi, v)`` with at
    least ``block_rows`` rows each, every ``lo`` a multiple of ``align`` (the last block takes the
    remainder): give ``align`` the row blocks of a computation done per block (the optimum's) and
    its values do not depend on these blocks either.
    """

    def __init__(self, model: SignalModel, positions_m, *, align: int = 1, min_rows: int = 2,
                 whole_max_bytes: int | None = None, block_bytes: int | None = None) -> None:
        self.model = model
        self.positions_m = np.atleast_2d(np.asarray(positions_m, dtype=float))
        self.n, self.m = len(self.positions_m), model.m
        row_bytes = 16 * max(self.m, 1)
        whole_max = WHOLE_MAX_BYTES if whole_max_bytes is None else whole_max_bytes
        rows = max(1, (BLOCK_BYTES if block_bytes is None else block_bytes) // row_bytes, min_rows)
        align = max(1, int(align))
        rows = max(align, rows // align * align)
        self.block_rows = min(rows, self.n) if self.n else 1
        self._lo, self._hi, self._block = 0, 0, np.empty((0, self.m), dtype=complex)
        self.whole: np.ndarray | None = None
        if self.n * row_bytes <= whole_max or self.block_rows >= self.n:
            self.whole = np.empty((self.n, self.m), dtype=complex)
            for lo, hi in self._bounds():
                self.whole[lo:hi] = model.element_phasors(self.positions_m[lo:hi])

    def __len__(self) -> int:
        return self.n

    @property
    def shape(self) -> tuple[int, int]:
        return (self.n, self.m)

    def _bounds(self):
        r = self.block_rows
        starts = list(range(0, self.n, r))
        if len(starts) > 1 and self.n - starts[-1] < r:
            starts.pop()  # the remainder joins the last block: no block smaller than block_rows
        for i, lo in enumerate(starts):
            yield lo, (starts[i + 1] if i + 1 < len(starts) else self.n)

    def blocks(self):
        for lo, hi in self._bounds():
            yield lo, hi, self.rows(lo, hi)

    def rows(self, lo: int, hi: int) -> np.ndarray:
        if self.whole is not None:
            return self.whole[lo:hi]
        if not (self._lo <= lo and hi <= self._hi):
            if hi - lo > self.block_rows:  # wider than a block: computed for this call only
                return self.model.element_phasors(self.positions_m[lo:hi])
            self._block = None  # release the old block before computing the next
            self._lo, self._hi = lo, min(self.n, lo + self.block_rows)
            self._block = self.model.element_phasors(self.positions_m[self._lo:self._hi])
        return self._block[lo - self._lo : hi - self._lo]

    def __getitem__(self, i: int) -> np.ndarray:
        i = int(i)
        if not 0 <= i < self.n:
            raise IndexError(f"position {i} of {self.n}")
        if self.whole is not None:
            return self.whole[i]
        return self.rows(i, i + 1)[0]

