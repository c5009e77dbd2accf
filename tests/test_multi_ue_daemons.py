"""Several UEs over UDP (issue 30): ``ue-agent --ue ID``, one process per UE, the controller and
the emulator serving every UE the config lists."""

from __future__ import annotations

import csv
import json
import socket
import time

import pytest

from daemon_harness import run_main, status
from test_reliability_support import wait_for
from ris_core.config import load_config, validate_config
from ris_testbed import procs
from ris_testbed.procs import DaemonSet, free_udp_ports, run_config
from ue_agent.daemon import main as ue_main


def multi_config(tmp_path, *, sharing: str = "joint", clock: str = "emulated", share: float = 0.3):
    """deploy/multi-ue.yaml's three crossing UEs, each path cut to its first ``share`` (about
    1 s at 0.3 m/s), on free loopback ports, with a key made beside the test's config."""
    cfg = {k: v for k, v in load_config("deploy/multi-ue.yaml").items() if not k.startswith("_")}
    cfg["controller"]["sharing"] = sharing
    cfg["emulator"]["clock"] = clock
    cfg["network"].update(key_file=None, peer_timeout_s=20.0)
    for ue, port in zip(cfg["ues"], free_udp_ports(len(cfg["ues"]))):
        (x0, y0, z0), (x1, y1, z1) = ue["points_m"]
        ue["points_m"] = [[x0, y0, z0], [x0 + (x1 - x0) * share, y0 + (y1 - y0) * share, z0]]
        ue["port"] = port
    cfg = validate_config(cfg, "<test>")
    return run_config(cfg, tmp_path / "run.yaml"), cfg


def rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_ue_option_names_a_listed_ue_or_is_one_line_and_nothing_recorded(tmp_path, capsys):
    path, cfg = multi_config(tmp_path)
    out = tmp_path / "out"
    ran = run_main(ue_main, ["--config", str(path), "--ue", "forklift", "--out", str(out)], capsys)
    assert ran.returncode == 2 and ran.stderr.count("\n") == 1, ran.stderr
    assert "--ue forklift" in ran.stderr and "agv1, agv2, hand" in ran.stderr and "Traceback" not in ran.stderr
    ran = run_main(ue_main, ["--config", str(path), "--out", str(out)], capsys)
    assert ran.returncode == 2 and "lists 3 UEs (agv1, agv2, hand)" in ran.stderr and "--ue ID" in ran.stderr
    assert not out.exists()  # refused before the run directory was touched
    single = {k: v for k, v in cfg.items() if k != "ues"}  # and the sweep keys that only a ues: list has
    single["experiment"] = {k: v for k, v in cfg["experiment"].items() if k not in ("ues_counts", "sharing_modes")}
    one = run_config(validate_config(single, "<test>"), tmp_path / "one.yaml")
    ran = run_main(ue_main, ["--config", str(one), "--ue", "agv1", "--out", str(out)], capsys)
    assert ran.returncode == 2 and "has no ues: list" in ran.stderr and ran.stderr.count("\n") == 1
    assert not out.exists()


def test_a_second_agent_claiming_a_served_ue_is_refused_and_the_first_keeps_its_records(tmp_path, capsys):
    path, cfg = multi_config(tmp_path)
    host, port = "127.0.0.1", cfg["ues"][1]["port"]
    first = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the agent serving agv2 already holds its address
    first.bind((host, port))
    try:
        ran = run_main(ue_main, ["--config", str(path), "--ue", "agv2", "--out", str(tmp_path / "second")], capsys)
    finally:
        first.close()
    assert ran.returncode == 2 and ran.stderr.count("\n") == 1, ran.stderr
    assert f"--ue agv2: {host}:{port} (ues[1]) is in use" in ran.stderr
    assert not (tmp_path / "second" / "run.json").exists()  # nothing recorded


