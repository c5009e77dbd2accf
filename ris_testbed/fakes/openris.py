"""A fake OpenRIS Raspberry Pi socket server (``control/socket-server-tiles.py``) on TCP.

It collects 1025-byte messages (two tile digits and 512 bits written as MATLAB's ``mat2str``),
answers ``a`` after setting the tile, or ``b`` and closes the connection when a message carries
fewer than 512 bits. A message that does not parse at all closes the connection without an
answer. As the real server:

* it serves one client at a time (``listen(1)`` and one ``accept`` loop): a second client
  connects, but what it sends is read only once the first has gone, and is then executed, late;
* a tile it has no pins for (``tileif.py`` knows 1..3) raises in ``setconf`` and the server
  process exits: the connection closes without an answer and every later connection is refused
  (``crashed`` turns true).

``tiles[t]`` holds the codes by wire cell (row-major: cell k = wire row k // 16, pair k % 16).
"""

from __future__ import annotations

import asyncio

import numpy as np

from ris_core.drivers.openris import DEFAULT_PORT, MESSAGE_BYTES, TILE_CELLS
from ris_testbed.fakes.base import Session, TcpFake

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

    def __init__(self, host: str = "127.0.0.1", port: int = 0, *, known_tiles=(1, 2, 3)) -> None:
        super().__init__(host, port)
        self.tiles: dict[int, np.ndarray] = {}
        self.messages: list[bytes] = []
        self.known_tiles = tuple(known_tiles)
        self.crashed = False
        self.waiting = 0  # clients connected but not served yet
        self._one_client: asyncio.Lock | None = None

    def new_session(self) -> Session:
        return _Server(self)

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self._one_client is None:
            self._one_client = asyncio.Lock()
        task = asyncio.current_task()
        if task is not None:
            self._tasks.add(task)  # so that stop() cancels a client still waiting its turn
        self.waiting += 1
        queued = True
        try:
            async with self._one_client:
                self.waiting -= 1
                queued = False
                if self.crashed:
                    return
                await super()._client(reader, writer)
        except asyncio.CancelledError:
            pass
        finally:
            if queued:
                self.waiting -= 1
            writer.close()
            if task is not None:
                self._tasks.discard(task)

    def open_memory(self, link):
        if self.crashed:  # the script died: nothing listens any more
            raise ConnectionRefusedError(111, "Connection refused")
        return super().open_memory(link)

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
        tile = int(msg[:2])
        if tile not in self.known_tiles:
            # IndexError on the pin lists in tileif.setconf: the script dies with the socket.
            self.crashed = True
            session.closing = True
            if self._server is not None:
                self._server.close()
            return b""
        b = np.array(bits[: 2 * TILE_CELLS], dtype=np.int64).reshape(-1, 2) > 0
        self.tiles[tile] = b[:, 0] * 2 + b[:, 1]
        return b"a"
