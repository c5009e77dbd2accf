"""The telemetry batcher (sans-IO): events cut into datagrams that fit, in order, state on the last."""

import numpy as np
import pytest

from ris_core.net.protocol import MAX_DATAGRAM, Role, decode, frame
from ris_core.net.telemetry import Decimator, TelemetryBatcher, decode_states, encode_states, num

KEY = bytes(range(32))


def test_states_round_trip_with_sixteen_states_and_refuse_more():
    states = np.arange(40) % 16
    text = encode_states(states)
    assert text[:17] == "0123456789abcdef0" and np.array_equal(decode_states(text), states)
    with pytest.raises(ValueError):
        encode_states([16])
    with pytest.raises(ValueError):
        decode_states("01g")


def test_events_split_into_datagrams_that_fit_in_order_with_state_last():
    b = TelemetryBatcher("ue_agent")
    for i in range(3000):
        b.add(["trial", i // 100, i % 100 + 1, f"G1_{i % 9}", i % 2, -60.0 - i / 1000, num(float("nan"))])
    msgs = b.flush(100.0, {"position_index": 29})
    assert len(msgs) > 1
    seen = []
    for j, m in enumerate(msgs):
        data = frame(m, Role.UE, 1, 2, j + 1, 0, 0, KEY)
        assert len(data) <= MAX_DATAGRAM
        body = decode(data, key=KEY, require_auth=True).message.json
        assert body["source"] == "ue_agent" and body["seq"] == j + 1
        assert (body["state"] is None) == (j < len(msgs) - 1)
        seen += body["events"]
    assert [e[1] * 100 + e[2] - 1 for e in seen] == list(range(3000))
    assert seen[0][6] is None and b.dropped == 0
    nxt = b.flush(100.05, {"position_index": 30})
    body = nxt[0].json
    assert len(nxt) == 1 and body["events"] == [] and body["t_prev"] == 100.0 and body["state"]["position_index"] == 30


def test_full_batch_asks_for_a_flush_and_oversized_or_overflowing_events_are_counted():
    b = TelemetryBatcher("controller", max_events=3, max_pending=6)
    assert [b.add(["x", i]) for i in range(3)] == [False, False, True]
    for i in range(3, 7):
        b.add(["x", i])  # the 7th waiting: the oldest go, the latest stay
    b.add(["kept", 0, "0" * 20_000])  # cannot travel alone
    msgs = b.flush(1.0)
    assert [e[1] for m in msgs for e in m.json["events"]] == [4, 5, 6]
    assert b.dropped == 5 and b.flush(2.0)[0].json["dropped"] == 5  # "so far": the next batch says it


def test_a_board_too_large_sends_no_configurations_and_its_batches_still_fit():
    from ris_core.net.telemetry import MAX_STATES_SENT, states_text

    assert states_text(np.ones(4096, dtype=np.uint8)) is None
    largest = np.arange(MAX_STATES_SENT) % 4
    b = TelemetryBatcher("controller")
    b.add(["kept", 0, states_text(largest)])
    for msg in b.flush(1.0, {"shown": states_text(largest), "kept": states_text(largest)}):
        assert len(frame(msg, Role.CONTROLLER, 1, 2, 1, 0, 0, KEY)) <= MAX_DATAGRAM
    assert b.dropped == 0 and decode_states(msg.json["state"]["kept"]).tolist() == largest.tolist()


def test_decimator_keeps_at_most_its_bound_per_batch_spread_over_the_batch():
    d = Decimator(per_batch=64)
    assert [d.keep(0) for _ in range(40)] == [True] * 40  # fewer than the bound: all of them
    kept = [d.keep(1) for _ in range(100)]  # first batch of a fast loop: stride 1, capped
    assert sum(kept) == 64 and kept[:64] == [True] * 64
    kept = [d.keep(2) for _ in range(100)]  # the next: stride 2 from the 100 offered, spread out
    assert d.stride == 2 and sum(kept) == 50 and kept[::2] == [True] * 50
    kept = [d.keep(3) for _ in range(1000)]  # a burst: still at most the bound
    assert sum(kept) == 64
    kept = [d.keep(4) for _ in range(1000)]
    assert d.stride == 16 and sum(kept) == 63 and kept.index(False) == 1
    kept = [d.keep(5) for _ in range(10)]  # the loop slows: the next batch follows
    assert sum(kept) == 1 and [d.keep(6) for _ in range(10)] == [True] * 10
    assert d.skipped == (100 - 64) + 50 + (1000 - 64) + (1000 - 63) + 9
    with pytest.raises(ValueError):
        Decimator(per_batch=0)


def test_schema_keeps_what_the_daemons_send_and_refuses_values_out_of_place():
    from ris_core.net.telemetry import TelemetryError, validate_batch

    ue = TelemetryBatcher("ue_agent")
    ue.add(["trial", 2, 1, "G1_1", 0, -61.0, None, 3.25])
    ue.add(["position", 2, -61.0, None, 2])
    ue.add(["sample", 7, 1.5, 0.6, 0.2, "hold", 0, -60.0, -59.5])
    ue.add(["kept", 2, encode_states([1, 0, 3])])
    state = {"step": "moving", "position_index": 3, "positions_total": 6, "threshold_dbm": -60.0, "trials": 2,
             "counters": {"retransmissions": 4, "drops": 0, "timeouts": 0, "silences": 0, "send_errors": 0}}
    (msg,) = ue.flush(10.0, state)
    assert validate_batch(msg.json) == msg.json  # a daemon's batch passes as sent
    # values the monitor does not read (a newer daemon's) are left out, not passed on unchecked
    newer = msg.json | {"extra": 1, "events": [["future", {"x": 1}], ["kept", 2, None, "more"]],
                        "state": state | {"html": "<b>", "counters": {"drops": 1, "other": "x"}}}
    kept = validate_batch(newer)
    assert "extra" not in kept and kept["events"] == [["kept", 2, None]]
    assert "html" not in kept["state"] and kept["state"]["counters"] == {"drops": 1}
    for bad in ({**msg.json, "source": "tool"}, {**msg.json, "seq": -1}, {**msg.json, "t": "10"},
                {**msg.json, "events": [[]]}, {**msg.json, "events": [["trial", 2, 1]]},
                {**msg.json, "events": [["trial", 2, 1, "G1_1", 0, "-61", None]]},
                {**msg.json, "events": [["kept", 2, "01G"]]}, {**msg.json, "state": []},
                {**msg.json, "state": {"counters": {"retransmissions": "1e309"}}},
                {**msg.json, "state": {"counters": {"timeouts": [1]}}},
                {**msg.json, "state": {"counters": [1]}}, {**msg.json, "state": {"phase": "\x1b[31m"}},
                {**msg.json, "state": {"positions_total": 2**60}}, {**msg.json, "t": 10**400},
                {**msg.json, "state": {"threshold_dbm": -10**400}}, [1]):
        with pytest.raises(TelemetryError):
            validate_batch(bad)
