"""Silent peers, and the status every daemon reports.

- a UE that goes silent mid-adaptation: after ``controller.ue_timeout_s`` the controller aborts
  the adaptation and the RIS shows the kept configuration again;
- a silent peer is a warning naming its address, retried with backoff, and after
  ``network.peer_timeout_s`` an exit with status 1 and a message naming the address, never a hang;
- ``ris-testbed status`` prints every daemon's counters and state.
"""

from __future__ import annotations

import asyncio
import json
import socket
import time

import pytest

from ris_core.config import load_config
from ris_core.shell.daemon import Network
from ris_core.net.protocol import Feedback, Finished, FinishReason, Nack, NackCode, Role, TrialReady, Trigger, encode
from ris_core.shell.udp import COUNTER_NAMES, UdpEndpoint
from ris_testbed.status import query_status

from test_reliability_support import (
    DaemonSet, addresses, fast_config, pause, run_config, start_three, wait_positions,
)


async def test_ue_silent_mid_adaptation_aborts_and_restores_the_kept_configuration(tmp_path):
    cfg = fast_config(controller={"ue_timeout_s": 0.4})
    path = run_config(cfg, tmp_path / "run.yaml")
    loaded = load_config(path)
    net = Network.from_config(loaded, "ue_agent")
    with DaemonSet(path, tmp_path / "logs") as d:
        d.start("emulator")
        d.start("controller")
        # this test is the UE: it binds the ue-agent's address, where the controller replies
        ue = await UdpEndpoint.create(*net.bind, Role.UE, key=net.key, require_auth=net.require_auth)
        try:
            async def ask(msg):
                return (await ue.request(net.peers["controller"], msg, max_tries=8)).message

            async def show():
                st = await query_status(loaded, ("emulator", "controller"), timeout_s=2.0)
                return st["emulator"], st["controller"]

            # the controller's start shows its initial configuration: wait for it to be on the RIS
            # (a loaded machine may answer the status before the first Apply has arrived)
            deadline = time.monotonic() + 10.0
            while True:
                emu, ctl = await show()
                if emu["configuration"] == ctl["kept"] or time.monotonic() > deadline:
                    break
                await asyncio.sleep(0.05)
            kept_before = ctl["kept"]
            assert emu["configuration"] == kept_before
            # read before the Trigger is sent: the controller arms its watchdog after that, so the
            # time until the abort is seen is at least ue_timeout_s however the test is scheduled
            started = time.monotonic()
            reply = await ask(Trigger(1))
            assert isinstance(reply, TrialReady) and reply.trial == 1
            emu, ctl = await show()
            assert ctl["state"] == "adapting"
            assert ctl["ue_timeouts"] == 0  # not at once: the trial is under way before the watchdog acts
            assert emu["configuration"] != kept_before  # trial 1's candidate is shown
            # ... and the UE says nothing more
            deadline = started + 30.0  # a polling deadline: a controller that waits forever fails here
            while (await show())[1]["state"] == "adapting":
                assert time.monotonic() < deadline, "the controller waits for a silent UE forever"
                await asyncio.sleep(0.05)
            emu, ctl = await show()
            assert ctl["ue_timeouts"] == 1 and ctl["aborted"] == 1 and ctl["trials"] == 1
            assert ctl["kept"] == kept_before  # no bit arrived: nothing was kept
            assert emu["configuration"] == kept_before  # and the RIS shows it again
            # the UE comes back with the bit of the aborted trial: refused, nothing changes
            late = await ask(Feedback(1, 1, False))
            assert isinstance(late, Nack) and late.code == NackCode.STALE
            assert (await show())[1]["kept"] == kept_before
            # a new trigger starts a fresh adaptation, which completes normally
            reply = await ask(Trigger(2))
            while isinstance(reply, TrialReady):
                reply = await ask(Feedback(2, reply.trial, True))
            assert isinstance(reply, Finished) and reply.trials == cfg["controller"]["max_trials"]
            emu, ctl = await show()
            assert ctl["state"] == "idle" and ctl["kept"] == kept_before == emu["configuration"]
        finally:
            await ue.close()
    log = (tmp_path / "logs" / "controller.log").read_text()
    assert '"event": "ue_silent_adaptation_aborted"' in log


