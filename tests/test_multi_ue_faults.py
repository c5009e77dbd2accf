"""Several UEs, one of them silent mid-adaptation (issue 30, item 7), on the in-process net's
virtual clock: the controller's watchdog is per UE instance, so a silent UE ends only its own
part. Under ``joint`` the others go on without its bit; under ``time_shared`` its adaptation
ends, its slots are released after ``controller.ue_timeout_s`` and given back once it returns."""

from __future__ import annotations

import copy

from channel_emulator.core import Clock, EmulatorCore, EmulatorTimings, Motion
from channel_emulator.lanes import SlotWindows
from channel_emulator.node import EmulatorNode
from channel_emulator.sounder import EmulatedSounder
from ris_controller.core import build_controller
from ris_controller.node import ControllerNode
from ris_core.config import validate_config
from ris_core.model.signal_model import SignalModel, layout_from_config
from ris_core.model.ues import ue_specs
from ris_core.net.protocol import FinishReason, Role
from ris_core.node import loop
from ris_core.node.commands import KeptConfiguration
from ris_core.node.local import LocalNet
from ue_agent.mobile import MovingUeCore
from ue_agent.node import Pacing, UeNode

TIMEOUT_S = 0.5  # longer than a time-shared frame (3 x 0.1 s), as controller.ue_timeout_s must be
UES = [{"id": "a", "points_m": [[0.34, 0.0, 0.0], [0.92, 0.9, 0.0]], "speed_m_s": 0.3, "threshold_dbm": -55.0},
       {"id": "b", "points_m": [[0.92, 0.0, 0.0], [0.34, 0.9, 0.0]], "speed_m_s": 0.3, "threshold_dbm": -55.0},
       {"id": "c", "points_m": [[0.63, 0.9, 0.0], [0.63, 0.0, 0.0]], "speed_m_s": 0.3, "threshold_dbm": -55.0}]


def _cfg(sharing: str) -> dict:
    return validate_config({
        "scan": {"mode": "continuous", "hold_period_s": 0.01, "speed_m_s": 0.3},
        "experiment": {"thresholds_dbm": [-55.0], "algorithms": ["algorithm1"]},
        "controller": {"max_trials": 40, "sharing": sharing, "slot_s": 0.1, "ue_timeout_s": TIMEOUT_S},
        "network": {"require_auth": False}, "ues": copy.deepcopy(UES)})


