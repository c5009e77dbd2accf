"""Who an endpoint answers, by peer: the reply address of each (role, instance) it serves."""

from __future__ import annotations

from typing import Any

from ris_core.net.events import Addr, Peer
from ris_core.net.protocol import Role

__all__ = ["PeerTable"]


class PeerTable(dict):
    """Peer -> reply address, keyed by (role, instance); a bare role means its instance 0, so
    ``core.reply_address[Role.UE] = addr`` and ``Role.UE in core.reply_address`` work as in v2."""

    @staticmethod
    def _key(p: Any) -> Peer:
        return (Role(p[0]), int(p[1])) if isinstance(p, tuple) else (Role(p), 0)

    def __setitem__(self, p: Any, addr: Addr) -> None:
        super().__setitem__(self._key(p), tuple(addr))

    # A (role, instance) pair read from a header is a key as it stands: looked up directly, it is
    # normalised only when that misses (a bare role, or an instance given as another type). Three
    # lookups a request served; with the codec's byte check of a configuration (wire/fields.py):
    # 7 % of the loop's CPU per trial.
    def __getitem__(self, p: Any) -> Addr:
        if type(p) is tuple and dict.__contains__(self, p):
            return dict.__getitem__(self, p)
        return super().__getitem__(self._key(p))

    def __contains__(self, p: object) -> bool:
        return (type(p) is tuple and dict.__contains__(self, p)) or super().__contains__(self._key(p))

    def __delitem__(self, p: Any) -> None:
        super().__delitem__(self._key(p))

    def get(self, p: Any, default: Any = None) -> Any:
        if type(p) is tuple and (addr := dict.get(self, p)) is not None:
            return addr
        return super().get(self._key(p), default)
