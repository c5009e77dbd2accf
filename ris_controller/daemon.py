"""``ris-controller``: the controller core behind a UDP socket, driving the RIS through its driver.

The UE is the client: ``Trigger`` and ``Feedback`` are requests whose replies are the controller's
next instruction (``TrialReady`` once the candidate shows on the RIS, or ``Finished`` once the kept
configuration does). Retransmitted requests are answered from the endpoint's reply cache, so a bit
is never applied twice; the controller never receives a power value or a position.

A UE that goes silent mid-adaptation (nothing heard from it for ``controller.ue_timeout_s`` after
a trial was announced) ends the adaptation: the kept configuration is restored on the RIS and the controller waits for the next
trigger. A restarted UE (a larger boot id) ends its predecessor's adaptation the same way. With
``controller.state_file`` the kept configuration survives a restart (written atomically after every
adaptation and at exit); a restarted RIS endpoint (a larger boot id) gets the configuration it
should show pushed again.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
from collections import deque
from pathlib import Path

import numpy as np

from ris_core.shell.daemon import Network, common_arguments, run_daemon, running_loop_name
from ris_core.drivers import create_driver
from ris_core.errors import DeviceError
from ris_core.log import get_logger
from ris_core.node import loop
from ris_core.net.protocol import (
    Feedback, Nack, NackCode, Role, RunStarted, StartRun, StatusReply, StatusRequest, TrialReady, Trigger,
)
from ris_core.config import source_of
from ris_core.records.results import RecordError, write_json_atomic
from ris_core.model.signal_model import layout_from_config
from ris_core.net.telemetry import states_text
from ris_core.shell.telemetry_link import endpoint_summary, telemetry_link
from ris_core.node.translate import bits_per_element, controller_event, controller_reply
from ris_core.shell.udp import ANSWER_LATER, UdpEndpoint

from . import core as ctl
from .algorithms.codebook import codebook_array_needs
from .core import build_controller

log = get_logger("ris-controller")


class TurnLock:
    """asyncio.Lock's ``async with``, plus :meth:`try_acquire` for a callback that cannot wait.

    The UE's Feedback is served from callbacks, with no task per request (its task, first step
    and wake-ups cost 2 of 5.4 loop iterations per trial: 7 % of the loop's time, measured), so
    the RIS's turn must be taken without awaiting; the rare users that do wait (a restart, the watchdog) queue here in
    order. ``release`` hands the lock straight to the next waiter."""

    def __init__(self) -> None:
        self._locked = False
        self._waiters: deque[asyncio.Future[None]] = deque()

    def locked(self) -> bool:
        return self._locked

    def try_acquire(self) -> bool:
        if self._locked or self._waiters:
            return False
        self._locked = True
        return True

    async def acquire(self) -> None:
        if self.try_acquire():
            return
        fut = asyncio.get_running_loop().create_future()
        self._waiters.append(fut)
        try:
            await fut
        except asyncio.CancelledError:
            if fut.done() and not fut.cancelled():
                self.release()  # handed the lock just as we were cancelled: pass it on
            else:
                self._waiters.remove(fut)
            raise

    def release(self) -> None:
        while self._waiters:
            fut = self._waiters.popleft()
            if not fut.done():
                fut.set_result(None)  # the lock stays taken, by the waiter now
                return
        self._locked = False

    async def __aenter__(self) -> None:
        await self.acquire()

    async def __aexit__(self, *exc) -> None:
        self.release()


class _CarryOut:
    """The actions of one Trigger or Feedback, carried out from callbacks (no closures that
    refer to each other: a reference cycle per request would be left to the garbage collector)."""

    __slots__ = ("controller", "todo", "reply", "done", "states")

    def __init__(self, controller: "Controller", actions, done) -> None:
        self.controller = controller
        self.todo = iter(actions)
        self.reply = None
        self.done = done
        self.states = None

    def step(self) -> None:
        ctl = self.controller
        try:
            for act in self.todo:
                if type(act) is loop.ShowConfiguration:
                    self.states = act.states
                    ctl._apply_then(act.states, self.shown)
                    return
                self.reply = controller_reply(act, ctl.core.num_states)
                if type(act) is loop.EndAdaptation:
                    ctl.save_state()
        except Exception as exc:
            self.done(None, exc)
            return
        self.done(self.reply, None)

    def shown(self, error: BaseException | None) -> None:
        if error is not None:
            self.done(None, error)
            return
        self.controller.shown = self.states
        self.step()


class Controller:
    def __init__(self, cfg: dict, driver, core: ctl.ControllerCore) -> None:
        self.cfg = cfg
        self.driver = driver
        self.core = core
        self.ue_timeout_s = cfg["controller"]["ue_timeout_s"]
        self.state_file = Path(cfg["controller"]["state_file"]) if cfg["controller"]["state_file"] else None
        self.lock = TurnLock()
        self.reply = None  # (request, message) -> None: the endpoint's reply()
        self.counters = {"device_errors": 0, "ue_timeouts": 0, "rejected": 0, "repushed": 0}
        self._watchdog: asyncio.TimerHandle | None = None
        self._watch_deadline: float | None = None  # None: disarmed
        self._watch_token = 0
        self.shown = None  # what the RIS confirmed last
        self.last_heard_ue = None  # () -> loop time of the UE's last datagram (the endpoint's)
        self.run_id: int | None = None
        self.rebuild = None  # () -> a fresh controller core with the run's seeded initial configuration
        self.endpoint_counters = None  # () -> the endpoint's counters, for status
        self.fatal: RecordError | None = None  # a state file that could not be written
        self.on_fatal = None  # called once then (serve stops the daemon)

    # --- the RIS -----------------------------------------------------------------------------------

    async def _carry_out(self, actions) -> object | None:
        """Apply configurations in order; return the message for the UE, if any (the callback
        path's :class:`_CarryOut`, awaited: one way of carrying out actions)."""
        result = asyncio.get_running_loop().create_future()

        def done(reply, error) -> None:
            if not result.done():
                result.set_exception(error) if error is not None else result.set_result(reply)

        self._carry_out_then(actions, done)
        return await result

    def _apply_then(self, states, done) -> None:
        apply_then = getattr(self.driver, "apply_then", None)
        if apply_then is not None:
            apply_then(states, done)
            return
        # a driver with a coroutine apply only (hardware): in a task
        task = asyncio.ensure_future(self.driver.apply(states))
        task.add_done_callback(lambda t: done(DeviceError("apply was cancelled") if t.cancelled() else t.exception()))

    def _carry_out_then(self, actions, done) -> None:
        """Carry ``actions`` out from callbacks: ``done(reply, error)`` once, ``error`` being what
        an action raised (None if all went well)."""
        _CarryOut(self, actions, done).step()

    async def start(self) -> None:
        if self.state_file and self.state_file.exists():
            try:
                self.core.restore(json.loads(self.state_file.read_text()))
                log.info("state_restored", file=str(self.state_file), config_id=self.core.config_id)
            except (OSError, ValueError, KeyError, TypeError) as exc:
                log.warning("state_file_unusable", file=str(self.state_file), error=str(exc))
        async with self.lock:
            await self._carry_out(self.core.start())

    def save_state(self) -> None:
        """Write the kept configuration to ``controller.state_file`` (atomically).

        A disk that fails (full, I/O error) is fatal and said once: the daemon logs one line
        naming the file, stops, and exits 74; the previous state file stays whole (rename)."""
        if self.state_file is None or self.fatal is not None:
            return
        try:
            write_json_atomic(self.state_file, self.core.snapshot())
        except OSError as exc:  # RecordError: names the file
            self.fatal = exc if isinstance(exc, RecordError) else RecordError(self.state_file, exc)
            log.error("state_file_unwritable", file=str(self.state_file), error=str(self.fatal))
            if self.on_fatal is not None:
                self.on_fatal()

    async def repush(self) -> None:
        """The RIS endpoint restarted: show it what it should show."""
        async with self.lock:
            try:
                await self.driver.apply(self.core.applied)
                self.counters["repushed"] += 1
                log.warning("ris_restarted_repushed", config_id=self.core.config_id)
            except DeviceError as exc:
                self.counters["device_errors"] += 1
                log.error("device_error", error=str(exc))

    # --- the UE ------------------------------------------------------------------------------------

    async def ue_restarted(self) -> None:
        """A new UE process (larger boot id): the adaptation its predecessor ran is orphaned
        (every bit of it would be refused as stale), so end it now and show the kept configuration
        before the new UE measures anything."""
        async with self.lock:
            if self.core.phase is not ctl.Phase.ADAPTING:
                return
            self._disarm_watchdog()
            log.warning("ue_restarted_adaptation_aborted", adaptation=str(self.core.adaptation), trial=self.core.trial)
            try:
                await self._carry_out(self.core.handle(loop.Abort()))
            except DeviceError as exc:
                self.counters["device_errors"] += 1
                log.error("device_error", error=str(exc))

    def _arm_watchdog(self) -> None:
        # Restarting the watchdog only moves its deadline (every trial does, twice); the one
        # timer is re-armed for the rest when it fires early. A call_later and a cancel per
        # datagram were a measurable part of the controller's time per trial.
        clock = asyncio.get_running_loop()
        self._watch_token += 1
        self._watch_deadline = clock.time() + self.ue_timeout_s
        if self._watchdog is None:
            self._watchdog = clock.call_at(self._watch_deadline, self._on_watchdog_timer)

    def _disarm_watchdog(self) -> None:
        # A new token makes a watchdog that already fired (and waits for the lock) harmless.
        self._watch_token += 1
        self._watch_deadline = None
        if self._watchdog is not None:
            self._watchdog.cancel()
            self._watchdog = None

    def _on_watchdog_timer(self) -> None:
        self._watchdog = None
        if self._watch_deadline is None:
            return
        # Any datagram from the UE (also a retransmission answered from the reply cache, when our
        # reply was lost) shows it is alive: the deadline runs from the last one.
        heard = self.last_heard_ue() if self.last_heard_ue is not None else None
        if heard is not None:
            self._watch_deadline = max(self._watch_deadline, heard + self.ue_timeout_s)
        clock = asyncio.get_running_loop()
        if clock.time() < self._watch_deadline:
            self._watchdog = clock.call_at(self._watch_deadline, self._on_watchdog_timer)
            return
        self._watch_deadline = None
        asyncio.ensure_future(self._ue_silent(self._watch_token))

    async def _ue_silent(self, token: int) -> None:
        async with self.lock:
            # The timer may fire while the UE's feedback is being served (the RIS is slow to
            # answer): that is the controller's delay, not the UE's silence. Serving it re-armed
            # or disarmed the watchdog, which changed the token.
            if token != self._watch_token or self.core.phase is not ctl.Phase.ADAPTING:
                return
            self.counters["ue_timeouts"] += 1
            log.warning("ue_silent_adaptation_aborted", adaptation=str(self.core.adaptation),
                        after_s=self.ue_timeout_s, trial=self.core.trial)
            try:
                await self._carry_out(self.core.handle(loop.Abort()))
            except DeviceError as exc:
                self.counters["device_errors"] += 1
                log.error("device_error", error=str(exc))

    def handle(self, request):
        """The endpoint's handler: a UE's Trigger or Feedback is answered (by ``reply``) once the
        RIS shows the next configuration; nothing waits in the datagram callback."""
        msg = request.message
        kind = type(msg)
        # Trigger, Feedback and StartRun come from the UE only: the endpoint core drops them from any
        # other role (protocol.SENDERS) before they get here.
        if kind is Feedback or kind is Trigger:
            event = controller_event(msg, request.boot_id)
            if not self.lock.try_acquire():
                return self._adapt_queued(event, kind)  # e.g. behind a repush: waits its turn in a task
            self._adapt_locked(event, kind, lambda reply: self.reply(request, reply))
            return ANSWER_LATER
        if kind is StartRun:
            return self._start_run(msg)
        if kind is StatusRequest:
            if request.peer_role == Role.UE:
                return self._status_when_idle()
            return StatusReply(self.status())
        return Nack(NackCode.UNSUPPORTED, f"{kind.__name__} is not served here")

    async def _adapt_queued(self, event, kind):
        await self.lock.acquire()
        answer: asyncio.Future = asyncio.get_running_loop().create_future()
        self._adapt_locked(event, kind, answer.set_result)
        return await answer

    def _adapt_locked(self, event, kind, answer) -> None:
        """Serve one Trigger or Feedback holding the lock; release it, then ``answer(reply)``."""
        before = self.core.counters.stale_feedback
        try:
            actions = self.core.handle(event)
        except Exception:
            self.lock.release()
            raise
        if not actions:
            self.lock.release()
            self.counters["rejected"] += 1
            if kind is Feedback and self.core.counters.stale_feedback > before:
                return answer(Nack(NackCode.STALE, "feedback for a trial that is not running"))
            return answer(None)  # a duplicate trigger while its adaptation runs: the reply will come

        def carried_out(reply, error) -> None:
            if error is None:
                self.lock.release()
                if type(reply) is TrialReady:
                    self._arm_watchdog()
                else:
                    self._disarm_watchdog()
                return answer(reply)
            if not isinstance(error, DeviceError):
                self.lock.release()
                log.error("adapt_failed", error=f"{type(error).__name__}: {error}")
                return answer(Nack(NackCode.INTERNAL, f"{type(error).__name__}: {error}"[:200]))
            self.counters["device_errors"] += 1
            log.error("device_error", error=str(error))
            self._disarm_watchdog()

            def aborted(_reply, _error) -> None:
                self.lock.release()
                answer(Nack(NackCode.DEVICE_ERROR, str(error)[:200]))

            try:
                self._carry_out_then(self.core.handle(loop.Abort()), aborted)
            except Exception:
                aborted(None, None)

        self._carry_out_then(actions, carried_out)

    async def _start_run(self, msg: StartRun):
        """A UE begins run ``msg.run_id``: start from the run's seeded initial configuration (or,
        resuming, from the configuration it kept), so the same run gives the same rows."""
        async with self.lock:
            self._disarm_watchdog()
            if self.core.phase is ctl.Phase.ADAPTING:
                await self._carry_out(self.core.handle(loop.Abort()))
            last_id = self.core.config_id
            core = self.rebuild()
            if msg.has_configuration:
                try:
                    core.restore({"kept": msg.states.tolist()})
                except ValueError:
                    return Nack(NackCode.BAD_REQUEST, "StartRun: the configuration does not fit this RIS")
            core.continue_ids_after(last_id)
            self.core = core
            try:
                await self._carry_out(self.core.start())  # shows the kept (initial or restored) configuration
            except DeviceError as exc:
                self.counters["device_errors"] += 1
                return Nack(NackCode.DEVICE_ERROR, str(exc)[:200])
            self.run_id = msg.run_id
            log.info("run_started", run_id=f"{msg.run_id:016x}", resumed=msg.has_configuration,
                     config_id=self.core.config_id)
            return RunStarted(msg.run_id, self.core.config_id, self.core.kept,
                              bits_per_element(self.core.num_states))

    async def _status_when_idle(self):
        # A UE asks at start-up: answer once what is queued on the RIS (e.g. restoring the kept
        # configuration for its predecessor's orphaned adaptation) is shown.
        async with self.lock:
            return StatusReply(self.status())

    def telemetry_state(self) -> dict:
        """What the live view shows of the controller, sampled every telemetry batch (nothing on
        the loop's path): what the RIS shows (during a trial the candidate, so the elements where
        it differs from ``kept`` are the subgroup under trial) and what it keeps."""
        c = self.core.counters
        shown = self.shown if self.shown is not None else self.core.applied
        return {"phase": self.core.phase.value, "trial": self.core.trial, "config_id": self.core.config_id,
                "shown": states_text(shown), "kept": states_text(self.core.kept), "trials": c.trials,
                "kept_flips": c.kept, "reverted": c.reverted, "adaptations": c.adaptations,
                "counters": endpoint_summary(self.endpoint_counters() if self.endpoint_counters else {})}

    def status(self) -> dict:
        c = self.core.counters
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
            "counters": self.endpoint_counters() if self.endpoint_counters is not None else {},
        }