def _run_three(tmp_path, path, cfg, timeout_s: float = 240.0):
    names = {u["id"]: f"ue_{u['id']}" for u in cfg["ues"]}
    for name in names.values():
        procs.DAEMONS.setdefault(name, "ue_agent.daemon")
    d = DaemonSet(path, tmp_path / "logs")
    t0 = time.monotonic()
    with d:
        d.start("emulator")
        d.start("controller")
        for ue, name in names.items():
            d.start(name, "--ue", ue, "--out", str(tmp_path / ue))
        codes = {ue: d.wait(name, timeout_s) for ue, name in names.items()}
        took_s = time.monotonic() - t0
        controller = status(path, ("controller",))["controller"]
    return codes, took_s, controller


@pytest.mark.parametrize("sharing", ["joint", "time_shared"])
def test_three_ue_agents_over_udp_each_record_their_own_rows(tmp_path, sharing):
    # the wall-clock path for time-shared UEs (each daemon its own clock); joint on the shared virtual
    # one (tests/test_multi_ue_vclock.py compares rows, this the columns and the counters)
    path, cfg = multi_config(tmp_path, sharing=sharing, clock="wall" if sharing == "time_shared" else "emulated")
    codes, _, controller = _run_three(tmp_path, path, cfg)
    assert codes == {"agv1": 0, "agv2": 0, "hand": 0}
    if sharing == "joint":  # the other UEs were invited over UDP (an Invite, not a Hello) and joined
        assert controller["sharing"]["invitations"] > 0 and controller["sharing"]["joint_adaptations"] > 0
    assert controller["trials"] > 0
    if sharing == "time_shared":
        # a UE's slot holds several of its trials (the emulator's sounder windows start with the
        # run, as the controller's frame does, not at the controller's own start)
        gaps = [float(b["t_s"]) - float(a["t_s"]) for ue in codes
                for a, b in zip(rows(tmp_path / ue / "timeline.csv"), rows(tmp_path / ue / "timeline.csv")[1:])
                if a["phase"] == b["phase"] == "trial" and int(b["trial"]) == int(a["trial"]) + 1]
        assert gaps and min(gaps) < cfg["controller"]["slot_s"]
    from ris_testbed.simulate_multi import MULTI_TIMELINE_COLUMNS

    for ue in codes:
        mine = rows(tmp_path / ue / "timeline.csv")
        assert mine and {r["ue_id"] for r in mine} == {ue}  # each UE's run directory is its own
        assert tuple(mine[0]) == MULTI_TIMELINE_COLUMNS  # the columns simulate writes
        log = (tmp_path / "logs" / f"ue_{ue}.log").read_text()
        assert "Traceback" not in log
    assert "Traceback" not in (tmp_path / "logs" / "controller.log").read_text()


def test_a_ue_agent_killed_mid_run_costs_the_others_nothing_but_its_part(tmp_path):
    """Joint sharing on the wall clock: one ue-agent is killed while the controller adapts; the
    other two complete (its bit is dropped after controller.ue_timeout_s, or it is counted out
    when its invitation goes unanswered), and the killed one's directory holds only its own rows."""
    path, cfg = multi_config(tmp_path, clock="wall", share=0.5)
    doc = load_config(path)
    doc["controller"]["ue_timeout_s"] = 0.5
    path = run_config({k: v for k, v in doc.items()}, tmp_path / "run.yaml")
    names = {u["id"]: f"ue_{u['id']}" for u in cfg["ues"]}
    for name in names.values():
        procs.DAEMONS.setdefault(name, "ue_agent.daemon")
    d = DaemonSet(path, tmp_path / "logs")
    with d:
        d.start("emulator")
        d.start("controller")
        for ue, name in names.items():
            d.start(name, "--ue", ue, "--out", str(tmp_path / ue))
        # killed once it has measured a trial: it is then in a joint adaptation (a UE measures
        # trials only in one), so the controller waits for its next bit or, that adaptation over,
        # invites it to the next. The controller's "adapting" alone was not enough: agv1 adapts
        # on its own before hand has even sent its StartRun, and a hand killed then is never
        # known to the controller, so nothing counts it out (CI failed on this, 0 + 0).
        hand = {"ue_agent": ("127.0.0.1", next(u["port"] for u in cfg["ues"] if u["id"] == "hand"))}
        wait_for(lambda: ((status(path, ("ue_agent",), peers=hand)["ue_agent"] or {}).get("trial") or 0) >= 1,
                 60, "hand's first trial")
        d.kill("ue_hand")
        codes = {ue: d.wait(names[ue], 120) for ue in ("agv1", "agv2")}
        controller = status(path, ("controller",))["controller"]
    assert codes == {"agv1": 0, "agv2": 0}
    sharing = controller["sharing"]
    assert controller["ue_timeouts"] + sharing["left"] >= 1  # the killed UE was counted out, one way or the other
    for ue in ("agv1", "agv2"):
        assert {r["ue_id"] for r in rows(tmp_path / ue / "timeline.csv")} == {ue}
    hand = tmp_path / "hand" / "timeline.csv"
    assert not hand.exists() or {r["ue_id"] for r in rows(hand)} <= {"hand"}