class Faulty:
    """run_multi_ue's nodes (ris_testbed/in_process.py), with a finite UE watchdog and a UE that
    can be silenced (its node stops taking events and timers, as a killed process) and revived."""

    def __init__(self, cfg, start_order=None) -> None:
        layout = layout_from_config(cfg)
        model = SignalModel.from_config(cfg, layout=layout)
        timings = EmulatorTimings.from_config(cfg)
        hold = float(cfg["scan"]["hold_period_s"])
        specs = ue_specs(cfg)
        self.net = net = LocalNet(ordered=True)
        lanes = {s["instance"]: EmulatorCore(model, EmulatedSounder(model.noise_mw, cfg["sounder"]["samples"],
                                                                    s["sounder_seed"]), timings,
                                             Motion(s["trajectory"], hold, Clock.WALL)) for s in specs}
        ctl = cfg["controller"]
        windows = cores = None
        if ctl["sharing"] == "time_shared":
            windows = SlotWindows(sorted(lanes), ctl["slot_s"], 2.0 * (timings.switching_time_s + timings.link_latency_s))
            cores = {s["instance"]: build_controller(cfg, layout, instance=s["instance"]) for s in specs}
        core = cores[0] if cores else build_controller(cfg, layout)
        self.emulator = EmulatorNode(net.link(Role.EMULATOR, ("emulator", 1)), lanes[0], lanes=lanes, windows=windows)
        fresh = [core]
        self.controller = ControllerNode(
            net.link(Role.CONTROLLER, ("controller", 2)), core, rebuild=fresh.pop, ue_timeout_s=ctl["ue_timeout_s"],
            emulator_address=("emulator", 1), peer_timeout_s=float("inf"), rto_s=0.0, sharing=ctl["sharing"],
            joint_rule=ctl["joint_rule"], ues=tuple(lanes), slot_s=ctl["slot_s"], cores=cores)
        self.ues = {}
        for s in specs:
            i = s["instance"]
            ue_core = MovingUeCore.from_config(s["trajectory"], float(s["threshold_dbm"]), cfg["scan"])
            self.ues[i] = UeNode(net.link(Role.UE, ("ue", 100 + i), instance=i), ue_core,
                                 controller_address=("controller", 2), peer_timeout_s=float("inf"), rto_s=0.0,
                                 run_id=1, num_states=core.num_states, pacing=Pacing.SENSOR, hold_period_s=hold,
                                 emulator_address=("emulator", 1), sensor_emulated=True, positioner_emulated=True)
        for node in (self.emulator, self.controller, *self.ues.values()):
            net.add(node)
        for i in start_order or sorted(self.ues):
            self.ues[i].start(0.0)
        self.trials: dict[int, list] = {i: [] for i in self.ues}  # (time, adaptation, trial) of each trial row
        self.initial: dict[int, list] = {}  # the configuration each UE was told its run starts from
        self.now = 0.0
        self.silenced: dict[int, tuple] = {}

    def silence(self, i: int) -> None:
        node = self.ues[i]
        self.silenced[i] = (node.process, node.get_timer, node.handle_timer)
        node.process = lambda now: None
        node.get_timer = lambda: None
        node.handle_timer = lambda now: None

    def revive(self, i: int) -> None:
        node = self.ues[i]
        node.process, node.get_timer, node.handle_timer = self.silenced.pop(i)
        self.net.ready.add(node.link)  # what arrived while it was silent is taken now

    def run(self, on_sample=None) -> None:
        instance_of = {node: i for i, node in self.ues.items()}

        def carry_out(node, cmd) -> None:
            i = instance_of.get(node)
            if type(cmd) is KeptConfiguration and cmd.initial:
                self.initial[i] = cmd.states.tolist()
            if type(cmd) is loop.RecordSample:
                if cmd.phase == "trial":
                    self.trials[i].append((cmd.t_s, node.core.adaptation_id, cmd.trial))
                if on_sample is not None:
                    on_sample(i, cmd)

        def done() -> bool:
            return all(n.stopped is not None or i in self.silenced for i, n in self.ues.items())

        self.now = self.net.run(0.0, done, carry_out)
        for node in (*self.ues.values(), self.controller, self.emulator):
            assert node.stopped is None or node.stopped[1] is None, node.stopped


def test_joint_a_silent_ue_is_dropped_from_the_adaptation_and_the_others_go_on_without_its_bit():
    tb = Faulty(_cfg("joint"))
    killed = {}

    def on_sample(i, rec) -> None:
        # UE 2 dies right after measuring trial 2 of the first joint adaptation it joined (its
        # bit for trial 2 is sent; it never answers trial 3)
        if i == 2 and rec.phase == "trial" and rec.trial == 2 and not killed:
            killed["at"] = rec.t_s
            tb.silence(2)

    tb.run(on_sample)
    assert killed, "UE 2 never took part in a joint trial"
    sharing = tb.controller.sharing
    assert sharing.counters["dropped"] == 1 and tb.controller.counters["ue_timeouts"] == 1
    assert tb.ues[0].stopped == (0, None) and tb.ues[1].stopped == (0, None)  # the others' scans completed
    # the adaptation it was dropped from went on for the others: trial 3 (whose bit UE 2 never
    # sent) was decided without it once its watchdog ran out, and trial 4 of the same adaptation
    # followed; UE 2 measured nothing after it died
    for i in (0, 1):
        rows = [(t, a, trial) for t, a, trial in tb.trials[i] if t > killed["at"]]
        (t3, a3, trial3), (t4, a4, trial4) = rows[:2]
        assert (trial3, trial4) == (3, 4) and a3 == a4
        assert TIMEOUT_S <= t4 - t3 < TIMEOUT_S + 0.05
    assert max(t for t, _, _ in tb.trials[2]) == killed["at"]


