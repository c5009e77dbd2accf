"""The exact optimum configuration for any finite alphabet, in O(K M log(K M)) per position.

With element phasors v_m and K states per element with coefficients g[m, k] (arbitrary amplitudes
and phases: offsets, per-element impairments and failed elements are all just rows of g), the
channel is h = sum_m w[m, k_m] with w[m, k] = v_m g[m, k]. At the optimum h*, with
theta* = arg h*, every element is in a state maximising Re(w[m, k] e^{-j theta*}) (else moving it
there would increase |h|, since |h + d| >= |h| + Re(d conj h) / |h|). So the optimum is among the
configurations S(theta) = {each element's best state for the direction theta}.

As theta sweeps the circle, element m's best state walks around the convex hull of its points
w[m, :] (counter-clockwise; points inside the hull are never best) and changes only at the
breakpoints where two adjacent hull vertices project equally: at most K per element. The hull of
w[m, :] is v_m times the hull of g[m, :], so the vertices and the breakpoint offsets are computed
once per alphabet (``_Hulls``), and per position a breakpoint is arg v_m plus a constant. One sort
of the (at most K M) breakpoints and a running sum, one element updated per breakpoint, visit
every S(theta); the best of them is the optimum. Coinciding breakpoints only add intermediate
configurations: the states of elements that tie at theta* change h along one line, |h|^2 is
convex along it, so the best is at an end, i.e. just before or just after theta*.
(Ren, Shen et al., "Configuring intelligent reflecting surface with performance guarantees:
optimal beamforming", derive the same for uniform discrete phases.)

Two states (``_optimum_two_state``): the hull is a segment, and S* = {m : Re(w_m e^{-j theta*}) > 0}
with w_m = v_m (g_m1 - g_m0) is a half-plane of the phasors w_m. Element m enters the set at
arg w_m - pi/2 and leaves it at arg w_m + pi/2, the same point beta_m = arg w_m + pi/2 (mod pi)
of the half circle, and the set at theta + pi is the complement of the set at theta. So one sort
of the M breakpoints beta_m and a running sum over half a turn visit M candidate sets with
channels h_k; their complements, with channels 2c + W - h_k (c = sum_m v_m g_m0, W = sum_m w_m),
are the other half turn. Speed: one argsort of M keys per position, keyed by a pseudo-angle
instead of ``arctan2``, |h|^2 instead of |h|, positions in cache-sized blocks. Every step stays
in float64, so the result is exact.
"""

from __future__ import annotations

import numpy as np

__all__ = ["optimum_states", "block_rows"]

_BLOCK_ELEMENTS = 32_768  # phasors per block (positions x elements)
# K = 2 takes the half-plane sweep from 8192 phasors on: 2.1-2.8x faster there, 1.0-1.6x at M <= 4096 (bench, cpu)
_TWO_STATE_MIN_PHASORS = 8192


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
    of the K states, shape (M, K) (``SignalModel.state_coefficients()``), K <= 256.
    Returns ``(states, h)``: alphabet indices (N, M) uint8 and the optimal channel h (N,).
    """
    v = np.atleast_2d(np.asarray(phasors, dtype=complex))
    g = np.asarray(state_coefficients, dtype=complex)
    if g.ndim != 2 or g.shape[0] != v.shape[1] or not 1 <= g.shape[1] <= 256:
        raise ValueError(f"state_coefficients must have shape (M, K) = ({v.shape[1]}, K), got {g.shape}")
    if g.shape[1] == 2 and v.size >= _TWO_STATE_MIN_PHASORS:
        return _optimum_two_state(v, g)
    return _optimum_general(v, g)


def block_rows(n: int, state_coefficients: np.ndarray) -> int:
    """Positions per block that :func:`optimum_states` works on for N = ``n`` positions.

    Each block is computed on its own, so a caller that hands the positions over in pieces gets
    the same values bit for bit when each piece starts at a multiple of this and holds at least
    this many rows (the last piece may hold more); the method (two-state sweep or general) is
    chosen by the size, so every piece must also reach the whole's side of that threshold.
    """
    g = np.asarray(state_coefficients, dtype=complex)
    m = g.shape[0]
    if g.shape[1] == 2 and n * m >= _TWO_STATE_MIN_PHASORS:
        return max(1, _BLOCK_ELEMENTS // max(m, 1))
    b = sum(grp.h * len(grp.elements) for grp in _hulls_of(g).groups)
    return max(1, _BLOCK_BREAKPOINTS // max(b, 1))


def _optimum_two_state(v: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The half-plane sweep of two-state alphabets (module docstring), in blocks of positions."""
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