async def test_a_slow_ris_is_not_a_silent_ue(tmp_path):
    """The watchdog times the UE, not the controller: a RIS that takes longer to switch than
    ``ue_timeout_s`` delays every reply, and a UE answering at once must still be served to the
    end of its adaptation."""
    cfg = fast_config(max_trials=3, controller={"ue_timeout_s": 0.4}, emulator={"switching_time_s": 0.5})
    path = run_config(cfg, tmp_path / "run.yaml")
    loaded = load_config(path)
    net = Network.from_config(loaded, "ue_agent")
    with DaemonSet(path, tmp_path / "logs") as d:
        d.start("emulator")
        d.start("controller")
        ue = await UdpEndpoint.create(*net.bind, Role.UE, key=net.key, require_auth=net.require_auth)
        try:
            async def ask(msg):
                return (await ue.request(net.peers["controller"], msg, max_tries=12)).message

            reply = await ask(Trigger(1))
            while isinstance(reply, TrialReady):
                reply = await ask(Feedback(1, reply.trial, reply.trial == 2))
            assert isinstance(reply, Finished) and reply.reason == FinishReason.BUDGET and reply.trials == 3
            # a watchdog that fired while a trial was applied stays quiet: asked throughout the
            # 0.5 s after the end (longer than ue_timeout_s), never an abort
            quiet_until = time.monotonic() + 0.5
            while True:
                st = (await query_status(loaded, ("controller",), timeout_s=2.0))["controller"]
                assert st["ue_timeouts"] == 0 and st["aborted"] == 0 and st["kept_flips"] == 2
                if time.monotonic() >= quiet_until:
                    break
                await asyncio.sleep(0.05)
        finally:
            await ue.close()


async def test_a_ue_retransmitting_because_our_reply_was_lost_is_not_silent(tmp_path):
    """The UE's copies of a Feedback already answered (the reply lost) are served from the reply
    cache without reaching the controller's handler; they still show the UE is alive."""
    cfg = fast_config(controller={"ue_timeout_s": 0.4})
    path = run_config(cfg, tmp_path / "run.yaml")
    loaded = load_config(path)
    net = Network.from_config(loaded, "ue_agent")
    with DaemonSet(path, tmp_path / "logs") as d:
        d.start("emulator")
        d.start("controller")
        ue = await UdpEndpoint.create(*net.bind, Role.UE, key=net.key, require_auth=net.require_auth)
        try:
            ctl_addr = net.peers["controller"]
            assert isinstance((await ue.request(ctl_addr, Trigger(1))).message, TrialReady)
            answered = await ue.request(ctl_addr, Feedback(1, 1, True))
            assert isinstance(answered.message, TrialReady) and answered.message.trial == 2

            async def controller():
                return (await query_status(loaded, ("controller",), timeout_s=2.0))["controller"]

            before = (await controller())["counters"]["duplicates"]
            # pretend that reply never arrived: the same request again, every 0.1 s, for 3 x ue_timeout_s
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                for seq in range(12):
                    # tagged like the UE's own copies (authentication is on by default); fresh seqs
                    s.sendto(encode(Feedback(1, 1, True), role=Role.UE, boot_id=ue.boot_id, seq=1000 + seq,
                                    txn_id=answered.txn_id, peer_boot_id=answered.boot_id, key=net.key), ctl_addr)
                    await asyncio.sleep(0.1)
            st = await controller()
            assert st["state"] == "adapting" and st["ue_timeouts"] == 0 and st["trial"] == 2
            assert st["counters"]["duplicates"] - before >= 10 and st["trials"] == 2
            # and now it is silent: the watchdog ends the adaptation (waited for, not slept on)
            deadline = time.monotonic() + 10.0
            while (st := await controller())["state"] != "idle":
                assert time.monotonic() < deadline, "the controller waits for a silent UE forever"
                await asyncio.sleep(0.05)
            assert st["state"] == "idle" and st["ue_timeouts"] == 1
        finally:
            await ue.close()


def _silent_config(tmp_path, **network):
    # rto 10 ms, 4 tries: the first warning comes after ~0.3 s, the give-up after peer_timeout_s
    return run_config(fast_config(network={"peer_timeout_s": 1.5, "rto_s": 0.01, "max_tries": 4, **network}),
                      tmp_path / "run.yaml")


