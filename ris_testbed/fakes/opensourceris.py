"""A fake OpenSourceRIS board on a pty, parsing input the way the firmware's UART callback does.

Received characters are upper-cased; ``!`` starts a command and ``?`` a request (only when idle);
``\\n`` ends it; any other character outside the accepted set (digits, A-Z, ``-``, ``=``; only
letters in a request), including ``\\r``, silently discards what was received so far, as does
a buffer of 128 characters. Commands: ``!0X<64 hex>`` -> ``#OK``, ``!Reset`` -> banner,
``!BT-Key=dddddd`` -> ``#OK``; requests: ``?Pattern`` -> ``#0X<64 hex>``, ``?Vext`` -> ``#12.00 V``.
Anything malformed gets no answer.
"""

from __future__ import annotations

import os
import re

import numpy as np

from ris_core.drivers.opensourceris import BOARD_CELLS, parse_pattern_hex, pattern_hex
from ris_testbed.fakes import PtyFake, Session

__all__ = ["FakeOpenSourceRis", "BANNER"]

BANNER = (
    b"\nOpen Source RIS\nFirmware version: 1.0\nSerial no.: 0\n"
    b"Row count: 16\nColumn count: 16\n\n#READY!\n"
)
_FIFO_MAX = 128
_PATTERN = re.compile(rb"0X([0-9A-F]{64})\n")
_BT_KEY = re.compile(rb"BT-KEY=\d{6}\n")


class _Firmware(Session):
    def __init__(self, device: "FakeOpenSourceRis") -> None:
        self.device = device
        self.command = False
        self.request = False
        self.fifo = bytearray()

    def _reset(self) -> None:
        self.command = self.request = False
        self.fifo.clear()

    def feed(self, data: bytes, now: float) -> bytes:
        out = bytearray()
        for c in data.upper():
            if len(self.fifo) >= _FIFO_MAX:
                self._reset()
                continue
            ch = bytes([c])
            idle = not (self.command or self.request)
            if ch == b"!" and idle:
                self.command = True
            elif ch == b"?" and idle:
                self.request = True
            elif ch == b"\n":
                if self.command or self.request:
                    self.fifo += ch
                    line, was_command = bytes(self.fifo), self.command
                    self._reset()
                    out += self.device.execute(line, command=was_command)
                else:
                    self._reset()
            elif self.command and (ch.isdigit() or ch.isalpha() or ch in b"-="):
                self.fifo += ch
            elif self.request and ch.isalpha():
                self.fifo += ch
            else:
                self._reset()
        return bytes(out)


class FakeOpenSourceRis(PtyFake):
    """The board: ``pattern`` holds the 256 bits shown (bit k = row k // 16, column k % 16)."""

    kind = "opensourceris"

    def __init__(self, link_path: str | os.PathLike | None = None, *, banner_on_start: bool = True) -> None:
        super().__init__(link_path)
        self.pattern = np.zeros(BOARD_CELLS, dtype=np.int64)
        self.banner_on_start = banner_on_start
        self.commands: list[bytes] = []  # every complete command/request, without the newline
        self.resets = 0
        self.vext_v = 12.0

    def new_session(self) -> Session:
        return _Firmware(self)

    def on_link_up(self) -> None:
        if self.banner_on_start:
            self.send(BANNER)

    def execute(self, line: bytes, *, command: bool) -> bytes:
        """Answer one complete command (after ``!``) or request (after ``?``), upper-cased."""
        self.commands.append((b"!" if command else b"?") + line[:-1])
        if command:
            m = _PATTERN.fullmatch(line)
            if m:
                self.pattern = parse_pattern_hex(m.group(1))
                return b"#OK\n"
            if line == b"RESET\n":
                self.resets += 1
                self.pattern = np.zeros(BOARD_CELLS, dtype=np.int64)
                return BANNER
            if _BT_KEY.fullmatch(line):
                return b"#OK\n"
            return b""
        if line == b"PATTERN\n":
            return f"#0X{pattern_hex(self.pattern)}\n".encode("ascii")
        if line == b"VEXT\n":
            return f"#{self.vext_v:05.2f} V\n".encode("ascii")
        return b""
