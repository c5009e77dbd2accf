"""The RIS controller as one sans-IO node: its endpoint, its core (Algorithm 1 or another) and its timers.

The UE is the client: ``Trigger`` and ``Feedback`` are requests whose replies are the controller's
next instruction (``TrialReady`` once the candidate shows on the RIS, ``Finished`` once the kept
configuration does). A retransmitted request is answered from the endpoint's reply cache, so a bit
is never applied twice; the controller never receives a power value or a position.

The RIS shows one configuration at a time, so the node serves one *turn* at a time: a UE request,
a new run, a restore after a silent or restarted UE, a push to a restarted RIS. Each turn carries
out the core's actions in order (a ``ShowConfiguration`` is an ``Apply`` to the emulated RIS over
the node's own link, or a :class:`~ris_core.node.commands.ShowStates` command for a hardware
driver) and the next turn starts when it ends; turns that arrive meanwhile wait in order.

- A UE silent mid-adaptation (nothing heard for ``controller.ue_timeout_s`` after a trial was
  announced: the watchdog timer, which any datagram from the UE pushes back) ends the adaptation:
  the kept configuration is restored and the controller waits for the next trigger. With several
  UEs there is a watchdog per UE instance, and a silent UE ends only its own part: under
  ``joint`` the others go on without its bit, under ``time_shared`` its adaptation ends and its
  slots are released until it is heard again (ris_controller/sharing.py, time_shared.py). A restarted
  UE (a larger boot id) ends its predecessor's adaptation the same way.
- A restarted RIS endpoint (a larger boot id) gets the configuration it should show pushed again.
- After every adaptation the kept configuration goes to the shell (:class:`SaveState`), which writes
  ``controller.state_file`` atomically; a disk that fails stops the daemon (exit 74).
- Several UEs (issue 30), told apart by their instance: ``controller.sharing`` ``joint`` (one
  configuration, every UE's bit per trial: ris_controller/sharing.py) or ``time_shared`` (a slot
  per UE, each its own core: ris_controller/time_shared.py) serves their Triggers and Feedback;
  without it the node serves one UE, instance 0, exactly as before.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, fields

import numpy as np

from ris_core.errors import DeviceError
from ris_core.net.protocol import (
    Applied, Apply, Feedback, Nack, NackCode, Role, RunStarted, StartRun, StatusReply, StatusRequest, TrialReady,
    Trigger,
)
from ris_core.net.telemetry import endpoint_summary, states_text
from ris_core.node import loop
from ris_core.node.base import Node
from ris_core.node.commands import Log, ShowStates
from ris_core.node.emulated import EmulatorDevice
from ris_core.node.translate import bits_per_element, controller_event, controller_reply
from ris_core.records.rundir import experiment_mismatch

from . import core as ctl
from .sharing import JointSharing
from .time_shared import TimeShared

__all__ = ["ControllerNode", "SaveState"]

_WATCHDOG = "ue watchdog"


def _watchdog_name(instance: int) -> str:
    return _WATCHDOG if not instance else f"{_WATCHDOG} {instance}"


@dataclass(frozen=True, slots=True)
class SaveState:
    """Write the kept configuration (``snapshot``) to ``controller.state_file``."""

    snapshot: dict


class ControllerNode(Node):
    role = Role.CONTROLLER
    # what the controller's choices depend on (a StartRun whose digests differ here is refused):
    # not the scan, which only the UE and the emulator run
    EXPERIMENT = ("scenario", "controller")

    def __init__(self, link, core: ctl.ControllerCore, *, rebuild: Callable[[], ctl.ControllerCore],
                 ue_timeout_s: float, emulator_address=None, peer_timeout_s: float = 60.0, rto_s: float = 0.05,
                 save_state: bool = False, experiment: tuple | None = None, sharing: str | None = None,
                 joint_rule: str = "no_ue_worse", ues=(0,), slot_s: float = 0.1, cores: dict | None = None,
                 probe_quiet_ues: bool = False) -> None:
        """``rebuild()`` makes a fresh core with the run's seeded initial configuration (a new
        run); ``emulator_address`` is the emulated RIS's (None: a hardware driver, reached by
        commands), asked until ``peer_timeout_s``.

        Several UEs (``ues``: their instances): ``sharing`` is ``joint`` (one core, every UE's
        bit per trial, ``joint_rule``) or ``time_shared`` (``cores``: one core per UE, a slot
        of ``slot_s`` each); see ris_controller/sharing.py. None: one UE, instance 0, as before.
        ``probe_quiet_ues``: under time_shared, a UE quiet for ``ue_timeout_s`` is asked a Hello at
        its slot (the daemons on the wall clock: ris_controller/time_shared.py)."""
        super().__init__(link)
        self.core = core
        self.rebuild = rebuild
        self.ue_timeout_s = ue_timeout_s
        self.probe_quiet_ues = probe_quiet_ues
        self.ris = (None if emulator_address is None else
                    EmulatorDevice(self, emulator_address, peer_timeout_s=peer_timeout_s, rto_s=rto_s))
        self.save_state = save_state
        self.experiment = experiment  # this daemon's StartRun digests (None: nothing compared)
        self.bits = bits_per_element(core.num_states)
        self.counters = {"device_errors": 0, "ue_timeouts": 0, "rejected": 0, "repushed": 0}
        self.shown: np.ndarray | None = None  # what the RIS confirmed last
        self.run_id: int | None = None
        self.started = False  # the initial configuration shows
        self._turns: deque = deque()
        self._busy = False
        self._apply_id = 0
        self._watch: dict[int, float] = {}  # UE instance -> its watchdog's deadline
        # several UEs: where each UE's run started from (an invitation goes there), keyed by instance
        self.ue_addresses: dict[int, tuple] = {}
        self.sharing: JointSharing | TimeShared | None = None
        self.lost: set[int] = set()  # UEs the shared virtual clock found dead: out of the run for good
        if sharing == "joint":
            self.sharing = JointSharing(self, ues, joint_rule)
        elif sharing == "time_shared":
            self.sharing = TimeShared(self, ues, cores or {}, slot_s)
        elif sharing is not None:
            raise ValueError(f"unknown controller.sharing {sharing!r}")

    # --- turns ------------------------------------------------------------------------------------

    def _turn(self, begin: Callable[[float], None], now: float) -> None:
        """Run ``begin(now)`` when the RIS is free; it ends its turn with :meth:`_end_turn`."""
        if self._busy:
            self._turns.append(begin)
            return
        self._busy = True
        begin(now)

    def _end_turn(self, now: float) -> None:
        if self._turns:
            self._turns.popleft()(now)
        else:
            self._busy = False

    def _carry_out(self, actions, now: float, done: Callable[[object, BaseException | None, float], None]) -> None:
        """Carry the core's actions out in order; ``done(reply, error, now)`` once, ``reply`` the
        message for the UE if an action made one."""
        todo = iter(actions)
        reply = None

        def step(_result, error, t: float) -> None:
            nonlocal reply
            if error is not None:
                done(None, error, t)
                return
            for act in todo:
                if type(act) is loop.ShowConfiguration:
                    self._show(act.states, t, step)
                    return
                reply = controller_reply(act, self.core.num_states)
                if type(act) is loop.EndAdaptation and self.save_state:
                    self.emit(SaveState(self.core.snapshot()))
            done(reply, None, t)

        step(None, None, now)

    def _show(self, states: np.ndarray, now: float, then) -> None:
        def shown(_result, error, t: float) -> None:
            if error is None:
                self.shown = states
            then(None, error, t)

        if self.ris is None:
            self.command(lambda cid: ShowStates(cid, states), shown)
            return
        self._apply_id = (self._apply_id + 1) & 0xFFFFFFFF
        try:
            request = Apply(self._apply_id, states, self.bits)
        except (TypeError, ValueError) as exc:
            shown(None, DeviceError(f"cannot show this configuration: {exc}"), now)
            return

        def applied(reply, error, t: float) -> None:
            # compared as packed on the wire: the echo need not be unpacked at all
            if error is None and (reply.config_id != request.config_id or reply.packed_states != request.packed_states):
                error = DeviceError("channel-emulator echoed another configuration than the one applied")
            shown(None, error, t)

        self.ris.ask(request, Applied, now, applied)

    def save_kept(self) -> None:
        """After an adaptation: the kept configuration to ``controller.state_file`` (if kept)."""
        if self.save_state:
            self.emit(SaveState(self.core.snapshot()))

    def _device_error(self, error: BaseException) -> None:
        self.counters["device_errors"] += 1
        self.emit(Log("error", "device_error", {"error": str(error)}))

    # --- start and the peers' restarts -------------------------------------------------------------

    def start(self, now: float) -> None:
        """Show the kept configuration (initial or restored); a RIS that cannot is fatal (exit 1)."""
        def begin(t: float) -> None:
            self._carry_out(self.core.start(), t, self._started)

        self._turn(begin, now)

    def _started(self, _reply, error, now: float) -> None:
        if error is not None:
            self.stop(1, error)
            return
        self.started = True
        self._end_turn(now)

    def on_peer_restarted(self, role: Role, boot_id: int, now: float) -> None:
        self.emit(Log("info", "peer_restarted", {"peer": role.name, "boot_id": boot_id}))
        if role == Role.EMULATOR and self.ris is not None and self.started:
            self._turn(self._repush, now)
        elif role == Role.UE:
            self._turn(self._ue_restarted, now)

    def on_peer_lost(self, role: Role, instance: int, now: float) -> None:
        """Under the shared virtual clock the emulator found UE ``instance`` dead (a LOST turn):
        its part is released now, as its watchdog would once it ran out, whether it was adapting
        or holding (a holding UE says nothing for the watchdog to miss)."""
        if role == Role.UE and self.sharing is not None:
            self.lost.add(instance)
            self._disarm_watchdog(instance)
            self.sharing.ue_lost(instance, now)

    def _repush(self, now: float) -> None:
        def pushed(_r, error, t: float) -> None:
            if error is not None:
                self._device_error(error)
            else:
                self.counters["repushed"] += 1
                self.emit(Log("warning", "ris_restarted_repushed", {"config_id": self.core.config_id}))
            self._end_turn(t)

        self._show(self.core.applied, now, pushed)

    def _ue_restarted(self, now: float) -> None:
        """A new UE process: its predecessor's adaptation is orphaned (every bit of it would be
        refused as stale), so end it and show the kept configuration before the new UE measures."""
        if self.core.phase is not ctl.Phase.ADAPTING:
            self._end_turn(now)
            return
        self._disarm_watchdog()
        self.emit(Log("warning", "ue_restarted_adaptation_aborted",
                      {"adaptation": str(self.core.adaptation), "trial": self.core.trial}))
        self._abort(now, lambda t: self._end_turn(t))

    def _abort(self, now: float, then: Callable[[float], None]) -> None:
        def aborted(_r, error, t: float) -> None:
            if error is not None:
                self._device_error(error)
            then(t)

        try:
            actions = self.core.handle(loop.Abort())
        except Exception as exc:  # noqa: BLE001 - a core bug must not wedge the turns
            aborted(None, DeviceError(f"{type(exc).__name__}: {exc}"), now)
            return
        self._carry_out(actions, now, aborted)

    # --- the UE watchdog ----------------------------------------------------------------------------

    def _arm_watchdog(self, now: float, instance: int = 0) -> None:
        # only the deadline moves (every trial moves it, twice); the timer is re-armed for the
        # rest when it fires early
        if self.ue_timeout_s == float("inf"):
            return  # in process nothing is lost: no UE is ever silent
        self._watch[instance] = now + self.ue_timeout_s
        name = _watchdog_name(instance)
        if self.timer_at(name) is None:
            self.set_timer(name, self._watch[instance], lambda t: self._on_watchdog(t, instance))

    def _disarm_watchdog(self, instance: int | None = None) -> None:
        """Stop UE ``instance``'s watchdog (None: every UE's)."""
        for i in list(self._watch) if instance is None else [instance]:
            self._watch.pop(i, None)
            self.cancel_timer(_watchdog_name(i))

    def _on_watchdog(self, now: float, instance: int = 0) -> None:
        deadline = self._watch.get(instance)
        if deadline is None:
            return
        # Any datagram from the UE (a retransmission answered from the reply cache too, when our
        # reply was lost) shows it is alive: the deadline runs from its last one.
        heard = self.link.heard.get((Role.UE, instance))
        if heard is not None:
            deadline = self._watch[instance] = max(deadline, heard + self.ue_timeout_s)
        if now < deadline:
            self.set_timer(_watchdog_name(instance), deadline, lambda t: self._on_watchdog(t, instance))
            return
        del self._watch[instance]
        if self.sharing is not None:
            self.sharing.ue_silent(instance, now)  # only that UE's part ends
        else:
            self._turn(self._ue_silent, now)

    def _ue_silent(self, now: float) -> None:
        # The timer may have fired while the UE's feedback was being served (the RIS slow to
        # answer): that is the controller's delay, not the UE's silence; serving it re-armed the
        # watchdog.
        if 0 in self._watch or self.core.phase is not ctl.Phase.ADAPTING:
            self._end_turn(now)
            return
        self.counters["ue_timeouts"] += 1
        self.emit(Log("warning", "ue_silent_adaptation_aborted", {"adaptation": str(self.core.adaptation),
                                                                  "after_s": self.ue_timeout_s,
                                                                  "trial": self.core.trial}))
        self._abort(now, self._end_turn)

    # --- requests -----------------------------------------------------------------------------------

    def on_request(self, request, now: float) -> None:
        # Trigger, Feedback and StartRun come from the UE only: the endpoint core drops them from any
        # other role (protocol.SENDERS) before they get here.
        msg = request.message
        kind = type(msg)
        if kind is Feedback or kind is Trigger:
            if request.instance in self.lost:
                # sent before it died (counted by its last report), served after its LOST turn: its
                # part is released, and a request of a dead UE must not take it back
                self.link.decline(request)
                return
            if self.sharing is not None:
                self.sharing.on_request(request, now)  # it takes its turns itself
            else:
                self._turn(lambda t: self._adapt(request, t), now)
        elif kind is StartRun:
            differ = experiment_mismatch(self.experiment, msg.experiment, self.EXPERIMENT) if self.experiment else []
            if differ:
                self.counters["rejected"] += 1
                self.emit(Log("error", "wrong_experiment", {"sections": differ}))
                self.link.send_reply(request, Nack(NackCode.WRONG_EXPERIMENT, f"its config differs from the ue-agent's in "
                                                   f"{', '.join(differ)}: start every daemon with the same config"), now)
                return
            self.ue_addresses[request.instance] = request.addr
            self._turn(lambda t: self._start_run(request, t), now)
        elif kind is StatusRequest:
            if request.peer_role == Role.UE:
                # a UE asks at start-up: answer once what is queued on the RIS (e.g. restoring the
                # kept configuration for its predecessor's orphaned adaptation) is shown
                self._turn(lambda t: self._answer(request, StatusReply(self.status()), t), now)
            else:
                self.link.send_reply(request, StatusReply(self.status()), now)
        else:
            self.link.send_reply(request, Nack(NackCode.UNSUPPORTED, f"{kind.__name__} is not served here"), now)

    def _answer(self, request, message, now: float) -> None:
        if message is None:
            self.link.decline(request)
        else:
            self.link.send_reply(request, message, now)
        self._end_turn(now)

    def _adapt(self, request, now: float) -> None:
        """Serve one Trigger or Feedback: the reply goes once the RIS shows the next configuration."""
        msg = request.message
        before = self.core.counters.stale_feedback
        actions = self.core.handle(controller_event(msg, request.boot_id))
        if not actions:
            self.counters["rejected"] += 1
            if type(msg) is Feedback and self.core.counters.stale_feedback > before:
                self._answer(request, Nack(NackCode.STALE, "feedback for a trial that is not running"), now)
            else:
                self._answer(request, None, now)  # a duplicate trigger while its adaptation runs
            return

        def carried_out(reply, error, t: float) -> None:
            if error is None:
                if type(reply) is TrialReady:
                    self._arm_watchdog(t, request.instance)
                else:
                    self._disarm_watchdog(request.instance)
                self._answer(request, reply, t)
                return
            if not isinstance(error, DeviceError):
                self.emit(Log("error", "adapt_failed", {"error": f"{type(error).__name__}: {error}"}))
                self._answer(request, Nack(NackCode.INTERNAL, f"{type(error).__name__}: {error}"[:200]), t)
                return
            self._device_error(error)
            self._disarm_watchdog(request.instance)
            self._abort(t, lambda t2: self._answer(request, Nack(NackCode.DEVICE_ERROR, str(error)[:200]), t2))

        self._carry_out(actions, now, carried_out)

    def _start_run(self, request, now: float) -> None:
        """A UE begins run ``msg.run_id``: start from the run's seeded initial configuration (or,
        resuming, from the configuration it kept), so the same run gives the same rows."""
        msg = request.message
        if self.sharing is not None and self.run_id == msg.run_id:
            # several UEs: the first UE's StartRun started the run, the others join it as it is
            self._answer(request, RunStarted(msg.run_id, self.core.config_id, self.sharing.run_states(request.instance),
                                             bits_per_element(self.core.num_states)), now)
            return
        self._disarm_watchdog()

        def fresh(t: float) -> None:
            last_id = self.core.config_id
            core = self.rebuild()
            if msg.has_configuration:
                try:
                    core.restore({"kept": msg.states.tolist()})
                except ValueError:
                    self._answer(request, Nack(NackCode.BAD_REQUEST, "StartRun: the configuration does not fit this RIS"), t)
                    return
            core.continue_ids_after(last_id)
            self.core = core
            self._carry_out(self.core.start(), t, shown)

        def shown(_r, error, t: float) -> None:
            if error is not None:
                self.counters["device_errors"] += 1
                self._answer(request, Nack(NackCode.DEVICE_ERROR, str(error)[:200]), t)
                return
            self.run_id = msg.run_id
            if self.sharing is not None:
                self.sharing.run_started(t)
            self.emit(Log("info", "run_started", {"run_id": f"{msg.run_id:016x}", "resumed": msg.has_configuration,
                                                  "config_id": self.core.config_id, "instance": request.instance}))
            # several UEs: whichever UE's StartRun came first, each is told its own start (time
            # shared: its own core's seeded configuration, not UE 0's)
            states = self.core.kept if self.sharing is None else self.sharing.run_states(request.instance)
            self._answer(request, RunStarted(msg.run_id, self.core.config_id, states,
                                             bits_per_element(self.core.num_states)), t)

        if self.core.phase is ctl.Phase.ADAPTING:
            self._abort(now, fresh)
        else:
            fresh(now)

    # --- what it shows --------------------------------------------------------------------------------

    def core_counters(self) -> ctl.Counters:
        """The run's counters: under time sharing each UE has its own core (only one is in force at
        a time), so their sum; otherwise the one core's."""
        cores = getattr(self.sharing, "cores", None)
        if not cores:
            return self.core.counters
        return ctl.Counters(**{f.name: sum(getattr(c.counters, f.name) for c in cores.values())
                               for f in fields(ctl.Counters)})

    def telemetry_state(self) -> dict:
        """What the live view shows of the controller: what the RIS shows (during a trial the
        candidate, so the elements where it differs from ``kept`` are the subgroup under trial)
        and what it keeps."""
        c = self.core_counters()
        shown = self.shown if self.shown is not None else self.core.applied
        return {"phase": self.core.phase.value, "trial": self.core.trial, "config_id": self.core.config_id,
                "shown": states_text(shown), "kept": states_text(self.core.kept), "trials": c.trials,
                "kept_flips": c.kept, "reverted": c.reverted, "adaptations": c.adaptations,
                "counters": endpoint_summary(self.link.counters)}

    def status(self) -> dict:
        c = self.core_counters()
        kept = self.core.kept
        return {
            "daemon": "ris-controller",
            "state": self.core.phase.value,
            "algorithm": self.core.algorithm.name,
            "trial": self.core.trial,
            "config_id": self.core.config_id,
            "kept": bytes(np.packbits(kept.astype(bool))).hex() if self.core.num_states == 2 else kept.tolist(),
            "trials": c.trials, "triggers": c.triggers, "kept_flips": c.kept, "reverted": c.reverted,
            "stale_feedback": c.stale_feedback, "aborted": c.aborted, **self.counters,
            "run_id": None if self.run_id is None else f"{self.run_id:016x}",
            "counters": dict(self.link.counters),
            **({"sharing": dict(self.sharing.counters)} if self.sharing is not None else {}),
        }
