"""Sans-IO transaction core: timer schedule, reply matching, reply cache. No sockets, no clock."""

from __future__ import annotations

import itertools

import pytest

from ris_core.protocol import (
    Applied,
    Apply,
    Datagram,
    Hello,
    Measure,
    MsgType,
    Nack,
    Readings,
    Role,
    TrialReady,
    decode,
    encode,
)
from ris_core.transaction import (
    CacheStatus,
    ClientTransaction,
    ReplyCache,
    TransactionTable,
    TxnState,
)


def reply(txn_id: int, msg=None, role=Role.EMULATOR) -> Datagram:
    msg = msg if msg is not None else Readings(1, 1, (-70.0,))
    return decode(encode(msg, role=role, boot_id=9, seq=1, txn_id=txn_id))


class Factory:
    """Counts calls; each call is a distinct datagram (as a real factory takes a new seq)."""

    def __init__(self) -> None:
        self.seq = itertools.count(1)
        self.sent: list[bytes] = []

    def __call__(self) -> bytes:
        data = encode(Measure(1, 1), role=Role.UE, boot_id=5, seq=next(self.seq), txn_id=3)
        self.sent.append(data)
        return data


def drive(tx: ClientTransaction) -> list[float]:
    """Run the timer to completion; return the times at which a transmission happened."""
    sends = []
    while (t := tx.next_timeout()) is not None:
        if tx.handle_timeout(t):
            tx.datagram_factory()
            sends.append(t)
    return sends


def test_schedule_backoff_and_cap():
    f = Factory()
    tx = ClientTransaction(3, f, now=10.0, rto_s=0.05, max_tries=8, backoff=2.0, max_rto_s=0.3)
    sends = drive(tx)
    # gaps 0.05, 0.1, 0.2, then capped at 0.3
    gaps = [round(b - a, 9) for a, b in itertools.pairwise(sends)]
    assert sends[0] == 10.0
    assert gaps == [0.05, 0.1, 0.2, 0.3, 0.3, 0.3, 0.3]
    assert tx.state is TxnState.FAILED and tx.tries == 8 and tx.retransmissions == 7
    assert len(f.sent) == 8 and len(set(f.sent)) == 8  # each try a fresh datagram
    # it fails one (capped) timeout after the last try, not at the last try
    assert "8 tries" in tx.failure


def test_overall_timeout_cuts_tries_short():
    tx = ClientTransaction(
        3, Factory(), now=0.0, rto_s=0.1, max_tries=100, backoff=1.0, timeout_s=0.35
    )
    sends = drive(tx)
    assert sends == pytest.approx([0.0, 0.1, 0.2, 0.3])
    assert tx.state is TxnState.FAILED


def test_early_timer_call_does_nothing():
    tx = ClientTransaction(3, Factory(), now=0.0, rto_s=0.1)
    assert tx.handle_timeout(0.0)
    assert not tx.handle_timeout(0.05)
    assert tx.tries == 1 and tx.next_timeout() == pytest.approx(0.1)


def test_reply_matching():
    tx = ClientTransaction(
        3, Factory(), now=0.0, peer_role=Role.EMULATOR, request_type=MsgType.MEASURE
    )
    tx.handle_timeout(0.0)
    assert not tx.handle_reply(reply(4))  # other txn
    assert not tx.handle_reply(reply(3, role=Role.CONTROLLER))  # other role
    assert not tx.handle_reply(reply(3, TrialReady(1, 1)))  # cannot answer a Measure
    hello = decode(encode(Hello(), role=Role.EMULATOR, boot_id=9, seq=1, txn_id=3))
    assert not tx.handle_reply(hello)  # a request, not a reply
    assert tx.state is TxnState.PENDING
    assert tx.handle_reply(reply(3, Nack(4, "busy")))  # Nack answers anything
    assert tx.state is TxnState.COMPLETED and tx.next_timeout() is None
    assert not tx.handle_reply(reply(3))  # already done
    assert not tx.handle_timeout(100.0)


def test_a_request_never_matches_even_without_a_request_type():
    tx = ClientTransaction(3, Factory(), now=0.0)
    tx.handle_timeout(0.0)
    hello = decode(encode(Hello(), role=Role.EMULATOR, boot_id=9, seq=1, txn_id=3))
    assert not tx.handle_reply(hello)
    assert tx.handle_reply(reply(3))


@pytest.mark.parametrize("kw", [dict(), dict(max_tries=1), dict(rto_s=2.0, max_rto_s=0.5),
                                dict(timeout_s=0.12, persist=True, max_tries=2)])
def test_sent_is_the_first_timeout_already_handled(kw):
    """``sent=True`` (the shell sent the first copy itself) schedules what handle_timeout(now)
    would have: the same retransmission times and the same failure."""
    shell = ClientTransaction(3, Factory(), 10.0, **kw)
    assert shell.handle_timeout(10.0)
    sent = ClientTransaction(3, Factory(), 10.0, sent=True, **kw)
    assert (sent.tries, sent.next_timeout()) == (shell.tries, shell.next_timeout())
    assert drive(sent) == drive(shell)
    assert (sent.state, sent.tries, sent.failure, sent.silences) == (
        shell.state, shell.tries, shell.failure, shell.silences)


