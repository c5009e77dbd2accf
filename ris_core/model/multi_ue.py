"""Several UEs, one RIS: the bounds a shared surface is measured against (issue 30, item 4).

Every UE u sees the same configuration c through its own element phasors: h_u(c) = sum_m v_um
g[m, c_m] and P_u(c) = P_BS |h_u(c)|^2 + P_N (eqs. 2-3, ``SignalModel``), so all the functions here
take the phasors of every UE at its own position and instant, shape (U, N, M) (``ue_phasors``),
and the state coefficients g (M, K) (``SignalModel.state_coefficients()``). Nothing here reads a
file, a clock or a socket.

What each number is:

* ``per_ue_optimum_dbm``: each UE's exact optimum P_u* = max_c P_u(c) at its position
  (``optimum_states``, exact for any finite alphabet).
* ``time_shared_optimum_dbm``: the same numbers under the name of the mode they bound. In
  ``time_shared`` a UE's slot shows a configuration for that UE alone, so within its slots the
  best it can receive is exactly P_u*: an optimum, attained, not only a bound.
* ``joint_bound_dbm``: in ``joint`` one configuration serves all; the weakest UE's power under any
  configuration is at most min_u P_u*. Proof in one line: for any configuration c and every UE v,
  min_u P_u(c) <= P_v(c) <= P_v*, hence min_u P_u(c) <= min_v P_v*. The same holds for margins
  P_u - T_u (``joint_margin_bound_db``). The bound is attained when one configuration is best for
  every UE (one UE; UEs at one spot) and is loose when the UEs want different beams.
* ``joint_search_dbm``: the best joint configuration a *search* found (coordinate ascent, below).
  It is a lower bound on the best joint configuration, not the optimum: the max-min problem over
  K^M configurations has no known exact sweep like the single-UE one (its optimum is not among the
  configurations of one direction theta), so the true joint optimum lies somewhere between the
  search and ``joint_bound_dbm``; the gap between the two says how much that uncertainty is.

The search: the objective is the weakest UE's margin, min_u (P_u(c) - T_u) (plain power when the
thresholds are equal or not given), compared in linear units as min_u (P_BS |h_u|^2 + P_N) / t_u
with t_u = 10^(T_u / 10) mW (the same order, no logarithm). Starting points: each UE's exact
optimum and ``restarts`` uniformly random configurations (seeded). From each start, sweep the
elements in layout order; for element m evaluate each of its other states for all UEs at once,
h_u + v_um (g[m, k] - g[m, c_m]), shape (starts x positions, U, K - 1), and move it to the state with
the best minimum if that improves the minimum (by more than a relative 1e-12, so float rounding
cannot cycle). Stop when a whole sweep changes nothing (a configuration no single element change
improves) or after ``max_sweeps``. The best end point over the starts is reported, its channels
recomputed from its states. Since every start's objective only increases, the result is never
worse than serving the best UE optimum to all (the start with the best weakest margin).

Cost per position: S = U + restarts starts, each sweep M (K - 1) U complex multiply-adds per start, so
O(S * sweeps * M * (K - 1) * U) (two states: the only candidate is the other state); plus the U
exact optima, O(U K M log(K M)). All positions and starts are one batch (in chunks of 2^20
gathered phasors, 16 MB), so the Python loop runs sweeps x M times per chunk whatever N; batches
that stopped changing drop out of the later sweeps. Memory: the starts' states and channels,
S N (M + 16 U) bytes, and one chunk, on top of the phasors' 16 U N M bytes. Measured on the
default layout (M = 127, K = 2), 3 UEs x 1,000 positions, 3 restarts: 15 sweeps, 1.4-1.8 s on
the shared 2-core machine (docs/algorithms.md, "Several UEs: bounds").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ris_core.model.optimum import optimum_states

__all__ = [
    "ue_phasors", "power_dbm_from_h", "per_ue_optimum", "per_ue_optimum_dbm", "time_shared_optimum_dbm",
    "joint_bound_dbm", "joint_margin_bound_db", "JointSearch", "joint_search_dbm", "joint_power_dbm",
]

_IMPROVE_REL = 1e-12  # a state change must raise the minimum by more than this share of it
_CHUNK_PHASORS = 2**20  # phasors (batches x elements x UEs) gathered at once: 16 MB of complex128


def ue_phasors(model, positions_m) -> np.ndarray:
    """v[u, n, m] of every UE u at its n-th position (or instant), from ``positions_m`` (U, N, 3).

    ``model`` is a ``SignalModel`` (or anything with ``element_phasors``); each position is treated
    on its own there, so this is the model's own phasors, reshaped."""
    p = np.asarray(positions_m, dtype=float)
    if p.ndim == 2:
        p = p[:, None, :]
    if p.ndim != 3 or p.shape[-1] != 3:
        raise ValueError(f"positions_m must have shape (U, N, 3), got {np.shape(positions_m)}")
    u, n, _ = p.shape
    return model.element_phasors(p.reshape(u * n, 3)).reshape(u, n, -1)


