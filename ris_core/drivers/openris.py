"""OpenRIS (J. Rains et al., github.com/jimrains/OpenRIS): 16 x 16-element tiles, 2 control bits
per element, driven from a Raspberry Pi that runs ``control/socket-server-tiles.py`` (TCP, port
13591 in that script).

The message format is the one the repository's MATLAB ``set_config.m`` sends and the server
parses, one message per tile:

* two ASCII digits, the tile number (``01``..); then
* the tile's 16 x 32 bit matrix as MATLAB's ``mat2str`` writes it without the brackets: the 32
  bits of a row separated by single spaces, rows separated by ``;``: 1023 characters, so the
  message is exactly 1025 bytes (the server reads it with one ``recv(1025)``).

The server answers one byte: ``a`` when the tile is set, ``b`` when it got fewer than 512 bits
(it then closes the connection). Board cell k of a tile is wire row k // 16, matrix columns
2(k % 16) and 2(k % 16) + 1, the control code's high bit first.

Which element sits on which cell is the ``bit_map``. The default, ``openris_matlab``, is the
authors' own ``mapbits_singletile(fliplr(conf))`` (``sendset.m``): element (i, j) of their
configuration matrix -> wire row j, column pair 15 - i (see ``bitmap.openris_matlab_cells``).
``set_config.m`` only frames a matrix that was mapped already. That the authors' matrix is the
front view is their code's evidence, not checked on a tile.

The two bits of a cell are the cell's two polarisations (hardware README: one HV5308 output per
polarisation per cell); which bit drives which linear polarisation is not written down anywhere
public, so ``state_codes`` ``[0, 2]`` switches only the first wire bit, ``[0, 1]`` only the second.

The server (``sock.listen(1)``, one ``accept`` at a time) serves one client at a time: a second
client connects, but nothing it sends is read until the first disconnects; then it is executed,
late. It knows tiles 1..3 (``tileif.py`` has three pin lists); any other tile number raises in
``setconf`` and the server process exits.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from ris_core.config import AnyValue, Host, List, Num, Opt
from ris_core.drivers import (
    RECONNECT_ARGUMENTS,
    Arguments,
    DeviceTimeout,
    DriverArgumentError,
    LinkLost,
    ReconnectingDriver,
    TcpStream,
    states_array,
)
from ris_core.drivers.bitmap import OPENRIS_PRESETS, BitMap, build_bit_map
from ris_core.log import get_logger

__all__ = ["OpenRis", "tile_message", "parse_tile_message", "openris_bit_map", "TILE_ROWS", "TILE_COLS",
           "TILE_CELLS", "MESSAGE_BYTES", "DEFAULT_BIT_MAP", "DEFAULT_KNOWN_TILES"]

TILE_ROWS = 16
TILE_COLS = 16
TILE_CELLS = TILE_ROWS * TILE_COLS
BITS_PER_CELL = 2
MESSAGE_BYTES = 1025
DEFAULT_PORT = 13591
DEFAULT_KNOWN_TILES = (1, 2, 3)  # tileif.py: SCLK/LATCH/DATA pin lists for three tiles
DEFAULT_BIT_MAP = "openris_matlab"

log = get_logger("drivers.openris")


def openris_bit_map(spec: Any = DEFAULT_BIT_MAP, *, board_cells: int, layout: Any = None,
                    key: str = "bit_map") -> BitMap:
    """An OpenRIS ``bit_map`` as the driver reads it: the OpenRIS presets on offer and, in the grid
    form, the authors' orientation unless ``order`` says otherwise (fakes use it to decode)."""
    return build_bit_map(spec, board_cells=board_cells, layout=layout, key=key,
                         presets=OPENRIS_PRESETS, default_order=DEFAULT_BIT_MAP)


def tile_message(tile: int, codes: Sequence[int] | np.ndarray) -> bytes:
    """The 1025-byte message setting ``tile`` to one 2-bit code (0..3) per cell (row-major)."""
    c = np.asarray(codes, dtype=np.int64).reshape(TILE_ROWS, TILE_COLS)
    if np.any((c < 0) | (c > 3)):
        raise ValueError("OpenRIS control codes are 0..3")
    bits = np.stack([(c >> 1) & 1, c & 1], axis=-1).reshape(TILE_ROWS, TILE_COLS * BITS_PER_CELL)
    body = ";".join(" ".join("1" if b else "0" for b in row) for row in bits)
    if not 1 <= tile <= 99:
        raise ValueError("tile numbers are 1..99")
    msg = f"{tile:02d}{body}".encode("ascii")
    assert len(msg) == MESSAGE_BYTES
    return msg


def parse_tile_message(msg: bytes) -> tuple[int, np.ndarray]:
    """(tile, 256 codes) of a message; ``ValueError`` if it is not one (inverse of ``tile_message``)."""
    if len(msg) != MESSAGE_BYTES or not msg[:2].isdigit():
        raise ValueError("not an OpenRIS tile message")
    words = msg[2:].replace(b";", b" ").split()
    if len(words) < TILE_CELLS * BITS_PER_CELL or any(w not in (b"0", b"1") for w in words):
        raise ValueError("an OpenRIS tile message carries 512 bits")
    bits = np.array([int(w) for w in words[: TILE_CELLS * BITS_PER_CELL]], dtype=np.int64).reshape(-1, 2)
    return int(msg[:2]), bits[:, 0] * 2 + bits[:, 1]


# Two ASCII digits on the wire: 1..99 is all a message can name (tile and tiles must be known_tiles).
_KNOWN_TILE = Num(integer=True, ge=1, le=99)


