"""Student's t quantiles for the campaign's confidence intervals, in a few lines instead of scipy
(143 MB for this one function).

``t_ppf(p, df)`` inverts the t distribution's CDF by bisection. For t >= 0 the upper tail is
P(T > t) = I_x(df/2, 1/2) / 2 with x = df / (df + t^2), I the regularized incomplete beta
function, evaluated by its continued fraction (modified Lentz; Numerical Recipes, 2nd ed., 6.4).
Aiming at the upper tail (or, near the median, at P(0 < T < t)) rather than at the CDF keeps
the relative accuracy: about 1e-12 for the degrees of freedom of a campaign (up to thousands).
"""

from __future__ import annotations

import functools
import math

__all__ = ["t_ppf"]

_TINY = 1e-300


def _beta_cf(a: float, b: float, x: float) -> float:
    """The continued fraction of I_x(a, b); converges fast for x < (a + 1) / (a + b + 2)."""
    c, d = 1.0, 1.0 - (a + b) * x / (a + 1.0)
    d = 1.0 / (d if abs(d) > _TINY else _TINY)
    h = d
    for m in range(1, 100_000):
        for num in (m * (b - m) * x / ((a - 1.0 + 2 * m) * (a + 2 * m)),  # even step
                    -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 1.0 + 2 * m))):  # odd step
            d = 1.0 + num * d
            d = 1.0 / (d if abs(d) > _TINY else _TINY)
            c = 1.0 + num / c
            c = c if abs(c) > _TINY else _TINY
            h *= d * c
        if abs(d * c - 1.0) < 1e-15:
            return h
    raise ArithmeticError(f"incomplete beta: no convergence for a={a}, b={b}, x={x}")


def _beta_inc(a: float, b: float, x: float) -> float:
    """The regularized incomplete beta function I_x(a, b), 0 <= x <= 1."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    front = math.exp(math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x))
    if x < (a + 1.0) / (a + b + 2.0):
        return front * _beta_cf(a, b, x) / a
    return 1.0 - front * _beta_cf(b, a, 1.0 - x) / b


def _upper_tail(t: float, df: float) -> float:
    """P(T > t) for t >= 0."""
    return 0.5 * _beta_inc(df / 2.0, 0.5, df / (df + t * t))


def _central(t: float, df: float) -> float:
    """P(0 < T < t) for t >= 0: near the median, where 0.5 - P(T > t) would cancel."""
    return 0.5 * _beta_inc(0.5, df / 2.0, t * t / (df + t * t))


@functools.lru_cache(maxsize=256)  # a campaign asks for the same few (p, n - 1) in every group
def t_ppf(p: float, df: float) -> float:
    """The p-quantile of Student's t with ``df`` degrees of freedom (scipy.stats.t.ppf)."""
    if not 0.0 < p < 1.0 or not (df > 0 and math.isfinite(df)):
        raise ValueError(f"t_ppf needs 0 < p < 1 and finite df > 0, got p={p!r}, df={df!r}")
    if p < 0.5:
        return -t_ppf(1.0 - p, df)
    if p == 0.5:
        return 0.0
    # the smaller of the two probabilities is the accurate one to aim at; both are monotone in t
    if p < 0.75:
        below = (lambda t: _central(t, df) < p - 0.5)
    else:
        below = (lambda t: _upper_tail(t, df) > 1.0 - p)
    lo, hi = 0.0, 1.0
    while below(hi):  # bracket the quantile
        lo, hi = hi, 2.0 * hi
    while hi - lo > 1e-14 * hi:
        mid = 0.5 * (lo + hi)
        if below(mid):
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)
