"""Several UEs over UDP on the shared virtual clock (issue 30's bar): three ``ue-agent --ue ID``
processes, the controller and the emulator on the emulated clock write ``simulate``'s rows, row
for row, in both sharing modes (ris_core/node/vclock.py)."""

from __future__ import annotations

import csv
import json
import math
import signal

import pytest

from daemon_harness import status
from ris_core.config import load_config, validate_config
from ris_testbed import procs
from ris_testbed.procs import DaemonSet, run_config
from ris_testbed.simulate_multi import MULTI_TIMELINE_COLUMNS, run_multi_simulation
from test_multi_ue_daemons import multi_config
from test_reliability_support import wait_for


def _rows(path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _names(cfg) -> dict[str, str]:
    names = {u["id"]: f"ue_{u['id']}" for u in cfg["ues"]}
    for name in names.values():
        procs.DAEMONS.setdefault(name, "ue_agent.daemon")
    return names


def _simulated(tmp_path, cfg) -> list[dict]:
    alg = cfg["controller"]["algorithm"]
    run_multi_simulation(cfg, tmp_path / "sim", algorithms=[alg])
    return [r for r in _rows(tmp_path / "sim" / "timeline.csv") if r["strategy"] == alg]


def _daemon_rows(tmp_path, path, cfg) -> dict[str, list[dict]]:
    names = _names(cfg)
    with DaemonSet(path, tmp_path / "logs") as d:
        _start_all(d, tmp_path, names)
        codes = {ue: d.wait(name, 120) for ue, name in names.items()}
    logs = {ue: (tmp_path / "logs" / f"{name}.log").read_text() for ue, name in names.items()}
    assert codes == dict.fromkeys(names, 0), logs
    return {ue: _rows(tmp_path / ue / "timeline.csv") for ue in names}


@pytest.mark.parametrize("sharing", ["joint", "time_shared"])
def test_three_ue_agents_on_the_emulated_clock_write_simulates_rows(tmp_path, sharing):
    path, cfg = multi_config(tmp_path, sharing=sharing, clock="emulated", share=0.3)
    simulated = _simulated(tmp_path, cfg)
    got = _daemon_rows(tmp_path, path, cfg)
    for ue, mine in got.items():
        theirs = [r for r in simulated if r["ue_id"] == ue]
        assert tuple(mine[0]) == MULTI_TIMELINE_COLUMNS
        assert len(theirs) > 10 and any(r["phase"] == "trial" for r in theirs)  # the UE adapted
        assert mine == theirs, (ue, next((a, b) for a, b in zip(mine, theirs) if a != b) if len(mine) == len(theirs)
                                else (len(mine), len(theirs)))
        # and its kept configurations, where each changed: simulate's kept.csv names the UE
        kept = [{k: r[k] for k in ("t_s", "tick", "kept")} for r in _rows(tmp_path / "sim" / "kept.csv")
                if r["ue_id"] == ue]
        assert len(kept) >= 2 and _rows(tmp_path / ue / "kept.csv") == kept, ue


def _kill_config(tmp_path, sharing: str, peer_timeout_s: float = 8.0):
    """Full paths; 8 s of wall time for a turn before a UE counts as dead (a loaded machine is not a
    dead daemon, and agv1 is held while a killed agent starts again); the controller's per-UE
    watchdog at 0.5 s of virtual time, within the paths."""
    path, cfg = multi_config(tmp_path, sharing=sharing, clock="emulated", share=1.0)
    doc = {k: v for k, v in load_config(path).items()}
    doc["network"]["peer_timeout_s"] = peer_timeout_s
    doc["controller"]["ue_timeout_s"] = 0.5
    path = run_config(doc, tmp_path / "run.yaml")
    return path, load_config(path)


def _dropped_at(tmp_path) -> float:
    """The virtual instant the emulator dropped the dead UE (its virtual_clock_dropped line)."""
    for line in (tmp_path / "logs" / "emulator.log").read_text().splitlines():
        if "virtual_clock_dropped" in line:
            return float(json.loads(line)["now_s"])
    raise AssertionError("no virtual_clock_dropped line in the emulator's log")


def _well_formed(rows: list[dict], ue: str) -> None:
    assert rows and all(tuple(r) == MULTI_TIMELINE_COLUMNS and r["ue_id"] == ue for r in rows)
    times = [float(r["t_s"]) for r in rows]
    assert times == sorted(times) and all(math.isfinite(float(r["power_dbm"])) for r in rows)


def _start_all(d, tmp_path, names) -> None:
    d.start("emulator")
    d.start("controller")
    for ue, name in names.items():
        d.start(name, "--ue", ue, "--out", str(tmp_path / ue))


@pytest.mark.parametrize("sharing", ["joint", "time_shared"])
def test_a_ue_agent_killed_under_the_virtual_clock_costs_the_others_nothing_but_its_part(tmp_path, sharing):
    """A UE that dies does not hang the others nor stop the run: the emulator's watchdog
    (network.peer_timeout_s of wall time without its turn's report) drops it from the schedule in
    one line, and virtual time goes on; the controller, told in a LOST turn, counts it out at once
    (never invited again under joint, its slots released under time_shared). The other two
    complete (exit 0), simulate's rows up to the drop, then records of their own; the killed UE's
    directory keeps the rows it recorded, simulate's. Started again mid-run, it is refused in one
    line (exit 2): under the shared clock a UE does not rejoin (docs/reliability.md)."""
    path, cfg = _kill_config(tmp_path, sharing)
    simulated = _simulated(tmp_path, cfg)
    names = _names(cfg)
    with DaemonSet(path, tmp_path / "logs") as d:
        _start_all(d, tmp_path, names)
        # a tool's StatusRequest is answered at once, outside the turns: kill hand once the UEs adapt
        wait_for(lambda: status(path, ("controller",))["controller"].get("trials", 0) > 0, 60, "the first trials")
        d.kill("ue_hand")  # at any moment: holding its turn, waiting, or between a turn's datagrams
        wait_for(lambda: "virtual_clock_dropped" in (tmp_path / "logs" / "emulator.log").read_text(), 60, "the drop")
        # started again, it is refused in one line (exit 2): the run goes on without it. agv1 is held
        # (SIGSTOP, slow not dead) meanwhile, so the run is not over before it asks to join
        agv1 = d.procs["ue_agv1"]
        agv1.send_signal(signal.SIGSTOP)
        try:
            d.start("ue_hand", "--ue", "hand", "--out", str(tmp_path / "hand"), "--fresh")
            refused = d.wait("ue_hand", 60)
        finally:
            agv1.send_signal(signal.SIGCONT)
        codes = {ue: d.wait(names[ue], 120) for ue in ("agv1", "agv2")}
        controller = status(path, ("controller",))["controller"]
        assert status(path, ("emulator",))["emulator"]["counters"]["clock_dropped"] == 1  # hand, out of the schedule
        assert d.procs["emulator"].poll() is None and d.procs["controller"].poll() is None  # they serve on
    assert codes == {"agv1": 0, "agv2": 0}
    log = (tmp_path / "logs" / "ue_hand.log").read_text()
    assert refused == 2 and "a UE cannot rejoin it" in log and "Traceback" not in log, log[-1500:]
    # told of the death by its LOST turn, the controller counted hand out at once, adapting or not:
    # never invited again (joint); its slots released, none switched to after (time_shared)
    assert controller["sharing"]["lost"] == 1
    if sharing == "time_shared":
        assert controller["sharing"]["released"] == 1 and controller["sharing"]["released_slots"] >= 1
    log = (tmp_path / "logs" / "emulator.log").read_text()
    assert log.count("virtual_clock_dropped") == 1 and "the ue-agent of hand" in log and "Traceback" not in log
    dropped_s = _dropped_at(tmp_path)
    for ue in ("agv1", "agv2"):
        log = (tmp_path / "logs" / f"ue_{ue}.log").read_text()
        assert "scan_complete" in log and "Traceback" not in log
        mine, theirs = _rows(tmp_path / ue / "timeline.csv"), [r for r in simulated if r["ue_id"] == ue]
        _well_formed(mine, ue)
        before = [r for r in theirs if float(r["t_s"]) < dropped_s]
        assert before and mine[:len(before)] == before  # simulate's rows, up to the drop
        assert float(mine[-1]["t_s"]) >= float(theirs[-1]["t_s"]) - 0.1  # ... and on to its path's end
        assert json.loads((tmp_path / ue / "run.json").read_text())["status"] == "complete"
    # the killed UE's directory: what it recorded, simulate's (its timeline rows reach the disk in
    # batches, so a SIGKILL may leave none; its run.json says it did not complete)
    # (--fresh moved it aside whole, for the refused agent's new directory)
    (aside,) = [p for p in tmp_path.iterdir() if p.name.startswith("hand.")]
    hand = aside / "timeline.csv"
    mine, theirs = _rows(hand) if hand.exists() else [], [r for r in simulated if r["ue_id"] == "hand"]
    assert len(mine) < len(theirs) and mine == theirs[:len(mine)]
    assert json.loads((aside / "run.json").read_text())["status"] != "complete"


def test_a_refused_ue_agent_stops_the_run_under_the_virtual_clock(tmp_path):
    """An agent whose UEs differ from the daemons' is refused at its StartRun (its first turn: exit
    2, one line), and the run stops for the others at once, each with one line naming it."""
    path, cfg = multi_config(tmp_path, sharing="time_shared", clock="emulated")
    other = {k: v for k, v in load_config(path).items() if not k.startswith("_")}
    other["ues"][0]["points_m"][1][0] += 0.05  # agv1 drives elsewhere in its agent's copy only
    ports = {n: other["network"][n]["port"] for n in ("emulator", "controller", "ue_agent", "tool")}
    other_path = run_config(validate_config(other, "<test>"), tmp_path / "other.yaml", ports=ports)
    names = _names(cfg)
    with DaemonSet(path, tmp_path / "logs") as d:
        d.start("emulator")
        d.start("controller")
        d.config_path = other_path
        d.start("ue_agv1", "--ue", "agv1", "--out", str(tmp_path / "agv1"))
        d.config_path = path
        for ue in ("agv2", "hand"):
            d.start(names[ue], "--ue", ue, "--out", str(tmp_path / ue))
        codes = {ue: d.wait(name, 60) for ue, name in names.items()}
    assert codes == {"agv1": 2, "agv2": 1, "hand": 1}
    log = (tmp_path / "logs" / "ue_agv1.log").read_text()
    assert "differs from the ue-agent's in" in log and "Traceback" not in log
    for ue in ("agv2", "hand"):
        log = (tmp_path / "logs" / f"ue_{ue}.log").read_text()
        assert "the virtual clock stopped the run: the ue-agent of agv1" in log and "Traceback" not in log


def test_the_daemons_start_in_any_order_on_the_shared_clock(tmp_path):
    """Three terminals, in any order: the controller and the ue-agents started before the emulator
    sent their joins to a port nobody had bound, and nothing is resent under the clock; each asks
    again until its first grant, so the run begins once the emulator is up, with simulate's rows."""
    path, cfg = multi_config(tmp_path, sharing="joint", clock="emulated", share=0.3)
    simulated = _simulated(tmp_path, cfg)
    names = _names(cfg)
    logs = tmp_path / "logs"
    with DaemonSet(path, logs) as d:
        d.start("controller")
        for ue, name in names.items():
            d.start(name, "--ue", ue, "--out", str(tmp_path / ue))
        for name in ("controller", *names.values()):  # each joined (its first join lost), waiting
            wait_for(lambda n=name: "virtual_clock_join" in (logs / f"{n}.log").read_text(), 60, f"{name}'s join")
        d.start("emulator")
        codes = {ue: d.wait(name, 120) for ue, name in names.items()}
    assert codes == dict.fromkeys(names, 0)
    for ue in names:
        assert _rows(tmp_path / ue / "timeline.csv") == [r for r in simulated if r["ue_id"] == ue], ue
