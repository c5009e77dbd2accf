"""OpenSourceRIS (M. Heinrichs et al., github.com/mheinri/OpenSourceRIS): 16 x 16 elements, 1 bit
each, on a USB serial port (FTDI bridge, 115200 baud, 8N1).

The firmware's ASCII protocol, as its example code and ``main.c`` document it (lines end in \\n;
the board upper-cases what it receives):

=============================  ==============================================================
``!0X<64 hex digits>\\n``       set the pattern; answer ``#OK\\n``. The 256 bits, most significant
                               first, are the elements row by row (row 0 first, column 0 first).
``?Pattern\\n``                 answer ``#0X<64 hex digits>\\n``, the pattern now shown.
``!Reset\\n``                   restart; answer the start-up banner, which ends with ``#READY!``.
start-up banner                ``Open Source RIS`` / ``Firmware version: ..`` / ``Serial no.: ..``
                               / ``Row count: 16`` / ``Column count: 16`` / (blank) / ``#READY!``
=============================  ==============================================================

A malformed command gets no answer at all, so silence is reported as a timeout.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any

import numpy as np

from ris_core.drivers import (
    DriverArgumentError,
    ReconnectingDriver,
    SerialLine,
    check_bool,
    check_number,
    check_str,
    states_array,
)
from ris_core.drivers.bitmap import BitMap, build_bit_map

__all__ = ["OpenSourceRis", "pattern_hex", "parse_pattern_hex", "BOARD_ROWS", "BOARD_COLS", "BOARD_CELLS"]

BOARD_ROWS = 16
BOARD_COLS = 16
BOARD_CELLS = BOARD_ROWS * BOARD_COLS
HEX_DIGITS = BOARD_CELLS // 4

_PATTERN_RE = re.compile(rb"#0[Xx]([0-9A-Fa-f]{64})")
# Lines of the start-up banner (a board that restarts on its own prints them unasked).
_BANNER_RE = re.compile(
    rb"(|Open Source RIS|Firmware version: .*|Serial no\.: .*|Row count: \d+|Column count: \d+)"
)


def pattern_hex(bits: Sequence[int] | np.ndarray) -> str:
    """The 64 upper-case hex digits for 256 board bits (bit 0 is the most significant)."""
    b = np.asarray(bits, dtype=np.int64).reshape(-1)
    if len(b) != BOARD_CELLS or np.any((b != 0) & (b != 1)):
        raise ValueError("a pattern is 256 values of 0 or 1")
    return np.packbits(b.astype(np.uint8)).tobytes().hex().upper()


def parse_pattern_hex(digits: str | bytes) -> np.ndarray:
    """The 256 board bits of 64 hex digits (inverse of ``pattern_hex``)."""
    raw = bytes.fromhex(digits.decode("ascii") if isinstance(digits, bytes) else digits)
    if len(raw) != BOARD_CELLS // 8:
        raise ValueError("a pattern is 64 hex digits")
    return np.unpackbits(np.frombuffer(raw, dtype=np.uint8)).astype(np.int64)


class OpenSourceRis(ReconnectingDriver):
    """RIS driver for the OpenSourceRIS board.

    ``port``: serial device (or a pty, or any pyserial URL); ``baudrate``: 115200 (the board's);
    ``timeout_s``: longest wait for an answer; ``bit_map``: element -> board bit (see
    ``ris_core.drivers.bitmap``); ``verify``: read the pattern back after every change and compare;
    ``state_values``: board bit for each alphabet index (default ``[0, 1]``: index = bit);
    ``reset_on_connect``: send ``!Reset`` and wait for ``#READY!`` when connecting;
    ``reconnect_attempts``/``reconnect_delay_s``: bound the reconnection.
    """

    name = "opensourceris"

    def __init__(
        self,
        port: str,
        baudrate: int = 115200,
        timeout_s: float = 1.0,
        bit_map: Any = "identity",
        verify: bool = False,
        state_values: Sequence[int] | None = None,
        reset_on_connect: bool = False,
        reconnect_attempts: int = 3,
        reconnect_delay_s: float = 0.2,
        layout: Any = None,
    ) -> None:
        super().__init__(reconnect_attempts=reconnect_attempts, reconnect_delay_s=reconnect_delay_s)
        self.port = check_str("port", port)
        self.baudrate = int(check_number("baudrate", baudrate, gt=0, integer=True))
        self.timeout_s = float(check_number("timeout_s", timeout_s, gt=0))
        self.verify = check_bool("verify", verify)
        self.reset_on_connect = check_bool("reset_on_connect", reset_on_connect)
        self.bit_map: BitMap = build_bit_map(bit_map, board_cells=BOARD_CELLS, layout=layout)
        self.state_values = _state_values(state_values)
        self.where = f"{self.name} on {self.port}"
        self._line = SerialLine(self.port, self.baudrate, self.where)
        self._n_elements: int | None = self.bit_map.num_elements
        self.last_board: np.ndarray | None = None  # the board bits last acknowledged

    # --- link ------------------------------------------------------------------------------------

    async def _connect(self) -> None:
        await self._line.open()
        await self._line.discard_input()
        if self.reset_on_connect:
            await self._line.write(b"!Reset\n")
            await self._await_ready(self.timeout_s + 2.0)  # the board restarts before it talks
        self.last_board = await self._query_pattern()

    async def _disconnect(self) -> None:
        await self._line.close()

    async def _await_ready(self, timeout_s: float) -> None:
        for _ in range(16):
            line = (await self._line.readline(timeout_s, what="!Reset")).strip()
            if line == b"#READY!":
                return
            if not _BANNER_RE.fullmatch(line):
                raise self._garbage("!Reset", line)
        raise self._error("no #READY! after !Reset")

    def _garbage(self, command: str, line: bytes) -> Exception:
        return self._error(f"unexpected answer to {command}: {line[:80]!r}")

    async def _read_answer(self, command: str) -> bytes:
        """The next line starting with '#', skipping banner lines of a board that restarted."""
        for _ in range(16):
            line = (await self._line.readline(self.timeout_s, what=command)).strip()
            if line.startswith(b"#"):
                return line
            if not _BANNER_RE.fullmatch(line):
                raise self._garbage(command, line)
        raise self._error(f"no answer to {command} among the banner lines")

    async def _query_pattern(self, *, skip_ok: bool = False) -> np.ndarray:
        await self._line.write(b"?Pattern\n")
        line = await self._read_answer("?Pattern")
        if skip_ok and line == b"#OK":
            line = await self._read_answer("?Pattern")
        m = _PATTERN_RE.fullmatch(line)
        if m is None:
            raise self._garbage("?Pattern", line)
        return parse_pattern_hex(m.group(1))

    # --- RisDriver -------------------------------------------------------------------------------

    def _board_bits(self, states: Sequence[int]) -> np.ndarray:
        try:
            s = states_array(states, len(self.state_values))
            return self.bit_map.to_board(self.state_values[s])
        except ValueError as exc:
            raise self._error(str(exc)) from None

    async def apply(self, states: Sequence[int]) -> None:
        """Show ``states``; returns after the board's ``#OK`` (and the read-back, with ``verify``)."""
        board = self._board_bits(states)
        command = f"!0X{pattern_hex(board)}\n".encode("ascii")
        n = len(states)

        async def op() -> None:
            await self._line.write(command)
            line = await self._read_answer("!0X..")
            shown = None
            if line == b"#READY!":
                # The board restarted around our command, which it may or may not have taken:
                # ask what it shows (skipping a late #OK) and send the pattern again if needed.
                shown = await self._query_pattern(skip_ok=True)
                if not np.array_equal(shown, board):
                    await self._line.write(command)
                    line = await self._read_answer("!0X..")
                    shown = None
                else:
                    line = b"#OK"
            if line != b"#OK":
                raise self._garbage("!0X..", line)
            if self.verify:
                shown = shown if shown is not None else await self._query_pattern()
                if not np.array_equal(shown, board):
                    wrong = int(np.count_nonzero(shown != board))
                    raise self._error(f"read-back differs from the pattern sent in {wrong} bits")
                self.last_board = shown
            else:
                self.last_board = board

        await self._call(op)
        self._n_elements = n

    async def read_back(self) -> list[int]:
        """The element states the board shows now (asks it with ``?Pattern``)."""
        async def op() -> np.ndarray:
            self.last_board = await self._query_pattern()
            return self.last_board

        board = await self._call(op)
        values = self.bit_map.from_board(board, self._n_elements)
        inverse = {int(v): i for i, v in enumerate(self.state_values)}
        return [inverse.get(int(v), int(v)) for v in values]

    async def reset(self) -> None:
        """Restart the board (``!Reset``) and wait for ``#READY!``; the pattern is all zeros after."""
        async def op() -> None:
            await self._line.write(b"!Reset\n")
            await self._await_ready(self.timeout_s + 2.0)
            self.last_board = np.zeros(BOARD_CELLS, dtype=np.int64)

        await self._call(op)


def _state_values(values: Sequence[int] | None) -> np.ndarray:
    if values is None:
        return np.array([0, 1], dtype=np.int64)
    if not isinstance(values, (list, tuple)) or not values:
        raise DriverArgumentError("state_values", f"must be a list of 0/1 per alphabet index, got {values!r}")
    out = []
    for v in values:
        if isinstance(v, bool) or v not in (0, 1):
            raise DriverArgumentError("state_values", f"a 1-bit board takes 0 or 1, got {v!r}")
        out.append(int(v))
    return np.array(out, dtype=np.int64)