def test_time_shared_a_silent_ue_releases_its_slots_and_gets_them_back_when_it_returns():
    tb = Faulty(_cfg("time_shared"))
    state = {}
    sharing = tb.controller.sharing

    def on_sample(i, rec) -> None:
        if i == 1 and rec.phase == "trial" and "killed" not in state:  # UE 1 dies mid-adaptation
            state["killed"] = rec.t_s
            state["switches"] = sharing.counters["slots_of"]["1"]
            tb.silence(1)
        if "killed" in state and "revived" not in state and sharing.counters["released_slots"] >= 2:
            state["revived"] = rec.t_s  # two of its slots went by unswitched: it comes back
            state["served_before"] = sharing.counters["served_of"]["1"]
            tb.revive(1)

    tb.run(on_sample)
    assert "killed" in state and "revived" in state
    c = sharing.counters
    assert c["released"] == 1 and tb.controller.counters["ue_timeouts"] == 1 and c["returned"] == 1
    assert state["revived"] - state["killed"] >= TIMEOUT_S  # released only after the timeout
    assert c["released_slots"] >= 2
    # back: it resumed (its stale bit refused, its adaptation ended on its side) and completed its scan,
    # served in its own slots again
    assert all(n.stopped == (0, None) for n in tb.ues.values())
    assert c["served_of"]["1"] > state["served_before"]
    assert tb.ues[1].counters["controller_nacks"] >= 1
    # the others never waited for it: each adapted in its slots while it was away
    away = [trial for i in (0, 2) for t, _, trial in tb.trials[i] if state["killed"] < t < state["revived"]]
    assert away


def test_time_shared_ue_timeout_must_outlast_a_frame():
    import pytest

    from ris_core.errors import ConfigError

    doc = {"scan": {"mode": "continuous"}, "network": {"require_auth": False}, "ues": copy.deepcopy(UES),
           "controller": {"sharing": "time_shared", "slot_s": 0.2, "ue_timeout_s": 0.6}}
    with pytest.raises(ConfigError, match=r": controller.ue_timeout_s: 0.6 s is not longer than a time-shared frame "
                                          r"\(3 UEs x controller.slot_s 0.2 s\)"):
        validate_config(copy.deepcopy(doc))
    doc["controller"]["ue_timeout_s"] = 0.7
    assert validate_config(copy.deepcopy(doc))["controller"]["ue_timeout_s"] == 0.7
    doc["controller"].update(sharing="joint", ue_timeout_s=0.6)  # no slots to wait for
    assert validate_config(doc)["controller"]["ue_timeout_s"] == 0.6


class _ByHand:
    """A UE the test plays: its link's events stay for the test to take."""

    def __init__(self, link) -> None:
        self.link = link

    def process(self, now: float) -> None:
        pass

    def next_command(self):
        return None

    def get_timer(self):
        return None