def test_a_ue_agent_whose_ues_differ_from_the_daemons_is_refused_in_one_line(tmp_path):
    """The UEs' list is part of the experiment StartRun carries: an agent started with another
    path for its UE is refused by the emulator and the controller (exit 2, nothing recorded)."""
    # the wall clock: on the shared virtual clock a lone agent would wait for the others to join
    # before its StartRun (tests/test_multi_ue_vclock.py has a refused agent there)
    path, cfg = multi_config(tmp_path, clock="wall")
    other = {k: v for k, v in load_config(path).items() if not k.startswith("_")}
    other["ues"][0]["points_m"][1][0] += 0.05  # agv1 drives elsewhere in the agent's copy only
    ports = {n: other["network"][n]["port"] for n in ("emulator", "controller", "ue_agent", "tool")}
    other_path = run_config(validate_config(other, "<test>"), tmp_path / "other.yaml", ports=ports)
    procs.DAEMONS.setdefault("ue_agv1", "ue_agent.daemon")
    d = DaemonSet(path, tmp_path / "logs")
    with d:
        d.start("emulator")
        d.start("controller")
        d.config_path = other_path  # this agent reads the other file
        d.start("ue_agv1", "--ue", "agv1", "--out", str(tmp_path / "agv1"))
        code = d.wait("ue_agv1", 60)
    log = (tmp_path / "logs" / "ue_agv1.log").read_text()
    assert code == 2 and "differs from the ue-agent's in" in log and "Traceback" not in log
    assert not (tmp_path / "agv1" / "timeline.csv").exists() or not rows(tmp_path / "agv1" / "timeline.csv")


