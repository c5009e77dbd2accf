"""Authentication end to end: three daemons with a shared key and ``require_auth``.

Real datagrams are captured on the wire (recording relays on every link) and sent again,
reflected back at their sender, forged with another key and sent without a tag. None changes
the RIS or a result, each is counted, and the key shows up in no log and no result file.
"""

from __future__ import annotations

import argparse
import socket
import stat
import threading
import time

import numpy as np
import pytest

from ris_core.net.auth import generate_key, load_key
from ris_core.errors import ConfigError
from ris_core.net.protocol import Apply, Feedback, Move, Readings, Role, TrialReady, Trigger, decode, encode
from ris_testbed.chaos import FaultPolicy

from test_reliability_support import (
    NAMES, ChaosThread, DaemonSet, addresses, fast_config, reference_rows, rows, run_config, start_three, status,
    wait_for, wait_positions,
)



class Recorder(FaultPolicy):
    """A lossless policy that keeps a copy of every datagram it passes on."""

    def __init__(self, dest: str) -> None:
        super().__init__()
        self.dest = dest
        self.seen: list[bytes] = []
        self._lock = threading.Lock()

    def decide(self, now, datagram):
        with self._lock:
            self.seen.append(bytes(datagram))
        return super().decide(now, datagram)

    def snapshot(self) -> list[bytes]:
        with self._lock:
            return list(self.seen)


def recording() -> tuple[dict[tuple[str, str], Recorder], object]:
    """``(recorders, policies)``: a ChaosThread ``policies`` factory whose every direction is a
    Recorder, kept in ``recorders`` by (sender, receiver)."""
    recorders: dict[tuple[str, str], Recorder] = {}

    def policies(src: str, dst: str) -> Recorder:
        recorders[(src, dst)] = Recorder(dst)
        return recorders[(src, dst)]

    return recorders, policies


def _keygen(capsys, *args):
    """``ris-testbed keygen`` in this process (tests/daemon_harness.py: run_main): a command that
    writes a file and a line, where no process is under test."""
    from daemon_harness import run_main
    from ris_testbed.cli import main as cli_main

    return run_main(cli_main, ["keygen", *args], capsys)


def test_keygen_writes_a_private_key_file_and_never_prints_the_key(tmp_path, capsys, monkeypatch):
    # the default file is the one deploy/testbed.yaml names, under the (here: test's) home
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.chdir(tmp_path)
    run = _keygen(capsys)
    assert run.returncode == 0, run.stderr
    path = tmp_path / ".config" / "ris-testbed" / "testbed.key"
    assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    text = path.read_text()
    assert len(text.strip()) == 64 and text.endswith("\n")
    key = load_key(path)
    assert len(key) == 32 and key.hex() == text.strip()
    assert text.strip() not in run.stdout + run.stderr and path.name in run.stdout
    # an existing key is never replaced by accident
    again = _keygen(capsys, "--out", str(path))
    assert again.returncode == 2 and "Traceback" not in again.stderr
    assert "exists" in again.stderr and str(path) in again.stderr and len(again.stderr.strip().splitlines()) == 1
    assert path.read_text() == text
    # --force replaces it (in process: the command's own function, no CLI start-up)
    from ris_testbed.keygen import cmd_keygen

    assert cmd_keygen(argparse.Namespace(out=str(path), force=True)) == 0
    assert path.read_text() != text and stat.S_IMODE(path.stat().st_mode) == 0o600
    assert path.read_text().strip() not in "".join(capsys.readouterr())
    with pytest.raises(ConfigError, match="cannot create key file"):
        cmd_keygen(argparse.Namespace(out=str(tmp_path / "no-such-dir" / "k"), force=False))


def _forgeries(wrong_key: bytes, n_elements: int) -> dict[str, list[bytes]]:
    """Plausible datagrams for every daemon, from the role it trusts: tagged with another key, and
    untagged. Each would change the RIS or a result if it got through."""
    boot = int(time.time() * 1e6) + 10**9  # newer than any real boot
    forged: dict[str, list[bytes]] = {"emulator": [], "controller": [], "ue_agent": []}
    for i in range(20):
        for key in (wrong_key, None):
            def enc(msg, role):
                return encode(msg, role=role, boot_id=boot + i, seq=i + 1, txn_id=1000 + i, key=key)

            forged["emulator"].append(enc(Apply(99, np.ones(n_elements, dtype=np.uint8)), Role.CONTROLLER))
            forged["emulator"].append(enc(Move(i, (0.9, 0.9, 0.0)), Role.UE))
            forged["controller"].append(enc(Trigger(100 + i), Role.UE))
            forged["controller"].append(enc(Feedback(1 + i, 1, False, True), Role.UE))
            forged["ue_agent"].append(enc(TrialReady(1 + i, 1, "G1_1"), Role.CONTROLLER))
            forged["ue_agent"].append(enc(Readings(i, 0, (-20.0,) * 5, -20.0), Role.EMULATOR))
    return forged