async def serve(args, cfg, stop: asyncio.Event) -> int:
    net = Network.from_config(cfg, "controller", args.peer)
    layout = layout_from_config(cfg)
    core = build_controller(cfg, layout)
    holder: dict = {}

    def on_restart(role, boot_id):
        if "controller" not in holder:
            return None
        if role == Role.EMULATOR:
            return holder["controller"].repush()
        if role == Role.UE:
            return holder["controller"].ue_restarted()
        return None

    ep = await UdpEndpoint.create(*net.bind, Role.CONTROLLER, key=net.key, require_auth=net.require_auth,
                                  on_peer_restart=on_restart, policy=net.policy)
    telemetry = None
    try:
        driver = create_driver(
            "ris", cfg["drivers"]["ris"], source=source_of(cfg),
            context={"layout": layout, "config": cfg, "endpoint": ep, "emulator_address": net.peers["emulator"],
                     "network": net},
        )
        controller = holder["controller"] = Controller(cfg, driver, core)
        controller.last_heard_ue = lambda: ep.last_heard(Role.UE)
        controller.endpoint_counters = lambda: ep.counters
        controller.rebuild = lambda: build_controller(cfg, layout)
        controller.on_fatal = stop.set
        controller.reply = ep.reply
        ep.serve(controller.handle, net.reply_address)
        telemetry = telemetry_link(ep, net, "controller", controller.telemetry_state)
        host, port = ep.local_address
        log.info("started", bound=f"{host}:{port}", algorithm=core.algorithm.name, ris=cfg["drivers"]["ris"]["type"],
                 elements=layout.num_elements, boot_id=ep.boot_id, event_loop=running_loop_name())
        print(f"ris-controller listening on {host}:{port}", file=sys.stderr, flush=True)
        starter = asyncio.ensure_future(controller.start())
        stopper = asyncio.ensure_future(stop.wait())
        done, _ = await asyncio.wait({starter, stopper}, return_when=asyncio.FIRST_COMPLETED)
        if starter in done:
            starter.result()  # a RIS that never answered is a DeviceError: exit 1 with the message
            await stop.wait()
        else:
            starter.cancel()
        controller.save_state()
        await driver.close()
    finally:
        if telemetry is not None:
            await telemetry.close()
        await ep.close()
    if "controller" in holder:
        controller = holder["controller"]
        if controller.fatal is not None:
            raise controller.fatal  # run_daemon: one line, exit 74
        log.info("stopped", **controller.core.counters.__dict__)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ris-controller", description="RIS controller running a single-bit feedback algorithm.")
    common_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    return run_daemon("ris-controller", build_parser(), serve, argv, network_name="controller",
                      array_needs=codebook_array_needs)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
