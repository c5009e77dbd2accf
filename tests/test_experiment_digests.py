"""The daemons agree on the experiment (docs/protocol.md §4.8a): StartRun carries the UE's digest of
each config section; the emulator and the controller refuse a run whose sections they depend on
differ from their own, and the ue-agent stops with one line (exit 2). In memory, on the nodes."""

from __future__ import annotations

import copy

import pytest

from channel_emulator.core import EmulatorCore
from channel_emulator.node import EmulatorNode
from ris_controller.core import build_controller
from ris_controller.node import ControllerNode
from ris_core.config import load_config
from ris_core.errors import WrongExperiment
from ris_core.model.scan import scan_positions
from ris_core.model.signal_model import layout_from_config
from ris_core.net.protocol import EXPERIMENT_SECTIONS, Nack, NackCode, RunStarted, StartRun, decode, encode, Role
from ris_core.node.local import LocalNet
from ris_core.records.rundir import experiment_digests, experiment_mismatch
from ue_agent.core import UeCore
from ue_agent.node import UeNode


def _cfg(**changes) -> dict:
    cfg = load_config(None)
    cfg["scan"].update(points=[2, 2])
    for dotted, value in changes.items():
        node = cfg
        *path, last = dotted.split(".")
        for part in path:
            node = node[part]
        node[last] = value
    return cfg


def _differ(a: dict, b: dict) -> list[str]:
    return [s for s, x, y in zip(EXPERIMENT_SECTIONS, experiment_digests(a), experiment_digests(b)) if x != y]


def test_each_section_has_its_own_digest_and_what_changes_no_row_changes_none():
    base = _cfg()
    assert all(experiment_digests(base)[:4]) and experiment_digests(base)[4] == 0  # stop-and-go: emulator not compared
    assert experiment_digests(base) == experiment_digests(copy.deepcopy(base))
    assert _differ(base, _cfg(**{"controller.algorithm": "random_max"})) == ["controller"]
    assert _differ(base, _cfg(**{"sounder.seed": 99})) == ["sounder"]
    assert _differ(base, _cfg(**{"scenario.noise_dbm": -80.0})) == ["scenario"]
    # where the daemons listen, how long they wait, and a stop-and-go scan's grid (each Move
    # carries its position) change no daemon's rows
    assert _differ(base, _cfg(**{"network.controller.port": 1, "controller.ue_timeout_s": 3.0})) == []
    assert _differ(base, _cfg(**{"scan.points": [5, 7]})) == []
    moving = _cfg(**{"scan.mode": "continuous", "scan.speed_m_s": 0.1})
    assert set(_differ(base, moving)) == {"scan", "emulator"}
    assert _differ(moving, _cfg(**{"scan.mode": "continuous", "scan.speed_m_s": 0.2})) == ["scan"]


def test_the_digests_cross_the_wire_and_zero_is_not_compared():
    digests = experiment_digests(_cfg())
    msg = StartRun(7, experiment=digests)
    back = decode(encode(msg, role=Role.UE, boot_id=1, seq=1, txn_id=1)).message
    assert back.experiment == digests and back.digests["scenario"] == digests[0]
    assert StartRun(7).experiment == (0,) * len(EXPERIMENT_SECTIONS)
    other = experiment_digests(_cfg(**{"controller.algorithm": "random_max"}))
    assert experiment_mismatch(digests, other, ("scenario", "controller")) == ["controller"]
    assert experiment_mismatch(digests, other, ("scenario",)) == []
    assert experiment_mismatch(digests, (0,) * 5, EXPERIMENT_SECTIONS) == []  # an older or a tool's StartRun
    with pytest.raises(ValueError):
        StartRun(7, experiment=(1, 2))


def _testbed(ue_cfg: dict, peers_cfg: dict):
    """The three nodes on an in-process net, the UE with one config and its peers with another."""
    net = LocalNet()
    emu_addr, ctl_addr = ("emulator", 1), ("controller", 2)
    layout = layout_from_config(peers_cfg)
    emulator = EmulatorNode(net.link(Role.EMULATOR, emu_addr), EmulatorCore.from_config(peers_cfg),
                            experiment=experiment_digests(peers_cfg))
    controller = ControllerNode(net.link(Role.CONTROLLER, ctl_addr), build_controller(peers_cfg, layout),
                                rebuild=lambda: build_controller(peers_cfg, layout), ue_timeout_s=10.0,
                                emulator_address=emu_addr, peer_timeout_s=10.0, rto_s=0.01,
                                experiment=experiment_digests(peers_cfg))
    ue = UeNode(net.link(Role.UE, ("ue", 3)), UeCore(scan_positions(ue_cfg), -50.0, ue_cfg["scan"]["repeats"]),
                controller_address=ctl_addr, peer_timeout_s=10.0, rto_s=0.01, run_id=1, num_states=2,
                emulator_address=emu_addr, sensor_emulated=True, positioner_emulated=True,
                experiment=experiment_digests(ue_cfg))
    for node in (emulator, controller, ue):
        net.add(node)
    controller.start(0.0)
    recorded = []
    net.run(0.0, lambda: controller.started, lambda node, cmd: None)
    ue.start(0.0)
    net.run(0.0, lambda: ue.stopped is not None, lambda node, cmd: recorded.append(cmd))
    return ue, recorded


def test_the_controller_refuses_another_algorithm_and_the_ue_stops_with_one_line_exit_2():
    ue, recorded = _testbed(_cfg(**{"controller.algorithm": "random_max"}), _cfg())
    code, error = ue.stopped
    assert code == 2 and isinstance(error, WrongExperiment)
    assert str(error).startswith("ris-controller at controller:2: ") and "differs from the ue-agent's in controller" in str(error)
    assert not ue.done and not [c for c in recorded if type(c).__name__ in ("RecordTrial", "RecordPosition")]


def test_the_emulator_refuses_another_sounder_before_the_controller_is_asked():
    ue, _ = _testbed(_cfg(**{"sounder.seed": 5}), _cfg())
    code, error = ue.stopped
    assert code == 2 and str(error).startswith("channel-emulator at emulator:1: ") and "in sounder" in str(error)


def test_the_same_experiment_runs_to_the_end():
    ue, recorded = _testbed(_cfg(), _cfg())
    assert ue.stopped == (0, None) and ue.done
    assert sum(type(c).__name__ == "RecordPosition" for c in recorded) == 4


def test_the_emulator_answers_start_run_with_run_started_or_wrong_experiment():
    cfg = _cfg()
    node = EmulatorNode(None, EmulatorCore.from_config(cfg), experiment=experiment_digests(cfg))
    reply, _ = node.serve(StartRun(9, experiment=experiment_digests(cfg)), 0.0)
    assert type(reply) is RunStarted and reply.run_id == 9 and not reply.has_configuration
    reply, _ = node.serve(StartRun(9, experiment=experiment_digests(_cfg(**{"scenario.noise_dbm": -80.0}))), 0.0)
    assert type(reply) is Nack and reply.code == NackCode.WRONG_EXPERIMENT and "scenario" in reply.text