def _openris_across(a: dict, given: dict) -> dict:
    """The tiles the server knows, and the bit map on as many cells as they have."""
    known = a["known_tiles"]
    if a["tiles"] is None:
        tiles = [_known("tile", a["tile"], known)]
    else:
        tiles = [_known(f"tiles[{i}]", t, known) for i, t in enumerate(a["tiles"])]
    bit_map = openris_bit_map(a["bit_map"], board_cells=TILE_CELLS * len(tiles), layout=given.get("layout"))
    codes = np.arange(4, dtype=np.int64) if a["state_codes"] is None else np.array(a["state_codes"], dtype=np.int64)
    return {"tiles": tiles, "bit_map": bit_map, "state_codes": codes}


def _known(key: str, tile: int, known: list[int]) -> int:
    if tile not in known:
        raise DriverArgumentError(key, f"tile {tile} is not one the server knows ({', '.join(map(str, known))}; "
                                       "set known_tiles if your socket server drives more)")
    return tile


class OpenRis(ReconnectingDriver):
    """RIS driver for OpenRIS tiles behind the Pi's socket server.

    ``host``/``port``: the server; ``tile`` (one tile) or ``tiles`` (a list: board cell k lies on
    ``tiles[k // 256]``, cell ``k % 256``); ``known_tiles``: the tile numbers the server has pins
    for (default 1..3); ``timeout_s``; ``bit_map`` (element -> board cell, default
    ``openris_matlab``; ``openris_wire``/``identity`` is the wire order); ``state_codes``: 2-bit
    control code for each alphabet index (default: index = code);
    ``reconnect_attempts``/``reconnect_delay_s``.
    """

    name = "openris"
    ARGUMENTS = Arguments({
        "host": Host(doc="the Raspberry Pi running the socket server"),
        "port": Num(integer=True, ge=1, le=65535, doc="its TCP port"),
        "tile": Num(integer=True, doc="the one tile; one of known_tiles"),
        "tiles": Opt(List(None, Num(integer=True), min_len=1, unique=True), doc="several tiles, each one of known_tiles; board cell k on tiles[k // 256]"),
        "timeout_s": Num(gt=0, doc="longest wait for a connection or an acknowledgement"),
        "bit_map": AnyValue(doc="element -> board cell (docs/drivers.md, bit_map)"),
        "state_codes": Opt(List(None, Num(integer=True, ge=0, le=3), min_len=1),
                           doc="2-bit control code of each alphabet index"),
        "known_tiles": List(None, _KNOWN_TILE, min_len=1, doc="tile numbers the server has pins for"),
        **RECONNECT_ARGUMENTS,
    }, across=_openris_across)

    def __init__(
        self,
        host: str,
        port: int = DEFAULT_PORT,
        tile: int = 1,
        tiles: Sequence[int] | None = None,
        timeout_s: float = 1.0,
        bit_map: Any = DEFAULT_BIT_MAP,
        state_codes: Sequence[int] | None = None,
        reconnect_attempts: int = 3,
        reconnect_delay_s: float = 0.2,
        known_tiles: Sequence[int] = DEFAULT_KNOWN_TILES,
        layout: Any = None,
    ) -> None:
        a = self.ARGUMENTS.check(locals())  # the parameters, by the one declaration config --check uses
        super().__init__(reconnect_attempts=a["reconnect_attempts"], reconnect_delay_s=a["reconnect_delay_s"])
        self.host, self.port, self.timeout_s = a["host"], a["port"], a["timeout_s"]
        self.known_tiles, self.tiles = a["known_tiles"], a["tiles"]
        self.bit_map: BitMap = a["bit_map"]
        self.state_codes = a["state_codes"]
        self.where = f"{self.name} at {self.host}:{self.port}"
        # public: a test may put a MemoryLink there before the first call
        self.link = TcpStream(self.host, self.port, self.where, self.timeout_s)
        self.last_board: np.ndarray | None = None
        self._mapping_logged = False

    async def _connect(self) -> None:
        await self.link.open()
        if not self._mapping_logged:
            # Orientation is the one thing a wrong guess turns silently into wrong physics (a
            # pattern rotated by 90 degrees steers in elevation instead of azimuth): say it once.
            self._mapping_logged = True
            log.info("openris_mapping", device=self.where, bit_map=self.bit_map.description,
                     tiles=self.tiles, state_codes=self.state_codes.tolist())

    async def _disconnect(self) -> None:
        await self.link.close()

    async def _send_tile(self, tile: int, message: bytes) -> None:
        await self.link.write(message)
        try:
            ack = await self.link.read_available(self.timeout_s, max_bytes=1)
        except LinkLost:
            raise self._error(f"connection closed before the acknowledgement for tile {tile}", LinkLost) from None
        if ack == b"":
            # The Pi's server accepts one client at a time; a second one is connected but unread.
            raise self._error(f"no acknowledgement for tile {tile} within {self.timeout_s:g} s (the server "
                              "serves one client at a time: another client may hold the board)", DeviceTimeout)
        if ack == b"b":
            raise self._error(f"tile {tile} rejected the configuration (answer 'b')")
        if ack != b"a":
            raise self._error(f"unexpected acknowledgement for tile {tile}: {ack!r}")

    async def apply(self, states: Sequence[int]) -> None:
        """Send every tile its message; returns once each answered ``a``."""
        try:
            s = states_array(states, len(self.state_codes))
            board = self.bit_map.to_board(self.state_codes[s])
        except ValueError as exc:
            raise self._error(str(exc)) from None
        messages = [(t, tile_message(t, board[i * TILE_CELLS:(i + 1) * TILE_CELLS])) for i, t in enumerate(self.tiles)]

        async def op() -> None:
            for tile, message in messages:
                await self._send_tile(tile, message)
            self.last_board = board

        await self._call(op)

    async def read_back(self) -> None:
        """The server cannot report what the tiles show."""
        return None
