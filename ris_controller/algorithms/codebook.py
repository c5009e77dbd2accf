"""``codebook``: a tournament over exact-optimum configurations for candidate UE positions.

The controller knows the RIS layout, the alphabet and where the BS stands (the config's scenario,
optionally misplaced by ``controller.bs_offset_m``); it never learns the UE position and does not
know the RIS's hardware impairments. Offline it computes, with that belief and the exact optimum of
``ris_core.model.optimum``, the best configuration for every candidate UE position of a grid over a
region (default: the scan area +- ``margin_m``). On a trigger it runs a single-bit tournament over
these codewords (each trial: is the candidate worse than the champion?) and spends the trials left
refining the champion with flips, Algorithm 1 style.

Why a polar grid. For this geometry the 1-bit optimum depends on the direction of the UE seen
from the RIS and hardly on its range (measured on the default scenario: a codeword designed for the
right direction at 0.7x or 2x the range loses a median 0.02-0.03 dB; 1 deg off in azimuth loses
0.11 dB, 2 deg 0.50 dB, 4 deg 1.9 dB, elevation alike). So the candidates are directions on an
``angle_step_deg`` grid of azimuth (from the RIS normal +x towards +y) and elevation spanning the
region, at ``range_points`` ranges spaced geometrically over it. Defaults: 1 deg, 4 ranges; on the
paper's scan +- 5 cm (azimuth -10..74 deg, elevation -10..10 deg, range 0.29..1.36 m) that is
85 x 21 x 4 = 7140 codewords, 0.9 MB in memory as uint8 states (M bytes each), about 54 kB on
disk (one bit per element, compressed), built in about 0.2 s, then read from the cache.

The tournament, coarse to fine, in codeword index space (range r, azimuth a, elevation e):

1. coarse azimuth pass: every ``coarse_step_deg`` of azimuth at the remembered elevation and range
   (the scan plane and the middle range at first), nearest to the remembered direction first. A
   codeword 3 deg off loses about 1 dB and one 5 deg off about 3 dB, so a 6 deg pass always has a
   codeword on the main lobe. The pass covers all azimuths rather than a window around the memory
   because a 1-bit amplitude pattern also focuses on a mirror direction (the conjugate image of a
   binary grating, about the specular direction), so a far codeword may serve the UE as well.
2. pattern search around the champion's index, per axis with halving steps: azimuth, elevation,
   range, then the azimuth-elevation diagonals. A step that wins moves the centre and is tried
   again; a step that loses both ways is halved.
3. the trials left flip elements of the champion: ``marginal`` flips single elements in order of
   how close the model puts them to the optimum's decision boundary (those a phase error most
   likely put on the wrong side, see ``ris_core.model.optimum``; for K > 2 states an element moves to
   the runner-up state across its nearest breakpoint, ``_marginal_moves``), ``subgroups`` cycles
   Algorithm 1's subgroups, ``none`` stops early.

Across adaptations it remembers the champion's index (the UE moves 2 cm between positions, so the
next direction is near): the next coarse pass is aligned to it, starts next to it and uses its
elevation and range, which matters when the budget is too small for the whole pass. The memory is
the algorithm's ``state()``, so it survives a controller restart.

The codebook is keyed by a hash of the scenario parts the optimum depends on (layout geometry,
wavelength, believed BS position and aim, the pattern exponents, alphabet, grid): parameters that
only scale h (powers, gains, noise, element size) do not change it. It is memoised in the process
and kept as ``codebook-<key>.npz`` in ``controller.codebook.cache_dir`` (default
``$RIS_TESTBED_CACHE`` or ``~/.cache/ris-testbed``).

Related work: a position codebook searched coarse to fine is the idea of the fast iterative
configuration of Guglielmi and Tomasin ("Fast iterative configuration of reconfigurable
intelligent surfaces in mmWave systems", arXiv:2403.12994, 2024), who refine an angular grid
around the best point; here the refinement uses only the UE's single comparison bit.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from collections.abc import Generator, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ris_core.errors import ConfigError
from ris_core.log import get_logger
from ris_core.model.optimum import block_rows, optimum_states
from ris_core.model.signal_model import SignalModel

from .base import Algorithm, AlgorithmContext, switch

__all__ = [
    "CodebookAlgorithm", "Codebook", "CodebookGrid", "codebook_grid", "codebook_array_needs", "codebook_key",
    "load_codebook",
    "build_states", "clear_memo", "default_cache_dir",
]

log = get_logger("codebook")

CODEBOOK_VERSION = 2  # bump when the construction changes: old cache files are then ignored
# (2: codewords of alphabets with K > 2 states are the exact optimum, no longer a 64-phase sweep)
_CHUNK = 1024  # candidate positions per optimum batch, at most
_CHUNK_BYTES = 16 * 2**20  # and at most this much phasor matrix (x ~6 while it is computed)
_MEMO: dict[str, "Codebook"] = {}
_MEMO_MAX = 4


# --- the grid of candidate positions -----------------------------------------------------------------


@dataclass(frozen=True)
class CodebookGrid:
    """Candidate UE positions: ranges x azimuths x elevations (spherical, RIS at the origin)."""

    ranges_m: np.ndarray
    azimuths_deg: np.ndarray
    elevations_deg: np.ndarray

    @property
    def shape(self) -> tuple[int, int, int]:
        return len(self.ranges_m), len(self.azimuths_deg), len(self.elevations_deg)

    @property
    def size(self) -> int:
        r, a, e = self.shape
        return r * a * e

    def positions_m(self, index=None) -> np.ndarray:
        """Cartesian positions (N, 3) of all candidates in C order of (r, a, e), or of ``index``."""
        r, a, e = np.meshgrid(self.ranges_m, np.radians(self.azimuths_deg), np.radians(self.elevations_deg), indexing="ij")
        if index is not None:
            r, a, e = r[index], a[index], e[index]
        pos = np.stack([r * np.cos(e) * np.cos(a), r * np.cos(e) * np.sin(a), r * np.sin(e)], axis=-1)
        return pos.reshape(-1, 3)

    def describe(self) -> dict:
        return {
            "ranges_m": [round(float(v), 6) for v in self.ranges_m],
            "azimuths_deg": [round(float(v), 6) for v in self.azimuths_deg],
            "elevations_deg": [round(float(v), 6) for v in self.elevations_deg],
        }


def _scan_box(cfg: Mapping, margin_m: float) -> np.ndarray:
    scan = cfg["scan"]
    lo = np.asarray(scan["origin_m"], dtype=float)
    span = np.array([scan["step_m"] * (scan["points"][0] - 1), scan["step_m"] * (scan["points"][1] - 1), 0.0])
    return np.stack([lo - margin_m, lo + span + margin_m], axis=1)  # (3, 2)


def _aligned(lo: float, hi: float, step: float) -> np.ndarray:
    """Multiples of ``step`` covering [lo, hi], so the grid (and the cache key) is stable."""
    k0, k1 = math.floor(lo / step + 1e-9), math.ceil(hi / step - 1e-9)
    return np.round(step * np.arange(k0, k1 + 1), 9)


def codebook_grid(cfg: Mapping) -> CodebookGrid:
    """The candidate grid of a validated config (``controller.codebook``)."""
    opts = cfg["controller"]["codebook"]
    region = opts["region_m"]
    if region:
        if len(region) != 3 or any(lo > hi for lo, hi in region):
            raise ConfigError("controller.codebook.region_m: must be [[x0, x1], [y0, y1], [z0, z1]] with x0 <= x1 ...")
        box = np.asarray(region, dtype=float)
    else:
        box = _scan_box(cfg, opts["margin_m"])
    if box[0, 0] <= 0:
        raise ConfigError("controller.codebook: the candidate region must lie in front of the RIS (x > 0)")
    # the region's angular and range extent, from a dense sampling of the box (edges included)
    axes = [np.linspace(lo, hi, 9) for lo, hi in box]
    p = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    r = np.linalg.norm(p, axis=1)
    az = np.degrees(np.arctan2(p[:, 1], p[:, 0]))
    el = np.degrees(np.arcsin(p[:, 2] / r))
    step = opts["angle_step_deg"]
    n_r = opts["range_points"]
    ranges = np.geomspace(r.min(), r.max(), n_r) if n_r > 1 else np.array([math.sqrt(r.min() * r.max())])
    return CodebookGrid(np.round(ranges, 9), _aligned(az.min(), az.max(), step), _aligned(el.min(), el.max(), step))


def codebook_array_needs(cfg: Mapping) -> dict[str, int]:
    """The bytes of the codebook's largest array (the candidates' phasors), for the memory bound
    every start check applies (``limits.max_array_bytes``); nothing without the codebook."""
    if "codebook" not in cfg["controller"]["algorithm"]:
        return {}
    from ris_core.model.signal_model import layout_from_config

    elements = layout_from_config(cfg).num_elements
    return {"controller.codebook.angle_step_deg": codebook_grid(cfg).size * elements * 16}


# --- construction ------------------------------------------------------------------------------------


def build_states(model: SignalModel, grid: CodebookGrid) -> np.ndarray:
    """The best configuration of ``model`` for every candidate of ``grid``, (R, A, E, M) uint8."""
    gamma = model.state_coefficients()
    pos = grid.positions_m()
    out = np.empty((len(pos), model.m), dtype=np.uint8)
    # Fewer candidates per batch for a large RIS (1024 x 16,384 elements needed GBs), in multiples
    # of the optimum's own blocks: each block is computed alone, so the codewords are the same.
    align = block_rows(len(pos), gamma)
    chunk = max(align, min(_CHUNK, _CHUNK_BYTES // (16 * model.m)) // align * align)
    for lo in range(0, len(pos), chunk):
        out[lo : lo + chunk], _ = optimum_states(model.element_phasors(pos[lo : lo + chunk]), gamma)
    return out.reshape(*grid.shape, model.m)


def belief_model(cfg: Mapping, layout) -> SignalModel:
    """The model the controller believes in: no impairments, the BS moved by ``bs_offset_m``."""
    return SignalModel.from_config(
        cfg, layout=layout, with_impairments=False, bs_offset_m=cfg["controller"]["bs_offset_m"]
    )


def codebook_key(model: SignalModel, grid: CodebookGrid) -> str:
    """Hash of everything the codewords depend on; scale-only parameters are left out on purpose."""
    parts = {
        "version": CODEBOOK_VERSION,
        "elements_m": np.round(model.positions_m, 9).tolist(),
        "wavelength_m": round(model.wavelength_m, 12),
        "bs_position_m": np.round(model.bs_position_m, 9).tolist(),
        "bs_aim_m": np.round(model.bs_aim_m, 9).tolist(),
        "q_bs": round(model.q_bs, 9),
        "q_element": model.element_pattern_q,
        "q_ue": model.ue_pattern_q,
        "alphabet": [[round(c.real, 12), round(c.imag, 12)] for c in model.alphabet],
        "grid": grid.describe(),
    }
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()


@dataclass
class Codebook:
    """Codewords ``states[r, a, e]`` of a grid, and where they came from (``source``)."""

    grid: CodebookGrid
    states: np.ndarray  # (R, A, E, M) uint8
    key: str
    source: str = "built"  # built | disk | memory

    @property
    def nbytes(self) -> int:
        return int(self.states.nbytes)


def default_cache_dir() -> Path:
    env = os.environ.get("RIS_TESTBED_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "ris-testbed"


def _cache_file(cache_dir: Path, key: str) -> Path:
    return cache_dir / f"codebook-{key[:24]}.npz"


def _read(path: Path, key: str, grid: CodebookGrid, m: int) -> np.ndarray | None:
    """The cached states, or None if the file is missing, for another key, or damaged."""
    try:
        with np.load(path, allow_pickle=False) as f:
            if str(f["key"]) != key:
                return None
            states = np.unpackbits(f["packed"], axis=-1, count=m) if "packed" in f else f["states"]
            return states.reshape(*grid.shape, m).astype(np.uint8)
    except FileNotFoundError:
        return None
    except Exception as exc:  # noqa: BLE001 - a damaged cache (bad zip, wrong shape) is rebuilt
        log.warning("codebook_cache_unreadable", path=str(path), error=str(exc))
        return None


def _write(path: Path, key: str, states: np.ndarray, num_states: int) -> None:
    """Atomically (temporary file + rename), so a crash never leaves a half-written cache."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".codebook-", suffix=".npz")
    try:
        with os.fdopen(fd, "wb") as f:
            if num_states == 2:  # one bit per element
                np.savez_compressed(f, key=np.array(key), packed=np.packbits(states, axis=-1))
            else:
                np.savez_compressed(f, key=np.array(key), states=states)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_codebook(cfg: Mapping, layout, *, cache_dir: Path | None = None, disk: bool | None = None) -> Codebook:
    """The codebook of a validated config: memoised, else read from the disk cache, else built
    (and written to the cache). ``cache_dir``/``disk`` override ``controller.codebook``."""
    opts = cfg["controller"]["codebook"]
    model = belief_model(cfg, layout)
    grid = codebook_grid(cfg)
    key = codebook_key(model, grid)
    hit = _MEMO.get(key)
    if hit is not None:
        return Codebook(hit.grid, hit.states, key, "memory")
    use_disk = opts["disk_cache"] if disk is None else disk
    where = Path(cache_dir) if cache_dir is not None else (Path(opts["cache_dir"]) if opts["cache_dir"] else default_cache_dir())
    path = _cache_file(where, key)
    states = _read(path, key, grid, model.m) if use_disk else None
    source = "disk"
    if states is None:
        states = build_states(model, grid)
        source = "built"
        if use_disk:
            try:
                _write(path, key, states, len(model.alphabet))
            except OSError as exc:  # a read-only home must not stop the controller
                log.warning("codebook_cache_not_written", path=str(path), error=str(exc))
    states.setflags(write=False)  # shared between controllers of the process
    while len(_MEMO) >= _MEMO_MAX:
        _MEMO.pop(next(iter(_MEMO)))
    _MEMO[key] = Codebook(grid, states, key, source)
    return Codebook(grid, states, key, source)