@pytest.mark.parametrize("daemon", ["controller", "ue_agent"])
def test_a_silent_emulator_is_a_warning_then_exit_1_naming_its_address(tmp_path, daemon):
    path = _silent_config(tmp_path)
    host, port = addresses(path)["emulator"]  # nobody listens there
    with DaemonSet(path, tmp_path / "logs") as d:
        if daemon == "ue_agent":
            # the UE starts its run with the controller (here one whose RIS needs no emulator),
            # then moves: the emulator's positioner is the first silent peer it meets
            cfg = load_config(path)
            cfg["drivers"]["ris"] = {"type": "static"}
            d.config_path = run_config(cfg, tmp_path / "run-static.yaml")
            host, port = addresses(d.config_path)["emulator"]
            d.start("controller")
        extra = ("--out", str(tmp_path / "out")) if daemon == "ue_agent" else ()
        d.start(daemon, *extra)
        code = d.wait(daemon, 30)  # a daemon that hung instead of giving up fails here
    assert code == 1
    log = (tmp_path / "logs" / f"{daemon}.log").read_text()
    events = [json.loads(line) for line in log.splitlines() if line.startswith("{")]
    # it gave up: its last event is the error that names the silent peer
    assert events[-1]["level"] == "error" and f"{host}:{port} did not answer" in events[-1]["error"]
    warnings = [e for e in events if e["event"] == "peer_silent" and e.get("peer") == f"{host}:{port}"]
    assert warnings and all(e["level"] == "warning" for e in warnings)
    assert f"channel-emulator at {host}:{port} did not answer for 1.5 s" in log
    assert "Traceback" not in log


def test_a_silent_controller_is_a_warning_then_ue_agent_exit_1_naming_its_address(tmp_path):
    path = _silent_config(tmp_path)
    host, port = addresses(path)["controller"]
    out = tmp_path / "out"
    with DaemonSet(path, tmp_path / "logs") as d:
        start_three(d, out, -50.0)
        wait_positions(out, 1)
        with pause(d, "controller"):  # alive but silent
            code = d.wait("ue_agent", 30)  # an agent that hung instead of giving up fails here
    log = (tmp_path / "logs" / "ue_agent.log").read_text()
    events = [json.loads(line) for line in log.splitlines() if line.startswith("{")]
    assert code == 1 and events[-1]["level"] == "error" and f"{host}:{port} did not answer" in events[-1]["error"]
    assert f'"peer": "{host}:{port}"' in log and '"event": "peer_silent"' in log
    assert f"ris-controller at {host}:{port} did not answer for 1.5 s" in log
    assert "Traceback" not in log


def test_status_command_prints_every_daemons_counters_and_state(tmp_path, capsys):
    from daemon_harness import run_main
    from ris_testbed.cli import main as cli_main

    # 10 ms per measurement: the scan lasts long enough to be asked in the middle of it
    cfg = fast_config(points=(3, 3), max_trials=100, emulator={"measurement_time_s": 0.002})
    path = run_config(cfg, tmp_path / "run.yaml")
    out = tmp_path / "out"
    # `ris-testbed status`, the command's main in this process (a query: no signal or process of
    # its own matters), asked while the daemons run
    cmd = ["status", "--config", str(path)]
    with DaemonSet(path, tmp_path / "logs") as d:
        start_three(d, out, -50.0)
        wait_positions(out, 1)
        text = run_main(cli_main, cmd, capsys)
        js = run_main(cli_main, [*cmd, "--json"], capsys)
        assert d.procs["ue_agent"].poll() is None, "the scan ended before status was asked"
    assert text.returncode == 0, text.stderr
    lines = text.stdout.splitlines()
    for title, state in (("channel-emulator", "ready"), ("ris-controller", None), ("ue-agent", None)):
        head = next(line for line in lines if line.startswith(title))
        assert "no answer" not in head
        if state:
            assert head.split()[-1] == state
    for counter in ("datagrams_in", "datagrams_out", "malformed", "unauthenticated", "replayed",
                    "retransmissions", "trials"):
        assert any(line.split()[0] == counter for line in lines if line.startswith("    ")), counter
    assert js.returncode == 0, js.stderr
    st = json.loads(js.stdout)
    for name in ("emulator", "controller", "ue_agent"):
        assert set(COUNTER_NAMES) <= set(st[name]["counters"])
        assert st[name]["counters"]["datagrams_in"] > 0 and st[name]["counters"]["datagrams_out"] > 0
        assert st[name]["state"]
    assert st["controller"]["state"] in ("idle", "adapting") and st["controller"]["trials"] > 0
    assert st["ue_agent"]["state"] in ("moving", "measuring", "triggered", "trial", "waiting", "final")
    assert st["ue_agent"]["trials"] > 0 and st["ue_agent"]["positions"] >= 1
