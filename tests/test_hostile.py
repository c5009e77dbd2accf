"""Hostile input: thousands of random and mutated datagrams at every daemon's port, mid-scan.

The daemons stay up, the scan's rows equal the clean (simulated) run's, and every datagram is
dropped and counted exactly as the protocol's own decoder classifies it: ``malformed``,
``unauthenticated`` or ``dropped_unknown_peer``.

Without a key a *well-formed* request cannot be told from the real peer's (that is what
``network.key_file`` is for), so the unauthenticated run sends only what the decoder rejects plus
well-formed requests from a role with no configured address. With a key and ``require_auth`` no
filtering is needed: mutations of correctly tagged datagrams, forgeries tagged with another key
and untagged forgeries of every request from every role are all sent, and none gets through.
"""

from __future__ import annotations

import contextlib
import random
import socket
import struct
from collections.abc import Callable

import numpy as np

from ris_core.net.auth import AuthenticationError, generate_key
from ris_core.errors import ProtocolError
from ris_core.net.protocol import (
    MAX_DATAGRAM, Applied, Apply, Arrived, Feedback, Finished, FinishReason, Hello, HelloReply, Measure,
    Move, Nack, Readings, Role, StatusReply, StatusRequest, TrialReady, Trigger, WrongVersion, decode, encode,
)

from test_reliability_support import (
    DaemonSet, addresses, fast_config, pause, reference_rows, rows, run_config, start_three, status, wait_for,
    wait_positions,
)

N_PER_DAEMON = 1500
KEY_ENV = "RIS_TESTBED_TEST_KEY"


def _messages(n_elements: int) -> list:
    states = np.arange(n_elements) % 2
    return [
        Hello(), HelloReply(), StatusRequest(), StatusReply({"state": "idle", "n": 3}),
        Apply(7, states), Applied(7, states), Measure(1, 2, 5), Readings(1, 2, (-61.5, -60.25), -60.0),
        Move(3, (0.4, 0.1, 0.0)), Arrived(3, (0.4, 0.1, 0.0)), Trigger(4), TrialReady(4, 1, "G1_1"),
        Feedback(4, 1, True), Finished(4, 10, FinishReason.BUDGET), Nack(3, "stale"),
    ]


def _templates(rng: random.Random, n_elements: int, keys: list[bytes | None]) -> list[bytes]:
    out = []
    for msg in _messages(n_elements):
        for role in Role:
            for key in keys:
                out.append(encode(msg, role=role, boot_id=rng.randrange(1, 2**64), seq=rng.randrange(2**32),
                                  txn_id=rng.randrange(2**32), key=key))
    return out


def _mutate(rng: random.Random, data: bytes, others: list[bytes]) -> bytes:
    b = bytearray(data)
    kind = rng.randrange(9)
    if kind == 0:  # flip a few bits
        for _ in range(rng.randint(1, 4)):
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
    elif kind == 1:  # overwrite a few bytes
        for _ in range(rng.randint(1, 3)):
            b[rng.randrange(len(b))] = rng.randrange(256)
    elif kind == 2:  # truncate
        b = b[: rng.randrange(len(b))]
    elif kind == 3:  # append garbage
        b += rng.randbytes(rng.randint(1, 40))
    elif kind == 4:  # insert garbage
        i = rng.randrange(len(b) + 1)
        b[i:i] = rng.randbytes(rng.randint(1, 8))
    elif kind == 5:  # splice two datagrams
        other = rng.choice(others)
        b = b[: rng.randrange(len(b) + 1)] + other[rng.randrange(len(other) + 1):]
    elif kind == 6:  # lie about the payload length
        struct.pack_into(">H", b, 36, rng.randrange(2**16))  # v3 header: payload_len at 36
    elif kind == 7:  # another type, role, flags or instance byte
        b[rng.choice((3, 4, 5, 6, 7))] = rng.randrange(256)
    else:  # zero boot id or a wrong version
        if rng.random() < 0.5:
            b[8:16] = bytes(8)
        else:
            b[2] = rng.randrange(256)
    if bytes(b) == data:  # a mutation that changed nothing (a byte overwritten by itself)
        b[rng.randrange(len(b))] ^= 0x01
    return bytes(b)