# --- any finite alphabet: the breakpoint sweep ---------------------------------------------------------

_TWO_PI = 2.0 * np.pi
_TURN_TOL_RAD = 1e-12  # a hull vertex must turn the boundary by more than this (see _Hulls)
_BLOCK_BREAKPOINTS = 65_536  # breakpoints per block (positions x hull edges)


class _Group:
    """Elements whose hulls have ``h`` vertices, and what the sweep needs of them."""

    __slots__ = ("h", "elements", "vertices", "offsets", "phi0", "steps")

    def __init__(self, h, elements, vertices, offsets, phi0, steps):
        self.h = h
        self.elements = elements  # (Mh,) element indices
        self.vertices = vertices  # (Mh, h) state index of each hull vertex, counter-clockwise
        self.offsets = offsets  # (Mh, h) breakpoint angle of edge e minus edge 0's, increasing in [0, 2 pi)
        self.phi0 = phi0  # (Mh,) breakpoint angle of edge 0 for v = 1
        self.steps = steps  # (Mh, h) Gamma change at edge e: g[vertex e+1] - g[vertex e]


class _Hulls:
    """The convex hull of every element's reflection coefficients, in counter-clockwise order.

    ``w[m, k] = v_m g[m, k]`` is g's row turned and scaled by v_m, so the hull's vertices and their
    order depend on g alone and are computed once per alphabet, not per position. Point k of an
    element is a vertex iff the directions to its other points leave an angular gap wider than pi
    (it is then the unique best state for some theta); the gap minus pi is the boundary's turn at
    k, and vertices that turn it by at most _TURN_TOL_RAD (nearly collinear: best over an arc of
    less than that, and off the segment of their neighbours by less than 1e-12 of it) are
    dropped, so that the breakpoints of one element stay strictly ordered in float64. Coinciding
    states (a failed element shows one coefficient whatever it is told) count once.
    """

    def __init__(self, g: np.ndarray) -> None:
        k = g.shape[1]
        diff = g[:, None, :] - g[:, :, None]  # diff[m, a, b] = g_b - g_a
        span = np.abs(diff).max(axis=(1, 2))
        tol = 1e-12 * span[:, None, None]
        distinct = np.abs(diff) > tol
        first = ~np.tril(~distinct, k=-1).any(axis=2)  # no b < a coincides with a: a represents them
        ang = np.angle(diff)
        # directions to coinciding points (and to itself) repeat a valid direction: no new gap
        any_dir = np.argmax(distinct, axis=2)  # some b distinct from a (0 if none)
        fill = np.take_along_axis(ang, any_dir[:, :, None], axis=2)
        ang = np.where(distinct, ang, fill)
        ang.sort(axis=2)
        gaps = np.diff(ang, axis=2, append=ang[:, :, :1] + _TWO_PI)
        vertex = first & (gaps.max(axis=2) > np.pi + _TURN_TOL_RAD) & distinct.any(axis=2)
        count = vertex.sum(axis=1)
        # a single distinct point (failed element, zero alphabet): h = 1, no breakpoints
        single = count == 0
        self.fixed = np.flatnonzero(single)
        self.fixed_state = np.argmax(first, axis=1)[single]  # state 0 (any state reflects the same)
        self.groups: list[_Group] = []
        for h in range(2, k + 1):
            elems = np.flatnonzero(count == h)
            if elems.size == 0:
                continue
            gv = g[elems]
            vx = vertex[elems]
            centre = np.where(vx, gv, 0).sum(axis=1) / h
            around = np.where(vx, np.angle(gv - centre[:, None]), np.inf)
            verts = np.argsort(around, axis=1, kind="stable")[:, :h]  # counter-clockwise
            pts = np.take_along_axis(gv, verts, axis=1)
            steps = np.roll(pts, -1, axis=1) - pts
            direction = np.angle(steps)
            turns = np.mod(np.diff(direction, axis=1), _TWO_PI)  # exterior angles, in (0, pi]
            offsets = np.zeros((len(elems), h))
            np.cumsum(turns, axis=1, out=offsets[:, 1:])
            np.maximum.accumulate(offsets, axis=1, out=offsets)
            np.minimum(offsets, _TWO_PI - _TURN_TOL_RAD, out=offsets)
            # edge e -> e+1 is crossed going counter-clockwise where Re(v d_e e^{-j theta}) turns
            # positive: theta = arg v + arg d_e - pi/2
            self.groups.append(_Group(h, elems, verts, offsets, direction[:, 0] - np.pi / 2, steps))