def clear_memo() -> None:
    """Forget the codebooks memoised in this process (tests)."""
    _MEMO.clear()


# --- the algorithm -------------------------------------------------------------------------------------


Index = tuple[int, int, int]


class CodebookAlgorithm(Algorithm):
    """Single-bit tournament over a position codebook, then refinement flips (module docstring)."""

    name = "codebook"

    def __init__(self, context: AlgorithmContext, options: dict) -> None:
        super().__init__(context, options)
        cfg = context.config
        if not cfg:
            raise ConfigError("codebook: needs the scenario (AlgorithmContext.config)")
        self.codebook = load_codebook(cfg, context.layout)
        self.opts = cfg["controller"]["codebook"]
        self.grid = self.codebook.grid
        self.shape = self.grid.shape
        self.model = belief_model(cfg, context.layout)
        step = self.opts["angle_step_deg"]
        self.coarse = max(1, round(self.opts["coarse_step_deg"] / step))
        self.subgroups = context.layout.subgroup_masks()
        self.refine = self.opts["refine"]
        if self.refine == "subgroups" and not self.subgroups:
            raise ConfigError("controller.codebook.refine: subgroups needs a layout with group sets")
        # memory across adaptations: the last champion's codeword (start: scan plane, middle range)
        e0 = int(np.argmin(np.abs(self.grid.elevations_deg - self._scan_elevation(cfg))))
        a0 = int(np.argmin(np.abs(self.grid.azimuths_deg - np.median(self.grid.azimuths_deg))))
        self.default_center: Index = (self.shape[0] // 2, a0, e0)
        self.center: Index | None = None
        self._plan: Generator | None = None
        self._started = False
        self._bit = False
        self.last_index: Index | None = None  # codeword of the last proposal (None: a flip)
        self.champion_index: Index | None = None
        self._labels: dict[Index, str] = {}

    @staticmethod
    def _scan_elevation(cfg: Mapping) -> float:
        z = cfg["scan"]["origin_m"][2]
        x = cfg["scan"]["origin_m"][0]
        return math.degrees(math.atan2(z, x))

    # --- the Algorithm interface -------------------------------------------------------------------

    def begin(self, kept: np.ndarray) -> None:
        self.champion_index = None  # the kept configuration is not (known to be) a codeword
        self._plan = self._tournament(kept.copy())
        self._started = False

    def propose(self, kept: np.ndarray, trial: int):
        if self._plan is None:
            self.begin(kept)
        assert self._plan is not None
        try:
            item = self._plan.send(None if not self._started else (not self._bit))
        except StopIteration:
            self._plan = None
            return None
        self._started = True
        states, label, index = item
        self.last_index = index
        return states, label

    def observe(self, worse: bool) -> None:
        self._bit = worse
        if not worse and self.last_index is not None:
            self.champion_index = self.last_index
            self.center = self.last_index  # remembered for the next adaptation

    def state(self) -> dict:
        return {"center": list(self.center) if self.center is not None else None, "key": self.codebook.key[:16]}

    def restore(self, state: dict) -> None:
        c = state.get("center")
        if c is not None and state.get("key") == self.codebook.key[:16] and self._valid(tuple(c)):
            self.center = tuple(int(v) for v in c)

    # --- the plan --------------------------------------------------------------------------------------

    def _valid(self, idx) -> bool:
        return len(idx) == 3 and all(0 <= i < n for i, n in zip(idx, self.shape))

    def _label(self, idx: Index) -> str:
        label = self._labels.get(idx)
        if label is None:  # formatting numpy floats costs more than a trial's arithmetic: once each
            r, a, e = idx
            label = self._labels[idx] = (f"cw r{self.grid.ranges_m[r]:.2f} az{self.grid.azimuths_deg[a]:+.0f}"
                                         f" el{self.grid.elevations_deg[e]:+.0f}")
        return label

    def _tournament(self, kept: np.ndarray) -> Generator:
        """Yields (states, label, codeword index or None), receives True when the candidate won."""
        champion = kept  # the configuration the core keeps (ours to track: the core passes it too)
        seen: set[bytes] = {champion.tobytes()}
        center = self.center or self.default_center
        self.champion_index = None

        def play(idx: Index):
            """Try codeword ``idx`` unless it is out of range or its states were tried already."""
            nonlocal champion
            if not self._valid(idx):
                return False
            states = self.codebook.states[idx]
            key = states.tobytes()
            if key in seen:
                return False
            seen.add(key)
            won = yield states.copy(), self._label(idx), idx
            if won:
                champion = states.copy()
            return bool(won)

        # 1. coarse azimuth pass, nearest to the remembered direction first
        r0, a0, e0 = center
        n_az = self.shape[1]
        coarse = sorted(range(a0 % self.coarse, n_az, self.coarse), key=lambda a: (abs(a - a0), a))
        for a in coarse:
            yield from play((r0, a, e0))
        # 2. pattern search from the champion codeword (or the remembered one if nothing won)
        steps_az = _halving(self.coarse // 2)
        steps_el = _halving(max(1, min(self.coarse // 2, self.shape[2] // 4)))
        steps_r = _halving(max(1, self.shape[0] // 2))
        for axis, steps in ((1, steps_az), (2, steps_el), (0, steps_r), (1, [1]), (2, [1])):
            for step in steps:
                yield from self._axis_search(play, axis, step, center)
        for da, de in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
            base = self.champion_index or center
            yield from play((base[0], base[1] + da, base[2] + de))
        # 3. refinement flips of the champion
        base = self.champion_index or center
        if self.refine == "none":
            return
        k = self.context.num_states
        if self.refine == "marginal" and k > 2:
            yield from self._refine_k_states(base, champion)
            return
        flips = self._marginal_masks(base) if self.refine == "marginal" else list(self.subgroups)
        while flips:
            for label, mask in flips:
                cand = switch(champion, mask, k)
                won = yield cand, label, None
                if won:
                    champion = cand

    def _axis_search(self, play, axis: int, step: int, center: Index) -> Generator:
        """Compass search along one axis: move while a step wins, try the other side otherwise."""
        direction = 1
        while True:
            base = list(self.champion_index or center)
            moved = False
            for sign in (direction, -direction):
                idx = base.copy()
                idx[axis] += sign * step
                won = yield from play(tuple(idx))
                if won:
                    direction, moved = sign, True
                    break
            if not moved:
                return

    def _marginal_masks(self, idx: Index) -> list[tuple[str, int]]:
        """Single-element flips, the elements nearest the optimum's decision boundary first.

        For the codeword's candidate position the model gives h* and each element's change
        w_m = v_m (g_m1 - g_m0); the optimum has element m on iff Re(w_m conj h*) > 0, and the
        smaller |cos(arg w_m - arg h*)|, the smaller the phase error that puts m on the wrong side.
        """
        v = self.model.element_phasors(self.grid.positions_m(idx))[0]
        gamma = self.model.state_coefficients()
        states = self.codebook.states[idx]
        h = np.sum(v * gamma[np.arange(len(v)), states])
        w = v * (gamma[:, 1] - gamma[:, 0]) if gamma.shape[1] >= 2 else v
        margin = np.abs((w * np.conj(h)).real) / np.maximum(np.abs(w) * abs(h), 1e-300)
        order = np.argsort(margin, kind="stable")
        ids = self.context.layout.element_ids
        # an element's index selects what its one-element boolean mask would, without building it
        return [(f"E{ids[m]}", m) for m in order.tolist()]


    def _marginal_moves(self, idx: Index) -> list[tuple[str, int, int]]:
        """For K > 2 states: (label, element, runner-up state), the elements nearest a breakpoint first.

        At the codeword's candidate position, with theta* = arg h*, element m's state s_m is the one
        with the largest Re(w[m, k] e^{-j theta*}) (``ris_core.model.optimum``). State k overtakes it when
        theta moves to where Re((w[m, k] - w[m, s_m]) e^{-j theta}) = 0: an angular margin of
        |arg(w[m, k] - w[m, s_m]) - theta*| - pi/2. The smallest margin names the runner-up state (an
        adjacent vertex of the element's hull) and how small a phase error makes it the better one;
        for two states this is the order of ``_marginal_masks``.
        """
        v = self.model.element_phasors(self.grid.positions_m(idx))[0]
        gamma = self.model.state_coefficients()
        states = self.codebook.states[idx]
        m = np.arange(len(v))
        w = v[:, None] * gamma
        h = np.sum(w[m, states])
        d = w - w[m, states][:, None]
        off = np.abs(np.angle(d * np.exp(-1j * np.angle(h))))  # |arg d - theta*| in [0, pi]
        margin = np.where(np.abs(d) > 0, off - np.pi / 2, np.inf)  # d = 0: its own or an equal state
        alt = np.argmin(margin, axis=1)
        order = np.argsort(margin[m, alt], kind="stable")
        ids = self.context.layout.element_ids
        return [(f"E{ids[e]}", e, int(alt[e])) for e in order.tolist() if np.isfinite(margin[e, alt[e]])]

    def _refine_k_states(self, base: Index, champion: np.ndarray) -> Generator:
        """``marginal`` for K > 2: each trial moves one element between its codeword state and its
        runner-up (to the runner-up, or back if the champion already shows it), cycling."""
        codeword = self.codebook.states[base]
        moves = self._marginal_moves(base)
        while moves:
            for label, e, alt in moves:
                cand = champion.copy()
                cand[e] = alt if champion[e] != alt else codeword[e]
                won = yield cand, label, None
                if won:
                    champion = cand


def _halving(start: int) -> list[int]:
    steps = []
    s = max(1, int(start))
    while s >= 1:
        steps.append(s)
        s //= 2
    return steps