def _garbage(rng: random.Random) -> bytes:
    r = rng.random()
    if r < 0.4:  # plain random bytes, sometimes too long for any datagram
        n = rng.choice((0, 1, 5, 23, 24, 25, 100, 600, MAX_DATAGRAM + rng.randint(1, 300)))
        return rng.randbytes(n)
    # header-shaped: the right magic and version (v3), the rest random
    header = struct.pack(">2sBBBBHQQIIIH", b"RT", 3, rng.randrange(256), rng.randrange(8), rng.randrange(4),
                         rng.randrange(4), rng.randrange(2**64), rng.randrange(2**64), rng.randrange(2**32),
                         rng.randrange(2**32), 0, rng.randrange(300))
    return header + rng.randbytes(rng.randrange(0, 340))


def hostile_datagrams(seed: int, n: int, n_elements: int, keys: list[bytes | None], *, mutate_only: bool) -> list[bytes]:
    """``n`` random, header-shaped and mutated datagrams (and, unless ``mutate_only``, the
    templates themselves: forgeries tagged with a wrong key or untagged)."""
    rng = random.Random(seed)
    templates = _templates(rng, n_elements, keys)
    out = []
    for _ in range(n):
        r = rng.random()
        if r < 0.3:
            out.append(_garbage(rng))
        elif r < 0.9 or mutate_only:
            out.append(_mutate(rng, rng.choice(templates), templates))
        else:
            out.append(rng.choice(templates))
    return out


def classify(data: bytes, key: bytes | None, require_auth: bool) -> str:
    """What the receiving endpoint must count for ``data``, by the decoder's own rules."""
    try:
        dg = decode(data, key=key, require_auth=require_auth)
    except AuthenticationError:
        return "unauthenticated"
    except WrongVersion:
        return "wrong_version"  # another protocol version, refused as such (one log line per source)
    except ProtocolError:
        return "malformed"
    if dg.sender_role == Role.DEVICE and dg.is_request:
        return "dropped_unknown_peer"  # no configured address for the role: never served
    return "valid"


