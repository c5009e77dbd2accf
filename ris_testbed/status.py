"""``ris-testbed status``: ask each daemon for its counters and state.

The request goes from the config's ``network.tool`` address, where the daemons send their replies
(they answer only configured addresses, never a datagram's source).
"""

from __future__ import annotations

import argparse
import asyncio
import json

from ris_core.config import load_config
from ris_core.daemon import Network
from ris_core.protocol import Role, StatusReply, StatusRequest
from ris_core.udp import PeerTimeout, UdpEndpoint

__all__ = ["query_status", "register"]

_TARGETS = {"emulator": "channel-emulator", "controller": "ris-controller", "ue_agent": "ue-agent"}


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


def cmd_status(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    result = asyncio.run(query_status(cfg, timeout_s=args.timeout_s))
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for name, st in result.items():
            addr = f"{cfg['network'][name]['host']}:{cfg['network'][name]['port']}"
            if st is None:
                print(f"{_TARGETS[name]:<17} {addr:<22} no answer")
                continue
            counters = st.pop("counters", {})
            state = st.pop("state", "?")
            st.pop("daemon", None)
            st.pop("configuration", None)
            st.pop("kept", None)
            print(f"{_TARGETS[name]:<17} {addr:<22} {state}")
            for k, v in list(st.items()) + list(counters.items()):
                print(f"    {k:<28} {v}")
    return 0 if all(v is not None for v in result.values()) else 1


def register(subparsers) -> None:
    p = subparsers.add_parser("status", help="print each daemon's counters and state")
    p.add_argument("--config", default=None, help="YAML config the daemons run with")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--timeout-s", type=float, default=1.0)
    p.set_defaults(func=cmd_status)