_hull_cache: list = []  # (g copy, _Hulls) of the last alphabet: the codebook and the bench reuse it


def _hulls_of(g: np.ndarray) -> _Hulls:
    for cached_g, hulls in _hull_cache:
        if cached_g.shape == g.shape and np.array_equal(cached_g, g):
            return hulls
    hulls = _Hulls(g)
    _hull_cache[:] = [(g.copy(), hulls)]
    return hulls


def _optimum_general(v: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    hulls = _hulls_of(g)
    n, m = v.shape
    b = sum(grp.h * len(grp.elements) for grp in hulls.groups)
    rows = max(1, _BLOCK_BREAKPOINTS // max(b, 1))
    if n <= rows:
        return _sweep_block(v, g, hulls)
    states = np.empty((n, m), dtype=np.uint8)
    h = np.empty(n, dtype=complex)
    for lo in range(0, n, rows):
        states[lo : lo + rows], h[lo : lo + rows] = _sweep_block(v[lo : lo + rows], g, hulls)
    return states, h


def _sweep_block(v: np.ndarray, g: np.ndarray, hulls: _Hulls) -> tuple[np.ndarray, np.ndarray]:
    """Theta from 0 to 2 pi: every element starts at its best state for theta = 0+ and steps to the
    next hull vertex at each of its breakpoints; the best channel over the arcs is the optimum."""
    n, m = v.shape
    states = np.empty((n, m), dtype=np.uint8)
    if hulls.fixed.size:
        states[:, hulls.fixed] = hulls.fixed_state[None, :]
    if not hulls.groups:
        return states, np.sum(v * g[np.arange(m), states], axis=1)
    angle = np.angle(v)
    keys, steps, starts = [], [], []
    for grp in hulls.groups:
        base = angle[:, grp.elements]
        base += grp.phi0
        np.mod(base, _TWO_PI, out=base)
        key = base[:, :, None] + grp.offsets[None]  # (n, Mh, h), increasing in e
        wrapped = key >= _TWO_PI  # a suffix of the edges: they come first in the sweep
        key[wrapped] -= _TWO_PI
        # the first edge crossed is the first wrapped one (or edge 0): the element starts at its tail
        e0 = grp.h - wrapped.sum(axis=2)
        e0[e0 == grp.h] = 0
        starts.append(e0)
        keys.append(key.reshape(n, -1))
        steps.append((v[:, grp.elements, None] * grp.steps[None]).reshape(n, -1))
    key = np.concatenate(keys, axis=1) if len(keys) > 1 else keys[0]
    step = np.concatenate(steps, axis=1) if len(steps) > 1 else steps[0]
    nb = key.shape[1]
    order = np.argsort(key, axis=1)  # the only sort
    run = np.cumsum(np.take_along_axis(step, order, axis=1), axis=1)
    for grp, e0 in zip(hulls.groups, starts):
        states[:, grp.elements] = grp.vertices[np.arange(len(grp.elements))[None, :], e0]
    h0 = np.sum(v * g[np.arange(m), states], axis=1)
    run += h0[:, None]  # run[:, k]: channel after k + 1 crossings
    power = run.real**2 + run.imag**2
    k_best = np.argmax(power, axis=1)
    better = power[np.arange(n), k_best] > h0.real**2 + h0.imag**2
    crossed = np.where(better, k_best + 1, 0)  # breakpoints crossed at the best arc
    rank = np.empty((n, nb), dtype=np.int32)
    np.put_along_axis(rank, order, np.arange(nb, dtype=np.int32)[None, :], axis=1)
    done = rank < crossed[:, None]
    lo = 0
    for grp, e0 in zip(hulls.groups, starts):
        size = grp.h * len(grp.elements)
        c = done[:, lo : lo + size].reshape(n, len(grp.elements), grp.h).sum(axis=2)
        lo += size
        states[:, grp.elements] = grp.vertices[np.arange(len(grp.elements))[None, :], (e0 + c) % grp.h]
    h = np.sum(v * g[np.arange(m), states], axis=1)  # recomputed from the states, not the running sum
    return states, h