def _send_paced(targets: dict[str, tuple[str, int]], batches: dict[str, list[bytes]],
                counted: Callable[[], dict[str, int]], expected_so_far: Callable[[str, int], int]) -> None:
    """Send the datagrams to every target in chunks, each chunk only once the daemons have counted
    the previous one, so the kernel's receive buffers never overflow (a drop there would be the
    kernel's, and the exact counts below would not hold)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        longest = max(len(v) for v in batches.values())
        for lo in range(0, longest, _CHUNK):
            for name, data in batches.items():
                for dgram in data[lo:lo + _CHUNK]:
                    s.sendto(dgram, targets[name])
            hi = lo + _CHUNK
            wait_for(lambda: all(v >= expected_so_far(n, hi) for n, v in counted().items()), 20,
                     "the daemons to count the hostile datagrams sent so far", poll_s=0.005)


_CHUNK = 64  # well below what a default receive buffer holds


def _run(tmp_path, *, key_hex: str | None):
    # ~5 ms per measurement: the scan outlasts the barrage
    # the emulator is held while the others are flooded: neither the controller's UE watchdog nor
    # a peer's patience may run out during that hold, however long a loaded machine makes it
    cfg = fast_config(points=(3, 3), max_trials=30, network={"rto_s": 0.02, "peer_timeout_s": 600.0},
                      emulator={"measurement_time_s": 0.001}, controller={"ue_timeout_s": 600.0})
    if key_hex:
        cfg["network"].update(key_env=KEY_ENV, require_auth=True)
    else:  # this case is about a daemon without a key: it must say so explicitly
        cfg["network"].update(key_file=None, require_auth=False)
    path = run_config(cfg, tmp_path / "run.yaml")
    key = bytes.fromhex(key_hex) if key_hex else None
    n_elements = 127
    if key is None:
        # the decoder rejects these, or they come from a role nobody serves
        candidates = hostile_datagrams(11, 3 * N_PER_DAEMON, n_elements, [None, bytes(range(32))], mutate_only=True)
        device = [encode(m, role=Role.DEVICE, boot_id=5 + i, seq=i, txn_id=i)
                  for i, m in enumerate(m for m in _messages(n_elements) if m.is_request)]
        candidates = [c for c in candidates if classify(c, None, False) != "valid"] + device * 10
    else:
        wrong = bytes.fromhex(generate_key())
        candidates = hostile_datagrams(12, 3 * N_PER_DAEMON, n_elements, [key, wrong, None], mutate_only=False)
        # a mutation cannot make a valid tag, and the unmutated templates are tagged with the
        # wrong key or not at all: only the unmutated templates tagged with the real key decode
        # (genuine datagrams of a key holder; test_auth_e2e replays real ones) and are left out
        candidates = [c for c in candidates if classify(c, key, True) in ("malformed", "unauthenticated")]
    rng = random.Random(5)
    rng.shuffle(candidates)
    targets = {n: a for n, a in addresses(path).items() if n != "tool"}
    per = len(candidates) // 3
    batches = {n: candidates[i * per:(i + 1) * per] for i, n in enumerate(targets)}
    kinds = ("malformed", "unauthenticated", "dropped_unknown_peer", "wrong_version")
    classes = {n: [classify(c, key, key is not None) for c in b] for n, b in batches.items()}
    expected = {n: {k: c.count(k) for k in kinds} for n, c in classes.items()}
    out = tmp_path / "out"
    with DaemonSet(path, tmp_path / "logs") as d:
        start_three(d, out, -50.0)
        wait_positions(out, 1)
        before = status(path)
        after: dict = {}

        def counted(names) -> Callable[[], dict[str, int]]:
            def count() -> dict[str, int]:
                st = status(path, names)
                return {n: sum(st[n]["counters"][k] - before[n]["counters"][k] for k in kinds) for n in names}
            return count

        # The ue-agent's and the controller's share while the emulator is held (SIGSTOP): the
        # scan waits on its measurements, so it cannot end before this barrage does, however
        # slowly the machine runs; the emulator's share after, mid-scan or once it has ended
        # (the emulator serves on either way).
        for names in (("ue_agent", "controller"), ("emulator",)):
            share = {n: batches[n] for n in names}
            with (pause(d, "emulator") if "emulator" not in names else contextlib.nullcontext()):
                _send_paced(targets, share, counted(names), lambda n, hi: len(batches[n][:hi]))
                if "ue_agent" in names:
                    assert d.procs["ue_agent"].poll() is None, "the scan ended before the barrage did"
                after.update(status(path, names))
        assert d.wait("ue_agent", 60) == 0, d.tail("ue_agent")
        st = status(path, ("emulator", "controller"))
        for name in ("emulator", "controller"):
            assert d.procs[name].poll() is None  # still up
        codes = d.stop()
    assert codes == {"emulator": 0, "controller": 0, "ue_agent": 0}
    for n in targets:  # each datagram counted once, under the class the decoder gives it
        for k in kinds:
            assert after[n]["counters"][k] - before[n]["counters"][k] == expected[n][k], (n, k)
    return path, out, st, expected, batches


def _check(tmp_path, path, out, st, expected):
    for name in ("emulator", "controller"):
        got = st[name]["counters"]
        for k, v in expected[name].items():
            assert got[k] == v, (name, k, got[k], v)  # and nothing else was dropped as such
        assert got["handler_errors"] == 0 and got["replayed"] == 0
    want_results, want_trace = reference_rows(path, tmp_path / "sim")
    assert rows(out / "results.csv") == want_results
    assert rows(out / "trace.csv") == want_trace
    ctl, emu = st["controller"], st["emulator"]
    assert emu["applied"] == ctl["config_id"]  # no forged configuration reached the RIS
    assert emu["configuration"] == ctl["kept"]
    assert ctl["trials"] == ctl["kept_flips"] + ctl["reverted"] == len(want_trace)
    for name in ("emulator", "controller", "ue_agent"):
        assert "Traceback" not in (tmp_path / "logs" / f"{name}.log").read_text()


def test_random_and_mutated_datagrams_without_a_key_are_dropped_and_counted(tmp_path):
    path, out, st, expected, batches = _run(tmp_path, key_hex=None)
    assert sum(len(b) for b in batches.values()) >= 3000
    for name in expected:
        assert expected[name]["malformed"] > 500 and expected[name]["dropped_unknown_peer"] > 0
        assert expected[name]["unauthenticated"] > 0  # tagged datagrams a keyless daemon cannot check
    _check(tmp_path, path, out, st, expected)


def test_random_mutated_and_forged_datagrams_with_require_auth_never_get_through(tmp_path, monkeypatch):
    key_hex = generate_key()
    monkeypatch.setenv(KEY_ENV, key_hex)  # network.key_env: the daemons and this test's status queries
    path, out, st, expected, batches = _run(tmp_path, key_hex=key_hex)
    assert sum(len(b) for b in batches.values()) >= 3000
    for name in expected:
        assert expected[name]["unauthenticated"] > 300 and expected[name]["malformed"] > 300
    _check(tmp_path, path, out, st, expected)
