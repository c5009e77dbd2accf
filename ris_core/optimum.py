"""The exact optimum configuration for a two-state alphabet, in O(M log M) per position.

With element phasors v_m and states Gamma_m in {g_m0, g_m1}, h = c + sum_{m in S} w_m where
c = sum_m v_m g_m0, w_m = v_m (g_m1 - g_m0) and S is the set of elements in the second state.
At the optimum h*, every m in S has Re(w_m conj h*) > 0 and every m not in S has it < 0 (else
toggling m would increase |h|), so S* = {m : Re(w_m e^{-j theta*}) > 0} with theta* = arg h*:
S* is a half-plane of the phasors w_m. As theta sweeps the circle the half-plane set changes only
at the 2M angles arg w_m +- pi/2, so sorting those breakpoints and walking them with a running sum
visits every candidate set; the best of the 2M + 1 is the optimum. The same argument holds with
per-element impairments (they are folded into g_m0, g_m1) and failed elements (w_m = 0).
"""

from __future__ import annotations

import numpy as np

__all__ = ["optimum_states"]

_TWO_PI = 2.0 * np.pi


def optimum_states(phasors: np.ndarray, state_coefficients: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Best configuration per position.

    ``phasors``: v, shape (N, M) (or (M,)); ``state_coefficients``: Gamma of every element in each
    of the two states, shape (M, 2) (``SignalModel.state_coefficients()``).
    Returns ``(states, h)``: alphabet indices (N, M) uint8 and the optimal channel h (N,).
    """
    v = np.atleast_2d(np.asarray(phasors, dtype=complex))
    g = np.asarray(state_coefficients, dtype=complex)
    if g.ndim != 2 or g.shape[1] != 2:
        raise ValueError("the exact optimum is defined here for two-state alphabets only")
    n, m = v.shape
    c = v @ g[:, 0]
    w = v * (g[:, 1] - g[:, 0])[None, :]
    alpha = np.angle(w)
    events = np.concatenate([alpha - np.pi / 2, alpha + np.pi / 2], axis=1) % _TWO_PI  # enter, exit
    rows = np.arange(n)
    # Start the sweep in the middle of the widest gap between breakpoints, so that the starting set
    # is unambiguous (no element sits on its boundary there) and the toggles stay consistent.
    srt = np.sort(events, axis=1)
    gaps = np.diff(srt, axis=1, append=srt[:, :1] + _TWO_PI)
    widest = np.argmax(gaps, axis=1)
    theta0 = srt[rows, widest] + gaps[rows, widest] / 2.0
    start = (w * np.exp(-1j * theta0)[:, None]).real > 0
    order = np.argsort((events - theta0[:, None]) % _TWO_PI, axis=1, kind="stable")
    deltas = np.concatenate([w, -w], axis=1)
    h_start = c + np.sum(np.where(start, w, 0), axis=1)
    h_sweep = h_start[:, None] + np.cumsum(np.take_along_axis(deltas, order, axis=1), axis=1)
    h_all = np.concatenate([h_start[:, None], h_sweep], axis=1)
    best = np.argmax(np.abs(h_all), axis=1)  # 0 = start set, k = after the first k breakpoints
    rank = np.empty_like(order)
    rank[rows[:, None], order] = np.arange(2 * m)[None, :]
    passed = (rank[:, :m] < best[:, None]).astype(np.int8) + (rank[:, m:] < best[:, None])
    member = start ^ (passed % 2 == 1)
    states = member.astype(np.uint8)
    h = c + np.sum(np.where(member, w, 0), axis=1)  # recomputed from the set, not the running sum
    return states, h