def test_forged_replayed_and_unauthenticated_datagrams_change_nothing_and_are_counted(tmp_path, capsys):
    key_file = tmp_path / "keys" / "testbed.key"
    key_file.parent.mkdir()
    made = _keygen(capsys, "--out", str(key_file))
    assert made.returncode == 0, made.stderr
    key = load_key(key_file)
    cfg = fast_config(points=(3, 3), max_trials=30, network={"rto_s": 0.02},
                      emulator={"measurement_time_s": 0.001})
    cfg["network"].update(key_file=str(key_file), require_auth=True)
    path = run_config(cfg, tmp_path / "run.yaml")
    addrs = addresses(path)
    recorders, policy = recording()

    out = tmp_path / "out"
    sent = {n: {"replayed": 0, "unauthenticated": 0} for n in NAMES}
    with ChaosThread(addrs, policies=policy) as wire, DaemonSet(path, tmp_path / "logs") as d:
        debug = ["--log-level", "debug"]  # the most a daemon ever logs
        start_three(d, out, -50.0, extra={n: wire.args_for(n) + debug for n in NAMES})
        # What was sent before every daemon was up may never have arrived (e.g. the emulator's
        # hello to a controller not started yet): sending that later is a late delivery, which the
        # window accepts once, not a replay. Everything from here on has arrived.
        first = {link: len(rec.snapshot()) for link, rec in recorders.items()}
        wait_positions(out, 1)
        before = status(path)
        attack: list[tuple[str, bytes, str]] = []
        for (src, dst), rec in recorders.items():
            captured = rec.snapshot()[first[(src, dst)]:]
            assert captured, f"nothing captured from {src} to {dst}"
            # sent again to its receiver; a first contact (addressed to no boot yet) is only ever
            # answered WRONG_BOOT, and counted with the tools' first contacts: not counted here
            attack += [(dst, data, "replayed" if decode(data, key=key).peer_boot_id else "first_contact")
                       for data in captured[-150:]]
            attack += [(src, data, "replayed") for data in captured[-10:]]  # reflected back at its sender
        for dst, datagrams in _forgeries(bytes.fromhex(generate_key()), 127).items():
            attack += [(dst, data, "unauthenticated") for data in datagrams]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            for i, (dst, data, kind) in enumerate(attack):
                s.sendto(data, addrs[dst])
                if kind != "first_contact":
                    sent[dst][kind] += 1
                if i % 50 == 49:
                    time.sleep(0.005)  # stay far below what a receive buffer holds

        def delta(st, n, k):
            # a replay is refused by the replay window, or (addressed to a boot the receiver no
            # longer has, or to none: the first contact) by the boot check
            ks = ("replayed", "stale_boot") if k == "replayed" else (k,)
            return sum(st[n]["counters"][c] - before[n]["counters"][c] for c in ks)

        wait_for(lambda: all(delta(status(path), n, k) >= v for n in NAMES for k, v in sent[n].items()), 20,
                 "the daemons to count the replays and forgeries", poll_s=0.1)
        after = status(path)
        assert d.procs["ue_agent"].poll() is None, "the scan ended before the attack did"
        assert d.wait("ue_agent", 60) == 0, d.tail("ue_agent")
        st = status(path, ("emulator", "controller"))
        codes = d.stop()
    assert codes == {"emulator": 0, "controller": 0, "ue_agent": 0}
    for n in NAMES:
        for k, v in sent[n].items():
            assert delta(after, n, k) == v, (n, k)  # every one counted, once
        assert after[n]["counters"]["malformed"] == 0

    # nothing changed: the rows of a clean run, each configuration applied once, the RIS as kept
    want_results, want_trace = reference_rows(path, tmp_path / "sim")
    assert rows(out / "results.csv") == want_results
    assert rows(out / "trace.csv") == want_trace
    emu, ctl = st["emulator"], st["controller"]
    assert emu["applied"] == ctl["config_id"] and emu["configuration"] == ctl["kept"]
    assert ctl["trials"] == ctl["kept_flips"] + ctl["reverted"] == len(want_trace)
    assert ctl["stale_feedback"] == 0 and ctl["triggers"] == len([r for r in want_results if int(r["trials"])])

    # the key is in no log, no result and no other file the run wrote
    needles = [key.hex().encode(), key.hex().upper().encode(), bytes(key)]
    files = [p for p in tmp_path.rglob("*") if p.is_file() and p != key_file and "sim" not in p.parts]
    assert any(p.suffix == ".log" for p in files) and any(p.name == "results.csv" for p in files)
    for p in files:
        data = p.read_bytes()
        assert not any(nd in data for nd in needles), f"the key leaked into {p}"
    assert '"level": "debug"' in (tmp_path / "logs" / "emulator.log").read_text()
    assert key.hex() not in str(after).lower()