def power_dbm_from_h(h, bs_power_mw: float, noise_mw: float) -> np.ndarray:
    """P_UE of eq. (3) in dBm from channels h: 10 log10(P_BS |h|^2 + P_N)."""
    h = np.asarray(h)
    with np.errstate(divide="ignore"):
        return 10.0 * np.log10(bs_power_mw * (h.real**2 + h.imag**2) + noise_mw)


def _stack(phasors) -> np.ndarray:
    v = np.asarray(phasors, dtype=complex)
    if v.ndim == 2:  # one position per UE
        v = v[:, None, :]
    if v.ndim != 3:
        raise ValueError(f"phasors must have shape (U, N, M), got {v.shape}")
    return v


def _channels(v: np.ndarray, g: np.ndarray, states: np.ndarray) -> np.ndarray:
    """h[..., u] = sum_m v[u, n, m] g[m, states[..., n, m]] for states (..., N, M): (..., N, U)."""
    m = g.shape[0]
    gs = g[np.arange(m), states]  # (..., N, M)
    return np.einsum("...nm,unm->...nu", gs, v)


def per_ue_optimum(phasors, state_coefficients) -> tuple[np.ndarray, np.ndarray]:
    """Each UE's exact optimum at each of its positions: ``(states, h)`` of shapes (U, N, M) and
    (U, N), ``h`` recomputed from the states the way every other configuration here is."""
    v = _stack(phasors)
    g = np.asarray(state_coefficients, dtype=complex)
    u, n, m = v.shape
    states, _ = optimum_states(v.reshape(u * n, m), g)
    states = states.reshape(u, n, m)
    gs = g[np.arange(m), states]
    return states, np.einsum("unm,unm->un", gs, v)


def per_ue_optimum_dbm(phasors, state_coefficients, *, bs_power_mw: float, noise_mw: float):
    """P_u* in dBm, shape (U, N); or, for a sequence of per-UE phasors of different lengths
    (a UE's own instants), a list of arrays (N_u,)."""
    if not isinstance(phasors, np.ndarray) and _ragged(phasors):
        return [per_ue_optimum_dbm(np.asarray(p)[None], state_coefficients, bs_power_mw=bs_power_mw,
                                   noise_mw=noise_mw)[0] for p in phasors]
    _, h = per_ue_optimum(phasors, state_coefficients)
    return power_dbm_from_h(h, bs_power_mw, noise_mw)


def _ragged(seq: Sequence) -> bool:
    return len({np.shape(p) for p in seq}) > 1


def time_shared_optimum_dbm(phasors, state_coefficients, *, bs_power_mw: float, noise_mw: float):
    """``time_shared``: each UE's exact optimum within its own slots (= ``per_ue_optimum_dbm``).

    Pass each UE's phasors at the instants of its slots (a sequence of (N_u, M) arrays when the
    UEs have different numbers of slots, else (U, N, M)). This is what a UE could receive with the
    surface to itself; the share of time it has the surface (1 / U of the frame, less switching)
    is a matter for the summary, not for the power."""
    return per_ue_optimum_dbm(phasors, state_coefficients, bs_power_mw=bs_power_mw, noise_mw=noise_mw)


def joint_bound_dbm(per_ue_dbm) -> np.ndarray:
    """``joint``: an upper bound on the weakest UE's power, min_u P_u*, shape (N,).

    For any configuration c and every UE v, min_u P_u(c) <= P_v(c) <= P_v*; so no single
    configuration gives the weakest UE more than min_v P_v*."""
    return np.min(np.asarray(per_ue_dbm, dtype=float), axis=0)


