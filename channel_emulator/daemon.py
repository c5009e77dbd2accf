"""``channel-emulator``: the RIS board, the channel sounder and the xy table, emulated on one UDP port.

The daemon is its node (:class:`~channel_emulator.node.EmulatorNode`, sans-IO: the physics, the
modelled durations and the replies) on the one interpreter every daemon uses
(:mod:`ris_core.shell.interpreter`). It has no device of its own, so it registers no command
handler: it only serves requests, answers ``StatusRequest`` and greets the controller at start.

A continuous scan (``scan.mode: continuous``): the core knows the UE's trajectory and evaluates
the channel where the UE is at each measurement's instant; with ``emulator.clock: emulated`` it
owns the clock and every reply goes at once (the modelled durations advance its clock, not the
wall's), with ``wall`` the replies are paced in real time.

The true impairments live here; the controller never sees them.
"""

from __future__ import annotations

import argparse
import asyncio
import sys

from ris_core.net.protocol import Role
from ris_core.records.rundir import experiment_digests
from ris_core.shell.daemon import Network, common_arguments, run_daemon, running_loop_name
from ris_core.shell.clocked import clocked_interpreter, clocked_link
from ris_core.shell.sockets import bind_socket
from ris_core.shell.telemetry_link import telemetry_link
from ris_core.log import get_logger

from .core import EmulatorCore
from .lanes import lanes_from_config
from .node import NACK_OF_REFUSAL, EmulatorNode

__all__ = ["serve", "main", "build_parser", "NACK_OF_REFUSAL"]

log = get_logger("channel-emulator")


async def serve(args, cfg, stop: asyncio.Event, *, ready=None) -> int:
    net = Network.from_config(cfg, "emulator", args.peer)
    core = EmulatorCore.from_config(cfg)
    lanes, windows = lanes_from_config(cfg, core)  # several UEs (ues:): a lane each
    if lanes:
        core = lanes[0]
    sock = await bind_socket(*net.bind)
    # several UEs on the emulated clock: this daemon keeps the run's one virtual clock (ris_core/node/vclock.py)
    node = EmulatorNode(clocked_link(cfg, net, net.endpoint_core(Role.EMULATOR)), core,
                        controller_address=net.peers["controller"], experiment=experiment_digests(cfg), lanes=lanes,
                        windows=windows)
    shell = clocked_interpreter(cfg, net, node, sock, {}, name="channel-emulator", index=0)
    # no loop events of its own: its state (and counters) once a second is enough for the view
    telemetry = telemetry_link(shell, net, "emulator", node.telemetry_state,
                               interval_s=max(net.telemetry_interval_s, 1.0))
    host, port = shell.local_address
    log.info("started", bound=f"{host}:{port}", elements=core.model.m, boot_id=node.link.boot_id,
             impairments=core.model.impairments.any, event_loop=running_loop_name())
    print(f"channel-emulator listening on {host}:{port}", file=sys.stderr, flush=True)
    try:
        shell.begin(node.start)  # on the shared clock, as in simulate (ris_core/shell/clocked.py)
        await shell.wait(stop)
    finally:
        if telemetry is not None:
            await telemetry.close()
        await shell.close()
        log.info("stopped", **core.counters)
    if shell.error is not None:
        raise shell.error
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="channel-emulator", description="Emulated RIS, channel sounder and xy table.")
    common_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    return run_daemon("channel-emulator", build_parser(), serve, argv, network_name="emulator")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