def test_several_ues_on_the_emulated_clock_share_one_virtual_clock_and_the_wall_clock_does_not(tmp_path):
    """time_shared (and joint) UEs on the emulated clock are no longer refused: the daemons run on
    the emulator's shared virtual clock (tests/test_multi_ue_vclock.py runs them); on the wall
    clock, or with one UE (no ues:), every daemon keeps its own clock and endpoint as before."""
    from channel_emulator.core import Clock, EmulatorCore
    from channel_emulator.lanes import lanes_from_config
    from ris_core.model.ues import shared_clock, select_ue
    from ris_core.net.protocol import Role
    from ris_core.node.vclock import ClockedLink
    from ris_core.shell.clocked import clocked_link
    from ris_core.shell.daemon import Network

    for sharing in ("time_shared", "joint"):
        path, _ = multi_config(tmp_path, sharing=sharing, clock="emulated")
        cfg = load_config(path)  # as a daemon reads it (its key made beside it)
        assert shared_clock(cfg) and select_ue(cfg, "agv1")["instance"] == 0  # accepted, not refused
        lanes, windows = lanes_from_config(cfg, EmulatorCore.from_config(cfg))
        # a lane's clock is the caller's, which is the shared virtual clock (as simulate's net's)
        assert {lane.motion.clock for lane in lanes.values()} == {Clock.WALL} and len(lanes) == 3
        assert (windows is not None) == (sharing == "time_shared")
        net = Network.from_config(cfg, "controller")
        link = clocked_link(cfg, net, net.endpoint_core(Role.CONTROLLER))
        assert isinstance(link, ClockedLink) and link.get_timer() is None
        assert link.addresses[tuple(net.peers["emulator"])] == 0
        assert link.addresses[(cfg["ues"][2]["host"], cfg["ues"][2]["port"])] == 4  # UE 2 is participant 2 + 2
    wall = load_config(multi_config(tmp_path, sharing="time_shared", clock="wall")[0])
    assert not shared_clock(wall)
    lanes, _ = lanes_from_config(wall, EmulatorCore.from_config(wall))
    assert {lane.motion.clock for lane in lanes.values()} == {Clock.WALL}
    net = Network.from_config(wall, "controller")
    inner = net.endpoint_core(Role.CONTROLLER)
    assert clocked_link(wall, net, inner) is inner  # the wall clock: the endpoint itself, its timers its own
    single = {k: v for k, v in wall.items() if k != "ues"}
    single["emulator"] = {**wall["emulator"], "clock": "emulated"}
    assert not shared_clock(single)


def test_time_shared_on_the_wall_clock_a_ue_killed_while_holding_has_its_slots_released(tmp_path):
    """A UE that never adapts (its threshold far below anything it measures) says nothing to the
    controller while it holds; killed, its slots would be switched to for the rest of the run. At
    its slot the controller asks a UE quiet for controller.ue_timeout_s a Hello; unanswered, its
    slots are released (ris_controller/time_shared.py), and the others complete."""
    path, cfg = multi_config(tmp_path, sharing="time_shared", clock="wall", share=1.0)
    doc = load_config(path)
    doc["controller"]["ue_timeout_s"] = 0.5  # longer than a frame of three 0.1 s slots
    for ue in doc["ues"]:
        if ue["id"] == "hand":
            ue["threshold_dbm"] = -200.0  # holds for its whole path
    path = run_config({k: v for k, v in doc.items()}, tmp_path / "run.yaml")
    names = {u["id"]: f"ue_{u['id']}" for u in cfg["ues"]}
    for name in names.values():
        procs.DAEMONS.setdefault(name, "ue_agent.daemon")
    with DaemonSet(path, tmp_path / "logs") as d:
        d.start("emulator")
        d.start("controller")
        for ue, name in names.items():
            d.start(name, "--ue", ue, "--out", str(tmp_path / ue))

        def sharing():
            return (status(path, ("controller",))["controller"] or {}).get("sharing") or {}

        # hand started its run (the controller knows its address), held quiet and was asked twice
        wait_for(lambda: sharing().get("probes_of", {}).get("2", 0) >= 2, 60, "Hellos to the quiet hand")
        assert sharing()["released"] == 0  # alive and holding, it answered: its slots are its own
        d.kill("ue_hand")
        wait_for(lambda: sharing().get("released", 0) == 1, 60, "hand's slots released")
        codes = {ue: d.wait(names[ue], 120) for ue in ("agv1", "agv2")}
        final = sharing()
        controller = status(path, ("controller",))["controller"]
    assert codes == {"agv1": 0, "agv2": 0}
    # (a UE whose scan is over and whose agent exited goes the same way, its slots released too)
    assert final["released"] >= 1 and final["released_slots"] >= 1 and final["served_of"]["2"] == 0
    assert controller["ue_timeouts"] == final["released"]  # each counted as silent: no answer to its probe
    log = (tmp_path / "logs" / "controller.log").read_text()
    released = [json.loads(line) for line in log.splitlines() if "ue_unanswered_slots_released" in line]
    assert 2 in [r["instance"] for r in released] and "Traceback" not in log