def _controller_alone(sharing: str = "joint"):
    """The controller and emulator nodes of two UEs on a LocalNet, the UEs played by hand (bare
    links: what the controller sends them piles up in their events)."""
    cfg = _cfg(sharing)
    layout = layout_from_config(cfg)
    model = SignalModel.from_config(cfg, layout=layout)
    net = LocalNet(ordered=True)
    core = build_controller(cfg, layout)
    emulator = EmulatorNode(net.link(Role.EMULATOR, ("emulator", 1)),
                            EmulatorCore(model, EmulatedSounder(model.noise_mw, 1, 1)))
    ctl = ControllerNode(net.link(Role.CONTROLLER, ("controller", 2)), core, rebuild=[core].pop, ue_timeout_s=TIMEOUT_S,
                         emulator_address=("emulator", 1), peer_timeout_s=float("inf"), rto_s=0.0, sharing=sharing,
                         ues=(0, 1))
    net.add(emulator)
    net.add(ctl)
    ues = [net.link(Role.UE, ("ue", 100 + i), boot_id=7 + i, instance=i) for i in (0, 1)]
    for link in ues:
        net.add(_ByHand(link))

    def step(now: float) -> list:
        net.run(now, lambda: True, lambda node, cmd: None)
        return ues

    return net, ctl, ues, step


def _taken(link) -> list:
    out = []
    while (ev := link.next_event()) is not None:
        out.append(ev)
    return out


def test_joint_waits_for_the_trigger_an_invite_reply_names_even_when_the_reply_comes_first():
    from ris_core.net.protocol import Invite, InviteReply, RunStarted, StartRun, TrialReady, Trigger

    net, ctl, (ue0, ue1), step = _controller_alone()
    for link in (ue0, ue1):
        link.send_request(("controller", 2), StartRun(1), 0.0)
    step(0.0)
    assert all(type(ev.message) is RunStarted for link in (ue0, ue1) for ev in _taken(link))
    ue0.send_request(("controller", 2), Trigger(1), 0.01)
    step(0.01)
    invite = [ev for ev in _taken(ue1)]
    assert len(invite) == 1 and type(invite[0].message) is Invite
    # over UDP the reply may overtake UE 1's Trigger: it names adaptation 5, so the controller waits for it
    ue1.send_reply(invite[0], InviteReply(5), 0.02)
    step(0.02)
    assert _taken(ue0) == [] and ctl.sharing.gathering
    ue1.send_request(("controller", 2), Trigger(5), 0.03)
    step(0.03)
    first = [ev.message for link in (ue0, ue1) for ev in _taken(link)]
    assert [type(m) for m in first] == [TrialReady, TrialReady] and [m.adaptation_id for m in first] == [1, 5]
    assert [m.trial for m in first] == [1, 1] and set(ctl.sharing.ue_keys) == {0, 1}


def test_joint_starts_without_a_ue_that_answers_it_will_not_join_or_never_sends_its_trigger():
    from ris_core.net.protocol import InviteReply, StartRun, TrialReady, Trigger

    net, ctl, (ue0, ue1), step = _controller_alone()
    for link in (ue0, ue1):
        link.send_request(("controller", 2), StartRun(1), 0.0)
    step(0.0)
    _taken(ue0), _taken(ue1)
    ue0.send_request(("controller", 2), Trigger(1), 0.01)
    step(0.01)
    (invite,) = _taken(ue1)
    ue1.send_reply(invite, InviteReply(0), 0.02)  # its scan is over: it will not join
    step(0.02)
    (ready,) = _taken(ue0)
    assert type(ready.message) is TrialReady and ready.message.trial == 1 and set(ctl.sharing.ue_keys) == {0}
    assert ctl.sharing.counters["left"] == 1


def test_time_shared_each_ue_starts_from_its_own_core_whichever_startrun_comes_first():
    """The UEs' StartRuns may reach the controller in any order (over UDP, or the emulator's answers
    coming back in another order): the first one starts the run, and each UE, that one included,
    is told its own core's seeded configuration, as simulate's UEs (which start in instance order)."""
    cfg = _cfg("time_shared")
    layout = layout_from_config(cfg)
    own = {i: build_controller(cfg, layout, instance=i).kept.tolist() for i in range(3)}
    assert own[0] != own[1] != own[2]
    for order in ([0, 1, 2], [2, 1, 0], [1, 0, 2]):
        tb = Faulty(cfg, start_order=order)
        tb.run()
        assert tb.initial == own, order
