"""OpenSourceRIS (M. Heinrichs et al., github.com/mheinri/OpenSourceRIS): 16 x 16 elements, 1 bit
each, on a USB serial port (FTDI bridge, 115200 baud, 8N1).

The firmware's ASCII protocol, as its example code and ``main.c`` document it (lines end in \\n;
the board upper-cases what it receives):

=============================  ==============================================================
``!0X<64 hex digits>\\n``       set the pattern; answer ``#OK\\n``. The 256 bits, most significant
                               first, are the elements row by row (row 0 first, column 0 first).
``?Pattern\\n``                 answer ``#0X<64 hex digits>\\n``: the hex string last accepted
                               (an echo; the firmware never reads the hardware back).
``!Reset\\n``                   restart; answer the start-up banner, which ends with ``#READY!``.
start-up banner                ``Open Source RIS`` / ``Firmware version: ..`` / ``Serial no.: ..``
                               / ``Row count: 16`` / ``Column count: 16`` / (blank) / ``#READY!``
=============================  ==============================================================

A malformed command gets no answer at all, so silence is reported as a timeout. One command at
a time: a character that arrives before the board has answered destroys the command waiting.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any

import numpy as np

from ris_core.config import AnyValue, Bool, List, Num, Opt, SerialPort
from ris_core.drivers import (
    RECONNECT_ARGUMENTS,
    Arguments,
    DeviceTimeout,
    DriverArgumentError,
    ReconnectingDriver,
    SerialLine,
    states_array,
)
from ris_core.drivers.bitmap import BitMap, build_bit_map
from ris_core.log import get_logger

__all__ = ["OpenSourceRis", "pattern_hex", "parse_pattern_hex", "BOARD_ROWS", "BOARD_COLS", "BOARD_CELLS"]

BOARD_ROWS = 16
BOARD_COLS = 16
BOARD_CELLS = BOARD_ROWS * BOARD_COLS
HEX_DIGITS = BOARD_CELLS // 4

log = get_logger("drivers.opensourceris")

_PATTERN_RE = re.compile(rb"#0[Xx]([0-9A-Fa-f]{64})")
# Lines of the start-up banner before #READY! (main.c's initString0..5: a blank line, five text
# lines, a blank line, #READY!). A board that restarts on its own prints them unasked.
_BANNER_RE = re.compile(
    rb"(|Open Source RIS|Firmware version: .*|Serial no\.: .*|Row count: \d+|Column count: \d+)"
)
_BANNER_LINES = 8
_QUIET_S = 0.2  # how long the line must stay silent after a banner before we talk again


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
    ``ris_core.drivers.bitmap``); ``echo_check``: after every ``#OK`` ask ``?Pattern`` and compare
    the board's echo with the pattern sent (``verify`` is the old name of the same key);
    ``state_values``: board bit for each alphabet index (default ``[0, 1]``: index = bit);
    ``reset_on_connect``: send ``!Reset`` and wait for ``#READY!`` when connecting;
    ``reconnect_attempts``/``reconnect_delay_s``: bound the reconnection.

    What ``echo_check`` can catch: ``?Pattern`` answers the hex string the firmware last accepted
    (``currentPattern`` in main.c); it never reads the shift registers or the diodes. So the check
    catches a board that acknowledged but kept its previous pattern, and a pattern changed on its
    way (and accepted as another valid pattern); not a stuck element, a dead driver chip or a
    missing supply.

    A restart the driver did not ask for (brown-out, watchdog, someone pressing reset) shows up as
    banner lines where an answer was expected, at connect, ``apply``, ``read_back`` or the echo
    check. The board then shows all zeros and may have lost the command in flight: the driver
    waits for the line to go quiet, sends the last applied pattern again, repeats its command and
    goes on. ``restarts`` counts these; each is logged once (``opensourceris_restarted``).
    """

    name = "opensourceris"
    ARGUMENTS = Arguments({
        "port": SerialPort(doc="serial device or pyserial URL"),
        "baudrate": Num(integer=True, gt=0, doc="the board's is 115200"),
        "timeout_s": Num(gt=0, doc="longest wait for an answer"),
        "bit_map": AnyValue(doc="element -> board bit (docs/drivers.md, bit_map)"),
        "echo_check": Opt(Bool(), doc="compare the board's ?Pattern echo with every pattern sent"),
        "state_values": Opt(List(None, Num(integer=True, ge=0, le=1), min_len=1),
                            doc="board bit of each alphabet index"),
        "reset_on_connect": Bool(doc="send !Reset and wait for #READY! when connecting"),
        "verify": Opt(Bool(), doc="old name of echo_check"),
        **RECONNECT_ARGUMENTS,
    }, across=lambda a, given: {
        "echo_check": _echo_check(a["echo_check"], a["verify"]),
        "bit_map": build_bit_map(a["bit_map"], board_cells=BOARD_CELLS, layout=given.get("layout")),
        "state_values": _state_values(a["state_values"]),
    })

    def __init__(
        self,
        port: str,
        baudrate: int = 115200,
        timeout_s: float = 1.0,
        bit_map: Any = "identity",
        echo_check: bool | None = None,
        state_values: Sequence[int] | None = None,
        reset_on_connect: bool = False,
        reconnect_attempts: int = 3,
        reconnect_delay_s: float = 0.2,
        verify: bool | None = None,
        layout: Any = None,
    ) -> None:
        a = self.ARGUMENTS.check(locals())  # the parameters, by the one declaration config --check uses
        super().__init__(reconnect_attempts=a["reconnect_attempts"], reconnect_delay_s=a["reconnect_delay_s"])
        self.port, self.baudrate, self.timeout_s = a["port"], a["baudrate"], a["timeout_s"]
        self.echo_check, self.reset_on_connect = a["echo_check"], a["reset_on_connect"]
        self.bit_map: BitMap = a["bit_map"]
        self.state_values = a["state_values"]
        self.where = f"{self.name} on {self.port}"
        # public: a test may put a MemoryLink there before the first call
        self.link = SerialLine(self.port, self.baudrate, self.where)
        self._n_elements: int | None = self.bit_map.num_elements
        self.last_board: np.ndarray | None = None  # the board bits the board last reported or acknowledged
        self._applied: np.ndarray | None = None  # the board bits of the last apply (what it should show)
        self.restarts = 0  # unasked restarts seen (banner lines where an answer was expected)

    @property
    def verify(self) -> bool:
        """Old name of ``echo_check``."""
        return self.echo_check

    # --- link ------------------------------------------------------------------------------------

    async def _connect(self) -> None:
        await self.link.open()
        await self.link.discard_input()
        if self.reset_on_connect:
            await self.link.write(b"!Reset\n")
            await self._await_ready(self.timeout_s + 2.0)  # the board restarts before it talks
        self.last_board = await self._query_pattern(during="connect")

    async def _disconnect(self) -> None:
        await self.link.close()

    async def _readline(self, what: str, timeout_s: float | None = None) -> bytes:
        return (await self.link.readline(self.timeout_s if timeout_s is None else timeout_s, what=what)).strip()

    async def _await_ready(self, timeout_s: float, first: bytes | None = None, what: str = "!Reset") -> None:
        """Read banner lines up to ``#READY!`` (``first``: a banner line already read)."""
        line = first
        for _ in range(_BANNER_LINES):
            if line is None:
                line = await self._readline(what, timeout_s)
            if line == b"#READY!":
                return
            if not _BANNER_RE.fullmatch(line):
                raise self._garbage(what, line)
            line = None
        raise self._error(f"no #READY! after {_BANNER_LINES} lines of the start-up banner")

    def _garbage(self, command: str, line: bytes) -> Exception:
        return self._error(f"unexpected answer to {command}: {line[:80]!r}")

    async def _settle(self, what: str) -> None:
        """Wait until nothing more arrives: an answer to a command the board took just before it
        printed its banner may still be on its way, and a command sent before that answer would
        be destroyed (the firmware clears its FIFO on any character received before it answers)."""
        quiet_s = min(self.timeout_s, _QUIET_S)
        for _ in range(_BANNER_LINES + 4):
            try:
                await self.link.readline(quiet_s, what=what)
            except DeviceTimeout:
                return
        raise self._error(f"the board keeps talking after its start-up banner (while waiting for {what})")

    async def _exchange(self, command: bytes, what: str, *, during: str, reapply: bool = True) -> bytes:
        """Send ``command`` and return its answer (a line starting with '#'). Banner lines instead
        of an answer mean the board restarted: recover (see the class docstring) and repeat."""
        await self.link.write(command)
        line = await self._readline(what)
        if not _is_banner(line):
            return self._answer(what, line)
        await self._recover(line, what, during=during, reapply=reapply)
        await self.link.write(command)
        line = await self._readline(what)
        if _is_banner(line):
            raise self._error(f"the board restarted again while {during} recovered from a restart")
        return self._answer(what, line)

    def _answer(self, what: str, line: bytes) -> bytes:
        if not line.startswith(b"#"):
            raise self._garbage(what, line)
        return line

    async def _recover(self, first: bytes, what: str, *, during: str, reapply: bool) -> None:
        await self._await_ready(self.timeout_s, first, what)
        await self._settle(what)
        self.restarts += 1
        self.last_board = np.zeros(BOARD_CELLS, dtype=np.int64)  # a restarted board shows zeros
        reapplied = False
        if reapply and self._applied is not None and self._applied.any():
            await self.link.write(_pattern_command(self._applied))
            line = await self._readline("!0X..")
            if _is_banner(line):
                raise self._error(f"the board restarted again while {during} recovered from a restart")
            if line != b"#OK":
                raise self._garbage("!0X..", line)
            self.last_board = self._applied
            reapplied = True
        log.warning("opensourceris_restarted", device=self.where, during=during, restarts=self.restarts,
                    reapplied=reapplied)

    async def _query_pattern(self, *, during: str) -> np.ndarray:
        line = await self._exchange(b"?Pattern\n", "?Pattern", during=during)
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
        """Show ``states``; returns after the board's ``#OK`` (and its echo, with ``echo_check``)."""
        board = self._board_bits(states)
        command = _pattern_command(board)
        n = len(states)

        async def op() -> None:
            # No re-apply of the old pattern on a restart here: this one replaces it.
            line = await self._exchange(command, "!0X..", during="apply", reapply=False)
            if line != b"#OK":
                raise self._garbage("!0X..", line)
            before = self.last_board  # what it showed (zeros if it restarted meanwhile)
            self._applied = board
            self.last_board = board
            if self.echo_check:
                echo = await self._query_pattern(during="echo_check")
                if not np.array_equal(echo, board):
                    self.last_board = echo
                    wrong = int(np.count_nonzero(echo != board))
                    if before is not None and np.array_equal(echo, before):
                        # main.c copies the new hex string before it answers #OK: a board that
                        # acknowledges and still echoes the old one did not take the command
                        raise self._error(f"the board answered #OK but ?Pattern still reports its previous "
                                          f"pattern ({wrong} bits from the one sent): it did not apply it")
                    raise self._error(f"the board answered #OK but ?Pattern reports another pattern, {wrong} "
                                      "bits from the one sent (the command changed on its way, e.g. on the "
                                      "serial line)")
                self.last_board = echo

        await self._call(op)
        self._n_elements = n

    async def read_back(self) -> list[int]:
        """The element states of the pattern the board last accepted (asks it with ``?Pattern``;
        the firmware echoes its stored hex string, it does not read the hardware)."""
        async def op() -> np.ndarray:
            self.last_board = await self._query_pattern(during="read_back")
            return self.last_board

        board = await self._call(op)
        values = self.bit_map.from_board(board, self._n_elements)
        inverse = {int(v): i for i, v in enumerate(self.state_values)}
        return [inverse.get(int(v), int(v)) for v in values]

    async def reset(self) -> None:
        """Restart the board (``!Reset``) and wait for ``#READY!``; the pattern is all zeros after."""
        async def op() -> None:
            await self.link.write(b"!Reset\n")
            await self._await_ready(self.timeout_s + 2.0)
            self.last_board = np.zeros(BOARD_CELLS, dtype=np.int64)
            self._applied = None  # asked for: nothing to restore after a later restart

        await self._call(op)


def _pattern_command(board: np.ndarray) -> bytes:
    return f"!0X{pattern_hex(board)}\n".encode("ascii")


def _is_banner(line: bytes) -> bool:
    return line == b"#READY!" or _BANNER_RE.fullmatch(line) is not None


def _echo_check(echo_check: bool | None, verify: bool | None) -> bool:
    """echo_check and verify (its old name), both checked booleans or None: the one given."""
    if echo_check is not None and verify is not None and echo_check != verify:
        raise DriverArgumentError("verify", "is the old name of echo_check; give one of them")
    return bool(echo_check if echo_check is not None else verify)


def _state_values(values: list[int] | None) -> np.ndarray:
    """The board bit of each alphabet index (checked 0/1 values), index = bit by default."""
    return np.array([0, 1] if values is None else values, dtype=np.int64)
