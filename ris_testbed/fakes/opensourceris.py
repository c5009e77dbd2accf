"""A fake OpenSourceRIS board on a pty, parsing input the way the firmware's UART callback does.

Received characters are upper-cased; ``!`` starts a command and ``?`` a request (only when idle);
``\\n`` ends it; any other character outside the accepted set (digits, A-Z, ``-``, ``=``; only
letters in a request), including ``\\r``, silently discards what was received so far, as does
a buffer of 128 characters. Commands: ``!0X<64 hex>`` -> ``#OK``, ``!Reset`` -> banner,
``!BT-Key=dddddd`` -> ``#OK``; requests: ``?Pattern`` -> ``#0X<64 hex>``, ``?Vext`` -> ``#12.00 V``.
Anything malformed gets no answer.

Timing rules of the firmware that the fake keeps:

* A complete command waits in the FIFO, flags still set, until the main loop answers it. A
  character that arrives meanwhile is not a valid start (the flags are not clear), so the UART
  callback empties the FIFO: the waiting command is destroyed, and the one behind it loses its
  ``!``/``?`` and is dropped too. The fake answers at the end of each burst of input it reads, so
  a command followed by more input in the same burst gets no answer.
* ``!Reset`` restarts the board: it is deaf for ``reset_deaf_s`` (main.c's start-up: the
  Bluetooth module's reset and 200 ms buffer flush, then 2 x 100 ms, before the receive interrupt
  is enabled: about 0.5 s), then prints the 8-line banner (``\\n`` + 5 lines + ``\\n#READY!``).
  ``restart()`` does the same unasked, as a brown-out would.
"""

from __future__ import annotations

import asyncio
import os
import re

import numpy as np

from ris_core.drivers.opensourceris import BOARD_CELLS, parse_pattern_hex, pattern_hex
from ris_testbed.fakes.base import PtyFake, Session

__all__ = ["FakeOpenSourceRis", "BANNER"]

BANNER = (
    b"\nOpen Source RIS\nFirmware version: 1.1\nSerial no.:   0\n"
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
        self.pending: tuple[bytes, bool] | None = None  # complete, not answered yet

    def _reset(self) -> None:
        self.command = self.request = False
        self.fifo.clear()

    def feed(self, data: bytes, now: float) -> bytes:
        if self.device.is_deaf(now):
            return b""  # restarting: the receive interrupt is not enabled yet
        out = bytearray()
        for c in data.upper():
            if self.pending is not None:
                # Flags still set: whatever this character is, the callback clears the FIFO.
                self.pending = None
                self.device.destroyed += 1
                self._reset()
                continue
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
                    self.pending = (bytes(self.fifo), self.command)
                else:
                    self._reset()
            elif self.command and (ch.isdigit() or ch.isalpha() or ch in b"-="):
                self.fifo += ch
            elif self.request and ch.isalpha():
                self.fifo += ch
            else:
                self._reset()
        if self.pending is not None:  # the main loop gets to it: answer
            line, was_command = self.pending
            self.pending = None
            self._reset()
            out += self.device.execute(line, command=was_command, now=now)
        return bytes(out)


class FakeOpenSourceRis(PtyFake):
    """The board: ``pattern`` holds the 256 bits shown (bit k = row k // 16, column k % 16)."""

    kind = "opensourceris"

    def __init__(self, link_path: str | os.PathLike | None = None, *, banner_on_start: bool = True,
                 reset_deaf_s: float = 0.5) -> None:
        super().__init__(link_path)
        self.pattern = np.zeros(BOARD_CELLS, dtype=np.int64)
        self.banner_on_start = banner_on_start
        self.reset_deaf_s = float(reset_deaf_s)
        self.commands: list[bytes] = []  # every complete command/request, without the newline
        self.resets = 0  # restarts, asked (!Reset) or not (restart())
        self.destroyed = 0  # commands destroyed by input arriving before their answer
        self.vext_v = 12.0
        self._deaf_until = -1.0
        self._banner_timer: asyncio.TimerHandle | None = None

    def new_session(self) -> Session:
        return _Firmware(self)

    def on_link_up(self) -> None:
        if self.banner_on_start:
            self.send(BANNER)

    def is_deaf(self, now: float) -> bool:
        return now < self._deaf_until

    def restart(self, now: float | None = None) -> None:
        """The board restarts: pattern all zeros, deaf for ``reset_deaf_s``, then the banner."""
        self.resets += 1
        self.pattern = np.zeros(BOARD_CELLS, dtype=np.int64)
        loop = self._loop
        if now is None:
            now = loop.time() if loop is not None else 0.0
        self._deaf_until = now + self.reset_deaf_s
        if self._session is not None:
            self._session._reset()
            self._session.pending = None
        if loop is not None and self._started:
            if self._banner_timer is not None:
                self._banner_timer.cancel()
            self._banner_timer = loop.call_at(self._deaf_until, self._power_up)

    def _power_up(self) -> None:
        self._banner_timer = None
        if self._session is not None:
            self._session._reset()
        self.send(BANNER)

    async def stop(self) -> None:
        if self._banner_timer is not None:
            self._banner_timer.cancel()
            self._banner_timer = None
        await super().stop()

    def execute(self, line: bytes, *, command: bool, now: float | None = None) -> bytes:
        """Answer one complete command (after ``!``) or request (after ``?``), upper-cased."""
        self.commands.append((b"!" if command else b"?") + line[:-1])
        if command:
            m = _PATTERN.fullmatch(line)
            if m:
                self.pattern = parse_pattern_hex(m.group(1))
                return b"#OK\n"
            if line == b"RESET\n":
                self.restart(now)  # no answer now: the banner comes when it has restarted
                return b""
            if _BT_KEY.fullmatch(line):
                return b"#OK\n"
            return b""
        if line == b"PATTERN\n":
            return f"#0X{pattern_hex(self.pattern)}\n".encode("ascii")
        if line == b"VEXT\n":
            return f"#{self.vext_v:05.2f} V\n".encode("ascii")
        return b""
