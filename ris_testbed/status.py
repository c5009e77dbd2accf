"""``ris-testbed status``: ask each daemon for its counters and state.

The request goes from the config's ``network.tool`` address, where the daemons send their replies
(they answer only configured addresses, never a datagram's source), authenticated with the
config's key like every other datagram. A hardware config (no driver of type ``emulator``) has no
channel emulator, so it is not asked. ``--watch S`` asks again every S seconds until Ctrl-C. An OS
error (the tool's port in use, no such address) is one line, exit 2.

A ue-agent exits when its scan is done, so it cannot answer then: where it does not, its run
directory (``--out``, the ue-agent's default ``out/ue-agent`` unless given) says how it ended. A
complete run counts as an answer ("finished"); exit status 0 when every daemon answered or finished.
"""

from __future__ import annotations

import argparse
import asyncio
import errno
import json
import time
from pathlib import Path

from ris_core.config import Num, load_config, option_type, source_of
from ris_core.shell.daemon import Network
from ris_core.errors import ConfigError
from ris_core.net.protocol import Role, StatusReply, StatusRequest
from ris_core.records.rundir import Status, read_status
from ris_core.shell.udp import PeerTimeout, UdpEndpoint

__all__ = ["query_status", "register", "targets"]

_TARGETS = {"emulator": "channel-emulator", "controller": "ris-controller", "ue_agent": "ue-agent"}


def targets(cfg: dict) -> tuple[str, ...]:
    """The daemons this config runs: the emulator only where a driver is the emulator's."""
    emulated = any(spec.get("type") == "emulator" for spec in cfg["drivers"].values())
    return tuple(n for n in _TARGETS if n != "emulator" or emulated)


async def query_status(cfg: dict, names=tuple(_TARGETS), *, timeout_s: float = 1.0, peers=()) -> dict:
    """{name: status dict or None (no answer)} for the named daemons."""
    net = Network.from_config(cfg, "tool", peers)
    ep = await UdpEndpoint.create(*net.bind, Role.TOOL, key=net.key, require_auth=net.require_auth,
                                  policy=net.policy)
    try:
        async def one(name):
            try:
                reply = await ep.request(net.peers[name], StatusRequest(), persist=True, timeout_s=timeout_s)
            except PeerTimeout:
                return name, None
            return name, reply.message.json if isinstance(reply.message, StatusReply) else {"error": repr(reply.message)}

        return dict(await asyncio.gather(*(one(n) for n in names)))
    finally:
        await ep.close()


def _ask(cfg: dict, names, timeout_s: float) -> dict:
    try:
        return asyncio.run(query_status(cfg, names, timeout_s=timeout_s))
    except OSError as exc:
        tool = cfg["network"]["tool"]
        if exc.errno in (errno.EADDRINUSE, errno.EADDRNOTAVAIL, errno.EACCES):
            raise ConfigError(f"{source_of(cfg)}: network.tool: cannot bind {tool['host']}:{tool['port']}: "
                              f"{exc.strerror} (is another `ris-testbed status` running?)") from None
        raise ConfigError(f"status: {exc.strerror or exc}") from None


def finished_run(out: Path | None) -> dict | None:
    """What the ue-agent's run directory says of a run that ended (None: no run there, or one still
    running): ``{"state": "finished" | "stopped", "status", "positions_recorded", ...}``."""
    manifest = read_status(out) if out is not None else None
    if not manifest or manifest.get("status") in (None, Status.RUNNING):
        return None
    return {"state": "finished" if manifest["status"] == Status.COMPLETE else "stopped",
            "status": manifest["status"], "positions_recorded": manifest.get("positions_recorded"),
            "positions_total": manifest.get("positions_total"), "ended": manifest.get("ended"),
            "run_directory": str(out), "events": len(manifest.get("events") or [])}


def _print(cfg: dict, result: dict, as_json: bool, ended: dict | None = None) -> None:
    if as_json:
        print(json.dumps(result | ({"ue_agent_run": ended} if ended else {}), indent=2), flush=True)
        return
    for name, st in result.items():
        addr = f"{cfg['network'][name]['host']}:{cfg['network'][name]['port']}"
        if st is None and name == "ue_agent" and ended is not None:
            print(f"{_TARGETS[name]:<17} {addr:<22} {ended['state']}: run {ended['status']}, "
                  f"{ended['positions_recorded']} of {ended['positions_total']} positions recorded, ended "
                  f"{ended['ended']} ({ended['run_directory']}/run.json)")
            continue
        if st is None:
            print(f"{_TARGETS[name]:<17} {addr:<22} no answer")
            continue
        st = dict(st)
        counters = st.pop("counters", {})
        state = st.pop("state", "?")
        st.pop("daemon", None)
        st.pop("configuration", None)
        st.pop("kept", None)
        print(f"{_TARGETS[name]:<17} {addr:<22} {state}")
        for k, v in list(st.items()) + list(counters.items()):
            print(f"    {k:<28} {v}")
    print(flush=True)


def cmd_status(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    names = targets(cfg)
    try:
        while True:
            result = _ask(cfg, names, args.timeout_s)
            ended = finished_run(Path(args.out)) if result.get("ue_agent", {}) is None else None
            _print(cfg, result, args.json, ended)
            done = ended is not None and ended["state"] == "finished"  # a finished scan is no fault
            code = 0 if all(v is not None or (n == "ue_agent" and done) for n, v in result.items()) else 1
            if args.watch is None:
                return code
            time.sleep(args.watch)
    except KeyboardInterrupt:
        if args.watch is None:
            raise
        return 0


_TIMEOUT_S = Num(None, gt=0, le=3600)
_WATCH_S = Num(None, ge=0.1, le=86400)


def register(subparsers) -> None:
    p = subparsers.add_parser("status", help="print each daemon's counters and state")
    p.add_argument("--config", default=None, help="YAML config the daemons run with")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--timeout-s", type=option_type(_TIMEOUT_S, "--timeout-s"), default=1.0,
                   help="how long to wait for each daemon (default 1)")
    p.add_argument("--watch", type=option_type(_WATCH_S, "--watch"), default=None, metavar="S",
                   help="ask again every S seconds until Ctrl-C")
    p.add_argument("--out", default="out/ue-agent", metavar="RUN_DIR",
                   help="the ue-agent's run directory: where it does not answer, its run.json says whether it "
                        "finished (the ue-agent's --out)")
    p.set_defaults(func=cmd_status)
