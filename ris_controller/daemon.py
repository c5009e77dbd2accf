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
from pathlib import Path

import numpy as np

from ris_core.daemon import Network, common_arguments, run_daemon, running_loop_name
from ris_core.drivers import create_driver
from ris_core.errors import DeviceError
from ris_core.log import get_logger
from ris_core.protocol import (
    Feedback, Finished, FinishReason, Nack, NackCode, Role, StatusReply, StatusRequest, TrialReady, Trigger,
)
from ris_core.config import source_of
from ris_core.results import RecordError, write_json_atomic
from ris_core.signal_model import layout_from_config
from ris_core.udp import UdpEndpoint

from . import core as ctl
from .core import build_controller

log = get_logger("ris-controller")


class Controller:
    def __init__(self, cfg: dict, driver, core: ctl.ControllerCore) -> None:
        self.cfg = cfg
        self.driver = driver
        self.core = core
        self.ue_timeout_s = cfg["controller"]["ue_timeout_s"]
        self.state_file = Path(cfg["controller"]["state_file"]) if cfg["controller"]["state_file"] else None
        self.lock = asyncio.Lock()
        self.counters = {"device_errors": 0, "ue_timeouts": 0, "rejected": 0, "repushed": 0}
        self._watchdog: asyncio.TimerHandle | None = None
        self._watch_deadline: float | None = None  # None: disarmed
        self._watch_token = 0
        self.shown = None  # what the RIS confirmed last
        self.fatal: RecordError | None = None  # a state file that could not be written
        self.on_fatal = None  # called once then (serve stops the daemon)

    # --- the RIS -----------------------------------------------------------------------------------

    async def _carry_out(self, actions) -> object | None:
        """Apply configurations in order; return the message for the UE, if any."""
        reply = None
        for act in actions:
            if isinstance(act, ctl.ApplyConfiguration):
                await self.driver.apply(act.states)
                self.shown = act.states
            elif isinstance(act, ctl.TrialReady):
                key = act.adaptation
                reply = TrialReady(key[1], act.trial, act.label[:32])
            elif isinstance(act, ctl.AdaptationFinished):
                reply = Finished(act.adaptation[1], act.trials, FinishReason(int(act.reason)))
                self.save_state()
        return reply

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
                await self._carry_out(self.core.handle(ctl.Abort()))
            except DeviceError as exc:
                self.counters["device_errors"] += 1
                log.error("device_error", error=str(exc))

    def heard(self, dg) -> None:
        """Any datagram from the UE (also a retransmission answered from the reply cache, when
        our reply was lost) shows it is alive: the watchdog restarts."""
        if self._watch_deadline is not None and dg.sender_role == Role.UE:
            self._arm_watchdog()

    def _arm_watchdog(self) -> None:
        # Restarting the watchdog only moves its deadline (every trial does, twice); the one
        # timer is re-armed for the rest when it fires early. A call_later and a cancel per
        # datagram were a measurable part of the controller's time per trial.
        loop = asyncio.get_running_loop()
        self._watch_token += 1
        self._watch_deadline = loop.time() + self.ue_timeout_s
        if self._watchdog is None:
            self._watchdog = loop.call_at(self._watch_deadline, self._on_watchdog_timer)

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
        loop = asyncio.get_running_loop()
        if loop.time() < self._watch_deadline:
            self._watchdog = loop.call_at(self._watch_deadline, self._on_watchdog_timer)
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
                await self._carry_out(self.core.handle(ctl.Abort()))
            except DeviceError as exc:
                self.counters["device_errors"] += 1
                log.error("device_error", error=str(exc))

    async def handle(self, dg, addr):
        msg = dg.message
        kind = type(msg)
        if kind is not Feedback and kind is not Trigger:
            return await self._handle_other(dg, msg)
        if dg.sender_role != Role.UE:
            self.counters["rejected"] += 1
            return Nack(NackCode.BAD_REQUEST, f"{kind.__name__} is served for the UE only")
        key = (dg.boot_id, msg.adaptation_id)  # a restarted UE never continues an old adaptation
        if kind is Feedback:
            event = ctl.Feedback(key, msg.trial, msg.worse, msg.above_threshold)
        else:
            event = ctl.Trigger(key)
        # acquire/release rather than `async with`: two coroutine layers less on every trial
        await self.lock.acquire()
        try:
            before = self.core.counters.stale_feedback
            actions = self.core.handle(event)
            if not actions:
                self.counters["rejected"] += 1
                if kind is Feedback and self.core.counters.stale_feedback > before:
                    return Nack(NackCode.STALE, "feedback for a trial that is not running")
                return None  # a duplicate trigger while its adaptation runs: the reply will come
            try:
                reply = await self._carry_out(actions)
            except DeviceError as exc:
                self.counters["device_errors"] += 1
                log.error("device_error", error=str(exc))
                self._disarm_watchdog()
                try:
                    await self._carry_out(self.core.handle(ctl.Abort()))
                except DeviceError:
                    pass
                return Nack(NackCode.DEVICE_ERROR, str(exc)[:200])
        finally:
            self.lock.release()
        if type(reply) is TrialReady:
            self._arm_watchdog()
        else:
            self._disarm_watchdog()
        return reply

    async def _handle_other(self, dg, msg):
        if isinstance(msg, StatusRequest):
            if dg.sender_role == Role.UE:
                # A UE asks at start-up: answer once what is queued on the RIS (e.g. restoring the
                # kept configuration for its predecessor's orphaned adaptation) is shown.
                async with self.lock:
                    pass
            return StatusReply(self.status())
        return Nack(NackCode.UNSUPPORTED, f"{type(msg).__name__} is not served here")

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
                                  on_peer_restart=on_restart)
    try:
        driver = create_driver(
            "ris", cfg["drivers"]["ris"], source=source_of(cfg),
            context={"layout": layout, "config": cfg, "endpoint": ep, "emulator_address": net.peers["emulator"],
                     "network": net},
        )
        controller = holder["controller"] = Controller(cfg, driver, core)
        controller.on_fatal = stop.set
        ep.on_peer_datagram = controller.heard

        async def handler(dg, addr):
            reply = await controller.handle(dg, addr)
            if isinstance(reply, StatusReply):
                reply = StatusReply(reply.json | {"counters": dict(ep.counters)})
            return reply

        ep.serve(handler, net.reply_address)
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
        await ep.close()
    if controller.fatal is not None:
        raise controller.fatal  # run_daemon: one line, exit 74
    log.info("stopped", **core.counters.__dict__)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ris-controller", description="RIS controller running a single-bit feedback algorithm.")
    common_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    return run_daemon("ris-controller", build_parser(), serve, argv, network_name="controller")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