def joint_margin_bound_db(per_ue_dbm, thresholds_dbm) -> np.ndarray:
    """The same bound on the weakest margin: min_u (P_u* - T_u) >= min_u (P_u(c) - T_u) for all c."""
    p = np.asarray(per_ue_dbm, dtype=float)
    t = np.asarray(thresholds_dbm, dtype=float).reshape(-1, *([1] * (p.ndim - 1)))
    return np.min(p - t, axis=0)


def joint_power_dbm(phasors, state_coefficients, states, *, bs_power_mw: float, noise_mw: float) -> np.ndarray:
    """Every UE's power under one configuration per position ``states`` (N, M): shape (U, N)."""
    v = _stack(phasors)
    g = np.asarray(state_coefficients, dtype=complex)
    h = _channels(v, g, np.asarray(states))
    return power_dbm_from_h(h, bs_power_mw, noise_mw).T


@dataclass(frozen=True)
class JointSearch:
    """What ``joint_search_dbm`` found (a search: a lower bound on the joint optimum).

    ``states`` (N, M): the configuration found per position; ``power_dbm`` (U, N): every UE's power
    under it; ``weakest_dbm`` (N,): the weakest UE's power; ``weakest_margin_db`` (N,): the weakest
    margin min_u (P_u - T_u) (the objective; = ``weakest_dbm`` without thresholds); ``start`` (N,):
    which start won (0..U-1: that UE's optimum, U..: a random restart); ``sweeps``: element sweeps
    run (the longest start); ``evaluations``: candidate configurations evaluated (each for all
    UEs; the K - 1 other states of an element per step)."""

    states: np.ndarray
    power_dbm: np.ndarray
    weakest_dbm: np.ndarray
    weakest_margin_db: np.ndarray
    start: np.ndarray
    sweeps: int
    evaluations: int


