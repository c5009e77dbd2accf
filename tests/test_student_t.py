"""The campaign's Student t quantiles (ris_testbed/campaign/student_t.py), which replace scipy's
``stats.t.ppf``: against a printed table, exact closed forms and the normal limit."""

from __future__ import annotations

import math
from statistics import NormalDist

import pytest

from ris_testbed.campaign.student_t import t_ppf

# NIST/SEMATECH e-Handbook of Statistical Methods, section 1.3.6.7.2, "Critical Values of the
# Student's t Distribution" (https://www.itl.nist.gov/div898/handbook/eda/section3/eda3672.htm):
# upper critical values t(1 - alpha, df), printed to three decimals. Columns: 1 - alpha.
TABLE_P = (0.90, 0.95, 0.975, 0.99, 0.995)
TABLE = {
    1: (3.078, 6.314, 12.706, 31.821, 63.657),
    2: (1.886, 2.920, 4.303, 6.965, 9.925),
    3: (1.638, 2.353, 3.182, 4.541, 5.841),
    5: (1.476, 2.015, 2.571, 3.365, 4.032),
    10: (1.372, 1.812, 2.228, 2.764, 3.169),
    20: (1.325, 1.725, 2.086, 2.528, 2.845),
    30: (1.310, 1.697, 2.042, 2.457, 2.750),
    100: (1.290, 1.660, 1.984, 2.364, 2.626),
}


@pytest.mark.parametrize("df", sorted(TABLE))
def test_t_ppf_matches_the_printed_table(df):
    for p, printed in zip(TABLE_P, TABLE[df]):
        assert t_ppf(p, df) == pytest.approx(printed, abs=0.0005 + 1e-9), (p, df)
        assert t_ppf(1 - p, df) == pytest.approx(-printed, abs=0.0005 + 1e-9), (p, df)


@pytest.mark.parametrize("p", [0.5000001, 0.6, 0.75, 0.9, 0.975, 0.999, 0.999999])
def test_t_ppf_matches_closed_forms(p):
    # df = 1 is Cauchy; df = 2 and df = 4 have closed-form inverses (Hill 1970, Comm. ACM 13:617)
    assert t_ppf(p, 1) == pytest.approx(math.tan(math.pi * (p - 0.5)), rel=1e-9)
    assert t_ppf(p, 2) == pytest.approx((2 * p - 1) / math.sqrt(2 * p * (1 - p)), rel=1e-9)
    if p >= 0.6:  # q - 1 cancels near the median
        a = 4 * p * (1 - p)
        q = math.cos(math.acos(math.sqrt(a)) / 3) / math.sqrt(a)
        assert t_ppf(p, 4) == pytest.approx(2 * math.sqrt(q - 1), rel=1e-9)


@pytest.mark.parametrize("df", [1, 3, 4, 9, 40])
def test_t_ppf_near_the_median_is_the_density_at_zero(df):
    # P(0 < T < t) = f(0) t (1 - O(t^2)): a quantile 1e-7 above the median is 1e-7 / f(0)
    f0 = math.exp(math.lgamma((df + 1) / 2) - math.lgamma(df / 2)) / math.sqrt(df * math.pi)
    d = 1e-7
    assert t_ppf(0.5 + d, df) == pytest.approx(((0.5 + d) - 0.5) / f0, rel=1e-9)


def test_t_ppf_tends_to_the_normal_quantile():
    z = NormalDist().inv_cdf(0.975)
    assert abs(t_ppf(0.975, 5000) - z) < abs(t_ppf(0.975, 50) - z) < abs(t_ppf(0.975, 5) - z)
    assert t_ppf(0.975, 5000) == pytest.approx(z, rel=5e-4)


def test_t_ppf_median_and_bad_arguments():
    assert t_ppf(0.5, 7) == 0.0
    for p, df in ((0.0, 3), (1.0, 3), (0.9, 0), (0.9, -1), (0.9, math.nan), (math.nan, 3), (0.9, math.inf)):
        with pytest.raises(ValueError):
            t_ppf(p, df)