def test_invalid_parameters():
    for kw in (dict(rto_s=0), dict(max_tries=0), dict(backoff=0.5), dict(timeout_s=0)):
        with pytest.raises(ValueError):
            ClientTransaction(1, Factory(), 0.0, **kw)


def test_table_allocates_unique_nonzero_ids_across_wrap():
    table = TransactionTable(first_id=2**32 - 2)
    ids = []
    for _ in range(4):
        txn_id = table.allocate_id()
        table.add(ClientTransaction(txn_id, Factory(), 0.0))
        ids.append(txn_id)
    assert ids == [2**32 - 2, 2**32 - 1, 1, 2]
    table2 = TransactionTable(first_id=5)
    table2.add(ClientTransaction(6, Factory(), 0.0))
    assert [table2.allocate_id(), table2.allocate_id()] == [5, 7]  # 6 is in use


def test_table_drives_several_transactions_and_counts_late_replies():
    table = TransactionTable(first_id=1)
    a = ClientTransaction(table.allocate_id(), Factory(), 0.0, rto_s=0.1, max_tries=2)
    b = ClientTransaction(table.allocate_id(), Factory(), 0.0, rto_s=0.3, max_tries=1)
    table.add(a)
    table.add(b)
    assert table.next_timeout() == 0.0
    actions = table.handle_timeout(0.0)
    assert actions.send == [a, b] and actions.failed == []
    assert table.next_timeout() == pytest.approx(0.1)
    assert table.handle_timeout(0.1).send == [a]
    assert table.handle_reply(reply(a.txn_id)) is a
    assert a.txn_id not in table
    # duplicate reply (answer to the retransmission) is late, not an error
    assert table.handle_reply(reply(a.txn_id)) is None
    assert table.counters == {"late_replies": 1, "unmatched_replies": 0}
    actions = table.handle_timeout(0.3)
    assert actions.failed == [b] and len(table) == 0 and table.next_timeout() is None
    assert table.handle_reply(reply(b.txn_id)) is None  # after the timeout: late
    assert table.handle_reply(reply(999)) is None  # never existed
    assert table.counters == {"late_replies": 2, "unmatched_replies": 1}


def test_table_cancel():
    table = TransactionTable()
    tx = ClientTransaction(table.allocate_id(), Factory(), 0.0)
    table.add(tx)
    table.cancel(tx.txn_id)
    assert tx.state is TxnState.CANCELLED and len(table) == 0
    with pytest.raises(ValueError):
        t2 = ClientTransaction(7, Factory(), 0.0)
        table.add(t2)
        table.add(ClientTransaction(7, Factory(), 0.0))


def test_reply_cache_lifecycle():
    cache = ReplyCache(max_entries=3)
    key = (Role.CONTROLLER, 11, 5)
    assert cache.begin(key).status is CacheStatus.NEW
    assert cache.begin(key).status is CacheStatus.IN_PROGRESS
    answer = Applied(1, [0, 1])
    cache.complete(key, answer)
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


def test_reply_cache_forget_older_boots():
    cache = ReplyCache()
    for boot in (1, 2, 3):
        cache.complete((2, boot, 7), boot)
    cache.complete((1, 1, 7), "other role")
    assert cache.forget_before(2, 3) == 2
    assert (2, 3, 7) in cache and (1, 1, 7) in cache and (2, 1, 7) not in cache


def test_apply_request_reply_types_are_consistent():
    tx = ClientTransaction(3, Factory(), 0.0, request_type=MsgType.APPLY)
    assert not tx.matches(reply(3))  # Readings cannot answer Apply
    assert tx.matches(reply(3, Applied(1, [1])))
    request = decode(encode(Apply(1, [1]), role=Role.EMULATOR, boot_id=1, seq=1, txn_id=3))
    assert not tx.matches(request)


def test_persistent_transaction_reports_each_silent_ladder_and_fails_only_at_the_deadline():
    table = TransactionTable(first_id=1)
    tx = ClientTransaction(1, lambda: b"x", 0.0, rto_s=0.01, max_tries=3, backoff=2.0, max_rto_s=0.1,
                           timeout_s=1.0, persist=True)
    table.add(tx)
    sent, silent, now = [], [], 0.0
    while True:
        actions = table.handle_timeout(now)
        sent += [now] * len(actions.send)
        silent += [now] * len(actions.silent)
        if actions.failed:
            break
        now = tx.next_timeout()
    # the first ladder backs off from rto_s; then one try per max_rto_s, same transaction
    assert sent[:4] == pytest.approx([0.0, 0.01, 0.03, 0.07])
    assert all(b - a == pytest.approx(0.1) for a, b in zip(sent[3:], sent[4:]))
    # a silence after the first ladder (0.07: one more timeout after the third try), then every 3 tries
    assert silent[0] == pytest.approx(0.07) and [sent.index(t) for t in silent] == list(range(3, len(sent), 3))
    assert now == pytest.approx(1.0) and tx.state is TxnState.FAILED and tx.failure == "no reply for 1 s"
    assert tx.silences == len(silent) and tx.txn_id == 1 and len(table) == 0


def test_persistent_transaction_needs_a_deadline():
    with pytest.raises(ValueError, match="needs timeout_s"):
        ClientTransaction(1, lambda: b"x", 0.0, persist=True)
