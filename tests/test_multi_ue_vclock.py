"""Several UEs over UDP on the shared virtual clock (issue 30's bar): three ``ue-agent --ue ID``
processes, the controller and the emulator on the emulated clock write ``simulate``'s rows, row
for row, in both sharing modes (ris_core/node/vclock.py)."""

from __future__ import annotations

import csv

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


def _start_all(d, tmp_path, names) -> None:
    d.start("emulator")
    d.start("controller")
    for ue, name in names.items():
        d.start(name, "--ue", ue, "--out", str(tmp_path / ue))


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


def test_a_ue_agent_killed_under_the_virtual_clock_stops_the_run_in_one_line_and_keeps_the_rows(tmp_path):
    """A daemon that dies does not hang the others: the emulator's watchdog (network.peer_timeout_s
    of wall time) tells every other daemon; each UE stops with one line naming the dead one (exit
    1), with the rows it recorded, simulate's up to then; the controller and the emulator go on."""
    path, cfg = multi_config(tmp_path, sharing="joint", clock="emulated", share=1.0)
    doc = load_config(path)
    doc["network"]["peer_timeout_s"] = 3.0  # of wall time: a loaded machine is not a dead daemon
    path = run_config({k: v for k, v in doc.items()}, tmp_path / "run.yaml")
    simulated = _simulated(tmp_path, cfg)
    names = _names(cfg)
    with DaemonSet(path, tmp_path / "logs") as d:
        _start_all(d, tmp_path, names)
        # a tool's StatusRequest is answered at once, outside the turns: kill hand once the UEs adapt
        wait_for(lambda: status(path, ("controller",))["controller"].get("trials", 0) > 0, 60, "the first trials")
        d.kill("ue_hand")
        codes = {ue: d.wait(names[ue], 60) for ue in ("agv1", "agv2")}
        assert d.procs["emulator"].poll() is None and d.procs["controller"].poll() is None  # they serve on
    assert codes == {"agv1": 1, "agv2": 1}
    for ue in ("agv1", "agv2"):
        log = (tmp_path / "logs" / f"ue_{ue}.log").read_text()
        # one line naming the dead one; or, killed in the instant between its turn's datagrams and
        # its report, the message it sent is one the grants do not count and the run ends stuck
        # (docs/reliability.md): one line either way, never a hang
        (line,) = [x for x in log.splitlines() if x.startswith("ue-agent: error:")]
        assert line.startswith("ue-agent: error: the virtual clock stopped the run: ") and (
            "the ue-agent of hand fell silent" in line or line.endswith("(stuck)")), line
        assert "Traceback" not in log
        mine, theirs = _rows(tmp_path / ue / "timeline.csv"), [r for r in simulated if r["ue_id"] == ue]
        assert 0 < len(mine) < len(theirs) and mine == theirs[:len(mine)]  # simulate's rows, up to the kill
    assert "virtual_clock_silent" in (tmp_path / "logs" / "emulator.log").read_text()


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