def joint_search_dbm(
    phasors,
    state_coefficients,
    *,
    bs_power_mw: float,
    noise_mw: float,
    thresholds_dbm=None,
    restarts: int = 3,
    seed: int = 0,
    max_sweeps: int = 50,
    optimum_states_per_ue: np.ndarray | None = None,
) -> JointSearch:
    """The best joint configuration found by coordinate ascent on the weakest UE's margin (module
    docstring): starts at each UE's exact optimum and at ``restarts`` seeded random configurations,
    changes one element's state at a time while that raises the minimum. A *search*: its weakest
    power is never above ``joint_bound_dbm`` and may be below the true joint optimum.

    ``phasors`` (U, N, M): every UE at the same N instants; ``thresholds_dbm`` (U,) or None (equal
    thresholds: the weakest power); ``optimum_states_per_ue`` (U, N, M): the per-UE optima if the
    caller already has them (``per_ue_optimum``), else computed here. Cost: O((U + restarts) *
    sweeps * M * (K - 1) * U) per position, one Python loop of sweeps x M steps over all positions
    (per chunk of 2^20 phasors); the sweeps stop by 15-20 on the default layout."""
    v = _stack(phasors)
    g = np.asarray(state_coefficients, dtype=complex)
    u, n, m = v.shape
    k = g.shape[1]
    if g.ndim != 2 or g.shape[0] != m:
        raise ValueError(f"state_coefficients must have shape ({m}, K), got {g.shape}")
    if restarts < 0 or max_sweeps < 1:
        raise ValueError("restarts must be >= 0 and max_sweeps >= 1")
    t_mw = np.ones(u) if thresholds_dbm is None else 10.0 ** (np.asarray(thresholds_dbm, dtype=float) / 10.0)
    if t_mw.shape != (u,):
        raise ValueError(f"thresholds_dbm must give one threshold per UE ({u}), got {np.shape(thresholds_dbm)}")
    scale = bs_power_mw / t_mw  # objective r_u = scale_u |h_u|^2 + offset_u = P_u / t_u (linear)
    offset = noise_mw / t_mw

    if optimum_states_per_ue is None:
        optimum_states_per_ue, _ = per_ue_optimum(v, g)
    rng = np.random.default_rng([seed, 0x3017])
    starts = [np.asarray(optimum_states_per_ue, dtype=np.uint8).reshape(u, n, m)]
    if restarts:
        starts.append(rng.integers(0, k, size=(restarts, n, m), dtype=np.uint8))
    states = np.concatenate(starts, axis=0)  # (S, N, M)
    s_count = states.shape[0]
    # batch b = (start, position): the positions' phasors, element-major so v_m is one slice
    states = states.reshape(s_count * n, m)
    vt = np.ascontiguousarray(v.transpose(2, 1, 0))  # (M, N, U): v_m of every position is one slice
    h = _channels(v, g, states.reshape(s_count, n, m)).reshape(s_count * n, u)  # (B, U)

    def objective(hh):
        return np.min(scale * (hh.real**2 + hh.imag**2) + offset, axis=-1)

    best = objective(h)
    chunk = max(1, _CHUNK_PHASORS // (m * u))  # batches per chunk
    active = np.arange(s_count * n)
    sweeps = 0
    evaluations = 0
    while active.size and sweeps < max_sweeps:
        sweeps += 1
        changed = np.zeros(active.size, dtype=bool)
        for lo in range(0, active.size, chunk):  # chunks bound the gathered phasors' memory
            part = active[lo : lo + chunk]
            st = np.ascontiguousarray(states[part].T)  # (M, A): element e's states are one row
            ha = h[part]
            cur = best[part]
            changed[lo : lo + chunk] = _sweep(vt[:, part % n], g, st, ha, cur, scale, offset)
            states[part], h[part], best[part] = st.T, ha, cur
        evaluations += active.size * m * (k - 1)  # the current state is known, not evaluated
        active = active[changed]

    # recompute every end point from its states (the running sums drift by rounding), pick the best start
    states = states.reshape(s_count, n, m)
    h = _channels(v, g, states)  # (S, N, U)
    r = objective(h)  # (S, N)
    win = np.argmax(r, axis=0)
    cols = np.arange(n)
    found = states[win, cols]  # (N, M)
    power = power_dbm_from_h(h[win, cols], bs_power_mw, noise_mw).T  # (U, N)
    t_dbm = np.zeros(u) if thresholds_dbm is None else np.asarray(thresholds_dbm, dtype=float)
    return JointSearch(
        states=found, power_dbm=power, weakest_dbm=power.min(axis=0),
        weakest_margin_db=(power - t_dbm[:, None]).min(axis=0), start=win, sweeps=sweeps,
        evaluations=int(evaluations),
    )


def _sweep(va, g, st, ha, cur, scale, offset) -> np.ndarray:
    """One coordinate-ascent sweep over the elements, in place on ``st`` (M, A), ``ha`` (A, U) and
    ``cur`` (A,); returns which batches changed. ``va`` (M, A, U): the batches' element phasors."""
    m, a = st.shape
    changed = np.zeros(a, dtype=bool)
    if g.shape[1] == 2:
        # two states: the only candidate is the other one, h_u + v_um (g_m,other - g_m,current)
        step = g[:, 1] - g[:, 0]
        for e in range(m):
            d = np.where(st[e] == 0, step[e], -step[e])  # (A,)
            cand = ha + va[e] * d[:, None]  # (A, U)
            r = np.min(scale * (cand.real**2 + cand.imag**2) + offset, axis=1)
            up = r > cur * (1.0 + _IMPROVE_REL)
            if up.any():
                st[e, up] ^= 1
                ha[up] = cand[up]
                cur[up] = r[up]
                changed |= up
        return changed
    rows = np.arange(a)
    for e in range(m):
        ge = g[e]  # (K,)
        d = ge[None, :] - ge[st[e]][:, None]  # (A, K): g[e, k] - g[e, current]
        cand = ha[:, :, None] + va[e][:, :, None] * d[:, None, :]  # (A, U, K)
        r = np.min(scale[None, :, None] * (cand.real**2 + cand.imag**2) + offset[None, :, None], axis=1)
        kb = np.argmax(r, axis=1)
        rb = r[rows, kb]
        up = rb > cur * (1.0 + _IMPROVE_REL)
        if up.any():
            st[e, up] = kb[up]
            ha[up] = cand[rows[up], :, kb[up]]
            cur[up] = rb[up]
            changed |= up
    return changed
