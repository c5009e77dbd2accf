"""``ris-controller``: the controller's node behind a UDP socket, driving the RIS through its driver.

The daemon is its node (:class:`~ris_controller.node.ControllerNode`: the core, the UE watchdog,
the turns of the RIS, sans-IO) on the one interpreter every daemon uses
(:mod:`ris_core.shell.interpreter`). What is left here is the config, the RIS driver (an emulated
RIS is the channel-emulator peer, asked by the node itself; hardware is reached by the
``ShowStates`` command) and ``controller.state_file``: read at start, so the kept configuration
survives a restart, and written atomically after every adaptation and at exit.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
from pathlib import Path

from ris_core.config import source_of
from ris_core.drivers import create_driver
from ris_core.log import get_logger
from ris_core.net.protocol import Role
from ris_core.node.commands import ShowStates
from ris_core.records.results import RecordError, write_json_atomic
from ris_core.model.signal_model import layout_from_config
from ris_core.records.rundir import experiment_digests
from ris_core.shell.daemon import Network, common_arguments, run_daemon, running_loop_name
from ris_core.model.ues import shared_clock
from ris_core.shell.clocked import clocked_interpreter, clocked_link
from ris_core.shell.sockets import bind_socket
from ris_core.shell.telemetry_link import telemetry_link

from .algorithms.codebook import codebook_array_needs
from .core import build_controller
from .node import ControllerNode, SaveState

log = get_logger("ris-controller")


def restore_state(core, state_file: Path | None) -> None:
    """The kept configuration a previous run of this daemon left (``controller.state_file``); a
    file that cannot be used is said and left alone (the seeded initial configuration is used)."""
    if state_file is None or not state_file.exists():
        return
    try:
        core.restore(json.loads(state_file.read_text()))
        log.info("state_restored", file=str(state_file), config_id=core.config_id)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        log.warning("state_file_unusable", file=str(state_file), error=str(exc))


def state_writer(state_file: Path):
    """The handler of :class:`SaveState`: atomic (a rename), so a disk that fails leaves the
    previous file whole; the :class:`RecordError` naming the file stops the daemon (exit 74)."""
    def save(cmd: SaveState) -> None:
        try:
            write_json_atomic(state_file, cmd.snapshot)
        except OSError as exc:
            error = exc if isinstance(exc, RecordError) else RecordError(state_file, exc)
            log.error("state_file_unwritable", file=str(state_file), error=str(error))
            raise error from None

    return save


async def serve(args, cfg, stop: asyncio.Event) -> int:
    net = Network.from_config(cfg, "controller", args.peer)
    layout = layout_from_config(cfg)
    core = build_controller(cfg, layout)
    state_file = Path(cfg["controller"]["state_file"]) if cfg["controller"]["state_file"] else None
    restore_state(core, state_file)
    spec = cfg["drivers"]["ris"]
    emulated = spec["type"] == "emulator"
    sock = await bind_socket(*net.bind)
    ctl = cfg["controller"]
    sharing = {}
    if cfg.get("ues"):  # several UEs (issue 30): every UE the config lists, each its instance
        ues = tuple(range(len(cfg["ues"])))
        sharing = {"sharing": ctl["sharing"], "joint_rule": ctl["joint_rule"], "ues": ues, "slot_s": ctl["slot_s"]}
        if ctl["sharing"] == "time_shared":  # each UE its own core and seeded start (UE 0's: this one)
            sharing["cores"] = {0: core} | {i: build_controller(cfg, layout, instance=i) for i in ues[1:]}
    def rebuild():
        """A run's fresh core; time shared, every UE's fresh core too (UE 0's is the node's, as in simulate)."""
        cores = sharing.get("cores")
        if cores is None:
            return build_controller(cfg, layout)
        cores.update({i: build_controller(cfg, layout, instance=i) for i in cores})
        return cores[0]

    node = ControllerNode(clocked_link(cfg, net, net.endpoint_core(Role.CONTROLLER)), core, rebuild=rebuild,
                          ue_timeout_s=ctl["ue_timeout_s"],
                          emulator_address=net.peers["emulator"] if emulated else None,
                          peer_timeout_s=net.peer_timeout_s, rto_s=net.rto_s, save_state=state_file is not None,
                          experiment=experiment_digests(cfg), probe_quiet_ues=not shared_clock(cfg), **sharing)
    shell = clocked_interpreter(cfg, net, node, sock, {}, name="ris-controller", index=1)
    driver = None
    try:
        if not emulated:  # (a lab's driver may talk to a peer over this daemon's socket: shell.port)
            driver = create_driver("ris", spec, source=source_of(cfg),
                                   context={"layout": layout, "config": cfg, "network": net, "endpoint": shell.port,
                                            "emulator_address": net.peers["emulator"]})
            shell.handlers[ShowStates] = lambda cmd: driver.apply(cmd.states)
    except BaseException:
        await shell.close()
        raise
    if state_file is not None:
        shell.handlers[SaveState] = state_writer(state_file)
    telemetry = telemetry_link(shell, net, "controller", node.telemetry_state)
    host, port = shell.local_address
    log.info("started", bound=f"{host}:{port}", algorithm=core.algorithm.name, ris=spec["type"],
             elements=layout.num_elements, boot_id=node.link.boot_id, event_loop=running_loop_name())
    print(f"ris-controller listening on {host}:{port}", file=sys.stderr, flush=True)
    try:
        shell.begin(node.start)  # on the shared clock, as in simulate (ris_core/shell/clocked.py)
        await shell.wait(stop)
    finally:
        if telemetry is not None:
            await telemetry.close()
        await shell.close()
        try:
            if state_file is not None and shell.error is None:
                state_writer(state_file)(SaveState(node.core.snapshot()))
        finally:
            if driver is not None:
                await driver.close()
    if shell.error is not None:
        raise shell.error  # run_daemon: one line; a RIS that never answered exits 1, a disk 74
    log.info("stopped", **node.core_counters().__dict__)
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
