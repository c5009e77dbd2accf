"""Sans-IO transaction pieces: retransmission policy, RFC 6298 RTT estimator, reply cache."""

from __future__ import annotations

import math

import pytest

from ris_core.net.protocol import Applied, Role
from ris_core.net.transaction import CacheStatus, ReplyCache, RetransmissionPolicy, RttEstimator

# --- RetransmissionPolicy ------------------------------------------------------------------------


def test_policy_defaults_are_valid_and_ordered():
    p = RetransmissionPolicy()
    assert 0 < p.min_rto_s <= p.initial_rto_s <= p.max_rto_s
    assert p.max_tries >= 1 and p.backoff_cap >= 1 and p.granularity_s >= 0


@pytest.mark.parametrize("kw", [
    dict(min_rto_s=0.0),
    dict(min_rto_s=-0.001),
    dict(min_rto_s=0.5, max_rto_s=0.1),
    dict(initial_rto_s=0.0),
    dict(initial_rto_s=-1.0),
    dict(granularity_s=-0.001),
    dict(max_tries=0),
    dict(max_tries=2.0),
    dict(max_tries="3"),
    dict(backoff_cap=0.5),
    dict(initial_rto_s=math.nan),
    dict(max_rto_s=math.inf),
    dict(granularity_s=math.nan),
    dict(backoff_cap="4"),
])
def test_policy_rejects_bad_values(kw):
    with pytest.raises(ValueError):
        RetransmissionPolicy(**kw)


def test_policy_clamp():
    p = RetransmissionPolicy(min_rto_s=0.01, max_rto_s=0.5)
    assert p.clamp(0.001) == 0.01 and p.clamp(0.2) == 0.2 and p.clamp(3.0) == 0.5


# --- RttEstimator (RFC 6298 section 2, worked by hand) -------------------------------------------

POLICY = RetransmissionPolicy(initial_rto_s=0.05, min_rto_s=0.001, max_rto_s=10.0, granularity_s=0.001)


def test_initial_rto_until_the_first_sample():
    est = RttEstimator()
    assert est.srtt_s is None and est.samples == 0
    assert est.rto_s(POLICY) == 0.05
    # the configured first RTO is clamped like any other
    assert est.rto_s(RetransmissionPolicy(initial_rto_s=5.0, max_rto_s=1.0)) == 1.0


def test_first_sample_sets_srtt_and_half_of_it_as_rttvar():
    est = RttEstimator()
    est.update(0.1)
    assert est.srtt_s == pytest.approx(0.1) and est.rttvar_s == pytest.approx(0.05)
    assert est.samples == 1
    # RTO = SRTT + max(G, 4 RTTVAR) = 0.1 + 0.2
    assert est.rto_s(POLICY) == pytest.approx(0.3)


def test_later_samples_use_alpha_one_eighth_beta_one_quarter():
    est = RttEstimator()
    est.update(0.1)
    est.update(0.2)
    # RTTVAR = 3/4 * 0.05 + 1/4 * |0.1 - 0.2| = 0.0625 (with the old SRTT), then SRTT = 7/8 0.1 + 1/8 0.2
    assert est.rttvar_s == pytest.approx(0.0625)
    assert est.srtt_s == pytest.approx(0.1125)
    assert est.rto_s(POLICY) == pytest.approx(0.1125 + 4 * 0.0625)
    est.update(0.1125)  # a sample equal to SRTT: the variation decays by 3/4, SRTT stays
    assert est.rttvar_s == pytest.approx(0.0625 * 0.75) and est.srtt_s == pytest.approx(0.1125)
    assert est.samples == 3


def test_granularity_bounds_the_variance_term():
    est = RttEstimator()
    for _ in range(200):  # a perfectly steady link: RTTVAR -> 0
        est.update(0.01)
    assert est.rttvar_s < 1e-9
    p = RetransmissionPolicy(min_rto_s=0.001, granularity_s=0.004)
    assert est.rto_s(p) == pytest.approx(0.014)


def test_rto_is_clamped_to_the_policy_floor_and_ceiling():
    fast, slow = RttEstimator(), RttEstimator()
    fast.update(0.0001)
    slow.update(3.0)
    p = RetransmissionPolicy(min_rto_s=0.002, max_rto_s=1.0, granularity_s=0.0)
    assert fast.rto_s(p) == 0.002  # 0.0001 + 0.0002 would be below the floor
    assert slow.rto_s(p) == 1.0  # 3 + 6 is above the ceiling


@pytest.mark.parametrize("bad", [-0.001, math.nan, -math.inf])
def test_negative_or_nan_sample_is_ignored(bad):
    est = RttEstimator()
    est.update(bad)
    assert est.srtt_s is None and est.samples == 0
    est.update(0.02)
    est.update(bad)
    assert est.srtt_s == pytest.approx(0.02) and est.rttvar_s == pytest.approx(0.01) and est.samples == 1


def test_zero_sample_is_a_sample():
    est = RttEstimator()
    est.update(0.0)
    assert est.srtt_s == 0.0 and est.samples == 1
    # RTO = 0 + max(G, 0) = G
    assert est.rto_s(RetransmissionPolicy(min_rto_s=0.0005, granularity_s=0.001)) == pytest.approx(0.001)


# --- ReplyCache ----------------------------------------------------------------------------------


def test_reply_cache_lifecycle():
    cache = ReplyCache(max_entries=3)
    key = (Role.CONTROLLER, 11, 5)
    assert cache.begin(key).status is CacheStatus.NEW
    assert cache.in_progress(key)
    assert cache.begin(key).status is CacheStatus.IN_PROGRESS
    answer = Applied(1, [0, 1])
    cache.complete(key, answer)
    assert not cache.in_progress(key)
    hit = cache.begin(key)
    assert hit.status is CacheStatus.DONE and hit.reply == answer
    # same txn id from another boot (peer restarted) is a different request
    assert cache.begin((Role.CONTROLLER, 12, 5)).status is CacheStatus.NEW


def test_reply_cache_abandon_lets_a_retransmission_through():
    cache = ReplyCache()
    key = (1, 1, 1)
    cache.begin(key)
    cache.abandon(key)
    assert cache.begin(key).status is CacheStatus.NEW
    cache.complete(key, "r")
    cache.abandon(key)  # a completed entry is not forgotten
    assert cache.begin(key).status is CacheStatus.DONE


def test_reply_cache_bounded_oldest_evicted():
    cache = ReplyCache(max_entries=2)
    for i in range(3):
        cache.begin((1, 1, i))
        cache.complete((1, 1, i), i)
    assert len(cache) == 2 and (1, 1, 0) not in cache and cache.evictions == 1
    assert cache.begin((1, 1, 2)).reply == 2


def test_reply_cache_complete_after_eviction_stores_the_reply():
    cache = ReplyCache(max_entries=1)
    cache.begin((1, 1, 1))
    cache.begin((1, 1, 2))  # evicts the in-progress (1, 1, 1)
    assert (1, 1, 1) not in cache
    cache.complete((1, 1, 1), "late")
    assert cache.begin((1, 1, 1)).reply == "late"


def test_reply_cache_forget_older_boots():
    cache = ReplyCache()
    for boot in (1, 2, 3):
        cache.complete((2, boot, 7), boot)
    cache.complete((1, 1, 7), "other role")
    assert cache.forget_before(2, 3) == 2
    assert (2, 3, 7) in cache and (1, 1, 7) in cache and (2, 1, 7) not in cache


def test_reply_cache_needs_room():
    with pytest.raises(ValueError):
        ReplyCache(0)
