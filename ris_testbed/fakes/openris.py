"""A fake OpenRIS Raspberry Pi socket server (``control/socket-server-tiles.py``) on TCP.

It collects 1025-byte messages (two tile digits and 512 bits written as MATLAB's ``mat2str``),
answers ``a`` after setting the tile, or ``b`` and closes the connection when a message carries
fewer than 512 bits. A message that does not parse at all (the real server crashes on it) closes
the connection without an answer.
"""

from __future__ import annotations

import numpy as np

from ris_core.drivers.openris import DEFAULT_PORT, MESSAGE_BYTES, TILE_CELLS
from ris_testbed.fakes import Session, TcpFake

__all__ = ["FakeOpenRis", "DEFAULT_PORT"]


class _Server(Session):
    def __init__(self, device: "FakeOpenRis") -> None:
        self.device = device
        self.buffer = bytearray()
        self.closing = False

    def feed(self, data: bytes, now: float) -> bytes:
        self.buffer += data
        out = bytearray()
        while len(self.buffer) >= MESSAGE_BYTES and not self.closing:
            msg = bytes(self.buffer[:MESSAGE_BYTES])
            del self.buffer[:MESSAGE_BYTES]
            out += self.device.execute(msg, self)
        return bytes(out)


class FakeOpenRis(TcpFake):
    """``tiles[t]`` holds the 256 control codes (0..3, row-major) last set on tile ``t``."""

    kind = "openris"

    def __init__(self, host: str = "127.0.0.1", port: int = 0) -> None:
        super().__init__(host, port)
        self.tiles: dict[int, np.ndarray] = {}
        self.messages: list[bytes] = []

    def new_session(self) -> Session:
        return _Server(self)

    def garbage(self, answer: bytes) -> bytes:
        return b"?"

    def board(self, tiles: list[int]) -> np.ndarray:
        """The codes of ``tiles`` concatenated (tiles never set read as zeros)."""
        return np.concatenate([self.tiles.get(t, np.zeros(TILE_CELLS, dtype=np.int64)) for t in tiles])

    def execute(self, msg: bytes, session: _Server) -> bytes:
        self.messages.append(msg)
        if not msg[:2].isdigit():
            session.closing = True  # int() of the tile digits raises in the real server
            return b""
        words = msg[2:].replace(b";", b" ").split()
        try:
            bits = [int(w) for w in words]
        except ValueError:
            session.closing = True
            return b""
        if len(bits) < 2 * TILE_CELLS:
            session.closing = True
            return b"b"
        b = np.array(bits[: 2 * TILE_CELLS], dtype=np.int64).reshape(-1, 2) > 0
        self.tiles[int(msg[:2])] = b[:, 0] * 2 + b[:, 1]
        return b"a"
