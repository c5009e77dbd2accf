"""With authentication on, datagrams recorded before a daemon restarted change nothing after it.

The replay window lives in memory, so a restarted daemon starts with an empty one. Protocol v2
names the receiver's boot in every datagram (``peer_boot_id``): everything recorded before the
restart was addressed to the previous boot and is refused, whichever daemon restarted
(docs/protocol.md §5). Each case records every datagram of a running scan, restarts one daemon,
resends everything recorded for it into the new process, and checks that nothing it does or
records changed, that each resent datagram was counted as refused, and that the scan ends with the
rows of a clean run.
"""

from __future__ import annotations

import contextlib
import socket
import time

import pytest

from ris_core.net.auth import generate_key
from ris_core.net.protocol import MsgType, decode
from ris_core.net.auth import load_key

from test_auth_e2e import recording
from test_reliability_support import (
    NAMES, ChaosThread, DaemonSet, addresses, fast_config, pause, reference_rows, rows, run_config, same_rows,
    start_three, status, wait_for, wait_positions,
)

REFUSED = ("stale_boot", "replayed")  # unknown_boot also counts each status query's first contact
# what must not move when the replay reaches each daemon
STATE = {
    "emulator": ("applied", "measurements", "moves", "config_id", "configuration"),
    "controller": ("triggers", "trials", "config_id", "kept", "state"),
    "ue_agent": ("position_index", "trial", "positions", "triggers", "trials"),
}


def _refused(st: dict) -> int:
    return sum(st["counters"][k] for k in REFUSED)


def wait_still(read, what: str, key=lambda v: v, quiet_s: float = 0.1, timeout_s: float = 20.0):
    """``read()`` once ``key`` of it has stayed the same for ``quiet_s``: what is in flight has
    arrived and been acted on (a condition with a deadline, not a guess of how long that takes)."""
    deadline = time.monotonic() + timeout_s
    value = read()
    since = time.monotonic()
    while time.monotonic() - since < quiet_s:
        assert time.monotonic() < deadline, f"timed out after {timeout_s} s waiting for {what} to settle"
        time.sleep(0.02)
        now = read()
        if key(now) != key(value):
            since = time.monotonic()
        value = now
    return value


@pytest.mark.parametrize("victim", ["emulator", "controller", "ue_agent"])
def test_datagrams_recorded_before_a_restart_are_refused_after_it(tmp_path, victim):
    key_file = tmp_path / "testbed.key"
    key_file.write_text(generate_key() + "\n")
    key_file.chmod(0o600)
    key = load_key(key_file)
    cfg = fast_config(points=(3, 3), max_trials=12, emulator={"measurement_time_s": 0.001})
    cfg["network"].update(key_file=str(key_file), require_auth=True)
    cfg["controller"]["state_file"] = str(tmp_path / "controller-state.json")
    path = run_config(cfg, tmp_path / "run.yaml")
    addrs = addresses(path)
    recorders, policy = recording()

    out = tmp_path / "out"
    ue_args = ("--threshold-dbm", "-50.0", "--out", str(out))
    with ChaosThread(addrs, policies=policy) as wire, DaemonSet(path, tmp_path / "logs") as d:
        extra = {n: wire.args_for(n) for n in NAMES}
        start_three(d, out, -50.0, extra=extra)
        wait_positions(out, 2)
        with contextlib.ExitStack() as held:
            if victim != "ue_agent":
                held.enter_context(pause(d, "ue_agent"))  # freeze the scan
            def recorded():
                return [data for (_, dst), rec in recorders.items() if dst == victim for data in rec.snapshot()]

            # the scan frozen, let what is in flight to the victim arrive (a running UE: take what is)
            captured = recorded() if victim == "ue_agent" else wait_still(recorded, "the datagrams in flight")
            assert len(captured) > 20
            old_boot = decode(captured[-1], key=key).peer_boot_id
            d.kill(victim)
            if victim == "ue_agent":
                # the new UE waits for its StartRun's answer while its peers are frozen
                held.enter_context(pause(d, "controller"))
                held.enter_context(pause(d, "emulator"))
                d.start("ue_agent", *ue_args, *extra["ue_agent"])
            else:
                d.start(victim, *extra[victim])
            settled = {"emulator": lambda st: st["applied"] >= 1,  # the controller pushed its configuration
                       "controller": lambda st: st["config_id"] >= 1,  # it showed its restored one
                       "ue_agent": lambda st: True}[victim]
            wait_for(lambda: (st := status(path, (victim,))[victim]) is not None and settled(st), 20,
                     f"the restarted {victim}")
            # what it settles into, with the datagrams it was still acting on done
            before = wait_still(lambda: status(path, (victim,))[victim], f"the restarted {victim}",
                                key=lambda st: [st[k] for k in STATE[victim]] + [_refused(st)])
            assert before["counters"]["peer_restarts"] == 0  # a new process
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                s.bind(("127.0.0.1", 0))
                for i, data in enumerate(captured):
                    s.sendto(data, addrs[victim])
                    if i % 50 == 49:
                        time.sleep(0.005)  # stay far below what a receive buffer holds
            # a first contact (addressed to no boot yet) is refused as unknown_boot, answered
            # WRONG_BOOT to the configured address; all else was addressed to the previous boot
            # (a Hello needs no boot: its replay, if the window takes it, is answered HelloReply)
            headers = [decode(data, key=key) for data in captured]
            first = sum(1 for dg in headers if dg.peer_boot_id == 0 and dg.msg_type is not MsgType.HELLO)
            hello = sum(1 for dg in headers if dg.msg_type is MsgType.HELLO)
            expect = len(captured) - first - hello
            wait_for(lambda: _refused(status(path, (victim,))[victim]) - _refused(before) >= expect,
                     20, "every recorded datagram to be refused")
            # and nothing more still on its way in (a refusal counted late would be counted here)
            after = wait_still(lambda: status(path, (victim,))[victim], "the refusals",
                               key=lambda st: [st[k] for k in STATE[victim]] + [_refused(st)])
            assert expect <= _refused(after) - _refused(before) <= expect + hello  # each counted once
            assert after["counters"]["unknown_boot"] - before["counters"]["unknown_boot"] >= first
            assert after["counters"]["handler_errors"] == 0 and after["counters"]["malformed"] == 0
            for k in STATE[victim]:
                assert after[k] == before[k], (victim, k)  # nothing acted on
        assert d.wait("ue_agent", 90) == 0, d.tail("ue_agent")
        st = status(path, ("emulator", "controller"))
        d.stop()
    assert old_boot != 0  # what was recorded was addressed to the previous boot
    assert st["emulator"]["configuration"] == st["controller"]["kept"]
    results = rows(out / "results.csv")
    assert len(results) == 9 and len({(r["x_m"], r["y_m"]) for r in results}) == 9  # every position once
    if victim != "controller":
        # A restarted emulator is given the configuration and the position again; a restarted UE
        # resumes from the configuration kept after its last recorded position (StartRun): either
        # way the rows of a clean run (up to float rounding of a channel recomputed from scratch).
        want_results, want_trace = reference_rows(path, tmp_path / "sim")
        assert same_rows(results, want_results, tol=2e-6)
        assert same_rows(rows(out / "trace.csv"), want_trace, tol=2e-6)
