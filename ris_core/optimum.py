"""The exact optimum configuration for a two-state alphabet, in O(M log M) per position.

With element phasors v_m and states Gamma_m in {g_m0, g_m1}, h = c + sum_{m in S} w_m where
c = sum_m v_m g_m0, w_m = v_m (g_m1 - g_m0) and S is the set of elements in the second state.
At the optimum h*, every m in S has Re(w_m conj h*) > 0 and every m not in S has it < 0 (else
toggling m would increase |h|), so S* = {m : Re(w_m e^{-j theta*}) > 0} with theta* = arg h*:
S* is a half-plane of the phasors w_m. The same argument holds with per-element impairments (they
are folded into g_m0, g_m1) and failed elements (w_m = 0).

As theta sweeps the circle, element m enters the set at arg w_m - pi/2 and leaves it at
arg w_m + pi/2: both are the same point beta_m = arg w_m + pi/2 (mod pi) of the half circle, and
the set at theta + pi is the complement of the set at theta. So one sort of the M breakpoints
beta_m and a running sum over half a turn visit M candidate sets with channels h_k; their
complements, with channels 2c + W - h_k (W = sum_m w_m), are the other half turn. The best of
those 2M is the optimum. Coinciding breakpoints only add intermediate candidates, which are valid
configurations too.

Speed (the ``bench`` command measures it): one argsort of M keys per position (not a sort and
an argsort of 2M), breakpoints keyed by a pseudo-angle instead of ``arctan2`` and a modulo, and
|h|^2 instead of |h| for the comparisons, positions in cache-sized blocks. Every step stays
in float64, so the result is exact.
"""

from __future__ import annotations

import numpy as np

__all__ = ["optimum_states"]

_BLOCK_ELEMENTS = 32_768  # phasors per block (positions x elements)


def _line_keys(w: np.ndarray) -> np.ndarray:
    """A key per phasor, monotone in beta = arg(j w) mod pi on [0, pi), in [-1, 1].

    u = j w folded into the upper half plane (u and -u are the same line) has the pseudo-angle
    t = -x / (|x| + y), monotone in arg u like -cos(arg u) but with no arctan and no square
    root. t = -1 and t = 1 are the same direction (the key wraps with period 2).
    """
    x = -w.imag
    y = w.real.copy()
    flip = y < 0
    np.negative(x, out=x, where=flip)
    np.negative(y, out=y, where=flip)
    den = np.abs(x)
    den += y
    den[den == 0] = 1.0  # w = 0 (a failed element): any key will do, its toggle changes nothing
    key = np.divide(x, den, out=x)
    np.negative(key, out=key)
    return key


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
    # Blocks of about _BLOCK_ELEMENTS phasors keep the temporaries in cache and below malloc's
    # mmap threshold: whole-scan temporaries (MBs each) were mapped and page-faulted anew on
    # every call, which cost as much as the arithmetic.
    rows = max(1, _BLOCK_ELEMENTS // max(m, 1))
    if n <= rows:
        return _optimum_block(v, g)
    states = np.empty((n, m), dtype=np.uint8)
    h = np.empty(n, dtype=complex)
    for lo in range(0, n, rows):
        states[lo : lo + rows], h[lo : lo + rows] = _optimum_block(v[lo : lo + rows], g)
    return states, h


def _optimum_block(v: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n, m = v.shape
    rows = np.arange(n)
    c = v @ g[:, 0]
    w = v * (g[:, 1] - g[:, 0])[None, :]
    key = _line_keys(w)
    order = np.argsort(key, axis=1)  # the only sort
    srt = np.take_along_axis(key, order, axis=1)
    # Evaluate the starting set in the middle of the widest gap between breakpoints (the
    # wrap-around gap included), where no element sits near its boundary, so the sign test is
    # unambiguous and consistent with the sorted order.
    gaps = np.empty_like(srt)
    np.subtract(srt[:, 1:], srt[:, :-1], out=gaps[:, :-1])
    gaps[:, -1] = srt[:, 0] + 2.0 - srt[:, -1]
    widest = np.argmax(gaps, axis=1)
    t0 = srt[rows, widest] + gaps[rows, widest] / 2.0
    t0[t0 > 1.0] -= 2.0
    dx, dy = -t0, 1.0 - np.abs(t0)  # e^{j theta0} up to a positive factor (inverse of the key)
    start = (w.real * dx[:, None] + w.imag * dy[:, None]) > 0  # Re(w e^{-j theta0}) > 0
    rank = np.empty((n, m), dtype=np.int32)  # rank[m] = position of element m in the sweep
    np.put_along_axis(rank, order, np.arange(m, dtype=np.int32)[None, :], axis=1)
    # The set just before the first sorted breakpoint: going on from theta0 the sweep crosses the
    # sorted positions after ``widest`` before it wraps around. Sweeping from there needs no
    # rotation of the order.
    base = start ^ (rank > widest[:, None])
    step = np.take_along_axis(w, order, axis=1)
    np.negative(step, out=step, where=np.take_along_axis(base, order, axis=1))  # a leaving element: -w
    run = np.cumsum(step, axis=1)  # run[:, -1] = W - 2 sum_{base} w
    total_w = w.sum(axis=1)
    h0 = c + (total_w - run[:, -1]) / 2.0  # channel of the base set, without a masked sum
    h_half = np.empty((n, m), dtype=complex)  # h_half[:, k]: base with its first k toggles
    h_half[:, 0] = h0
    np.add(run[:, :-1], h0[:, None], out=h_half[:, 1:])
    a = 2.0 * c + total_w  # the complement of a set with channel h has channel a - h
    p_half = h_half.real**2 + h_half.imag**2  # |h|^2 orders as |h|
    p_other = p_half - 2.0 * (h_half.real * a.real[:, None] + h_half.imag * a.imag[:, None])
    p_other += (a.real**2 + a.imag**2)[:, None]  # |a - h|^2
    k_half = np.argmax(p_half, axis=1)
    k_other = np.argmax(p_other, axis=1)
    use_other = p_other[rows, k_other] > p_half[rows, k_half]
    k = np.where(use_other, k_other, k_half)
    member = base ^ (rank < k[:, None]) ^ use_other[:, None]
    states = member.view(np.uint8)
    h = c + np.where(member, w, 0).sum(axis=1)  # recomputed from the set, not the running sum
    return states, h
