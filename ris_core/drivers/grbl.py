"""xy positioning table on a GRBL controller (github.com/gnea/grbl, "Grbl Interface Basics"),
USB serial, 115200 baud.

Commands used: the real-time status query ``?`` (no newline; answer ``<Idle|MPos:x,y,z|...>``
in Grbl 1.1, ``<Idle,MPos:x,y,z,WPos:x,y,z>`` in 0.9), ``$X`` (unlock after an alarm, only with
``unlock: true``), ``G21`` (millimetres) and ``G90`` (absolute) once per connection, then
``G0 X.. Y..`` per move (``G1 X.. Y.. F..`` when ``feed_mm_min`` is set). Every line is answered
``ok`` or ``error:N``; ``ok`` only means "planned", so ``move_to`` then polls ``?`` until the state
is ``Idle`` at the target. ``ALARM:N`` messages and an ``Alarm`` state are errors. Opening the port
resets most Arduino boards, hence ``boot_s`` of grace before the first status report.
"""

from __future__ import annotations

import asyncio
import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ris_core.drivers import (
    DeviceTimeout,
    DriverArgumentError,
    ReconnectingDriver,
    SerialLine,
    check_bool,
    check_number,
    check_str,
)

__all__ = ["GrblPositioner", "GrblStatus", "parse_status"]

_STATE = re.compile(r"<([A-Za-z]+)(?::\d+)?[|,]")
_NUM = r"([-+]?\d*\.?\d+)"
_TRIPLE = {k: re.compile(rf"{k}:{_NUM},{_NUM},{_NUM}") for k in ("MPos", "WPos", "WCO")}
_PUSH = re.compile(r"\[.*\]")  # [MSG:...], [GC:...], [HLP:...] ...


@dataclass(frozen=True)
class GrblStatus:
    state: str  # Idle, Run, Hold, Jog, Alarm, Door, Check, Home, Sleep
    mpos_mm: tuple[float, float, float] | None
    wpos_mm: tuple[float, float, float] | None
    wco_mm: tuple[float, float, float] | None


def parse_status(line: str) -> GrblStatus:
    """A ``<...>`` status report (Grbl 0.9 or 1.1); ``ValueError`` if it is not one."""
    if not (line.startswith("<") and line.endswith(">")):
        raise ValueError("not a status report")
    m = _STATE.match(line if ("|" in line or "," in line) else line[:-1] + "|>")
    if m is None:
        raise ValueError("no machine state in the status report")

    def triple(key: str):
        t = _TRIPLE[key].search(line)
        return None if t is None else tuple(float(v) for v in t.groups())

    status = GrblStatus(m.group(1), triple("MPos"), triple("WPos"), triple("WCO"))
    if status.mpos_mm is None and status.wpos_mm is None:
        raise ValueError("no position in the status report")
    return status


class GrblPositioner(ReconnectingDriver):
    """Positioner for a GRBL-driven table.

    ``port``/``baudrate``; ``origin_m``: testbed coordinates of the table's work zero (so table mm
    = (position_m - origin_m) * 1000); ``axes``: ``XY`` (z must equal ``origin_m[2]``) or ``XYZ``;
    ``feed_mm_min``: feed rate (``G1``; default ``G0`` rapid moves); ``travel_mm``: refuse targets
    outside [0, travel] per axis; ``tolerance_mm``: arrival tolerance; ``timeout_s``: per answer;
    ``move_timeout_s``: per move; ``poll_interval_s``; ``boot_s``: grace after opening the port;
    ``unlock``: send ``$X`` when the controller starts in Alarm; ``reconnect_attempts``/
    ``reconnect_delay_s``.
    """

    name = "grbl"

    def __init__(
        self,
        port: str,
        baudrate: int = 115200,
        timeout_s: float = 2.0,
        origin_m: Sequence[float] = (0.0, 0.0, 0.0),
        feed_mm_min: float | None = None,
        axes: str = "XY",
        travel_mm: Sequence[float] | None = None,
        tolerance_mm: float = 0.02,
        move_timeout_s: float = 120.0,
        poll_interval_s: float = 0.1,
        boot_s: float = 2.0,
        unlock: bool = False,
        reconnect_attempts: int = 3,
        reconnect_delay_s: float = 0.2,
    ) -> None:
        super().__init__(reconnect_attempts=reconnect_attempts, reconnect_delay_s=reconnect_delay_s)
        self.port = check_str("port", port)
        self.baudrate = int(check_number("baudrate", baudrate, gt=0, integer=True))
        self.timeout_s = float(check_number("timeout_s", timeout_s, gt=0))
        if not isinstance(origin_m, (list, tuple)) or len(origin_m) != 3:
            raise DriverArgumentError("origin_m", f"must be [x, y, z] in metres, got {origin_m!r}")
        self.origin_m = np.array([check_number(f"origin_m[{i}]", v) for i, v in enumerate(origin_m)])
        self.feed_mm_min = None if feed_mm_min is None else float(check_number("feed_mm_min", feed_mm_min, gt=0))
        if axes not in ("XY", "XYZ"):
            raise DriverArgumentError("axes", f"must be XY or XYZ, got {axes!r}")
        self.axes = axes
        if travel_mm is not None:
            if not isinstance(travel_mm, (list, tuple)) or len(travel_mm) != len(axes):
                raise DriverArgumentError("travel_mm", f"must list {len(axes)} lengths in mm, got {travel_mm!r}")
            travel_mm = [check_number(f"travel_mm[{i}]", v, gt=0) for i, v in enumerate(travel_mm)]
        self.travel_mm = travel_mm
        self.tolerance_mm = float(check_number("tolerance_mm", tolerance_mm, gt=0))
        self.move_timeout_s = float(check_number("move_timeout_s", move_timeout_s, gt=0))
        self.poll_interval_s = float(check_number("poll_interval_s", poll_interval_s, gt=0))
        self.boot_s = float(check_number("boot_s", boot_s, ge=0))
        self.unlock = check_bool("unlock", unlock)
        self.where = f"{self.name} on {self.port}"
        self._line = SerialLine(self.port, self.baudrate, self.where)
        self._wco = (0.0, 0.0, 0.0)
        self.last_status: GrblStatus | None = None

    # --- link ------------------------------------------------------------------------------------

    async def _connect(self) -> None:
        await self._line.open()
        await self._line.discard_input()
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.boot_s + self.timeout_s
        status = None
        while status is None:
            remaining = deadline - loop.time()
            if remaining <= 0:
                raise self._error(f"no status report within {self.boot_s + self.timeout_s:g} s", DeviceTimeout)
            await self._line.write(b"?")
            try:
                status = await self._next_status(min(0.25, remaining))
            except DeviceTimeout:
                continue
        if status.state == "Alarm":
            if not self.unlock:
                raise self._error("controller is in Alarm (home it with $H, or set unlock: true)")
            await self._command("$X")
        await self._command("G21")
        await self._command("G90")

    async def _disconnect(self) -> None:
        await self._line.close()

    def _check_line(self, line: str, context: str) -> None:
        """Raise for lines that are errors whatever we wait for; ignore push messages."""
        if line.startswith("ALARM:"):
            raise self._error(f"{line} while {context}")
        if line.startswith("Grbl"):
            raise self._error(f"controller restarted ({line!r}) while {context}")

    async def _read_text(self, timeout_s: float, what: str = "") -> str:
        raw = await self._line.readline(timeout_s, what=what)
        try:
            return raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise self._error(f"answer is not text: {raw[:80]!r}") from None

    async def _next_status(self, timeout_s: float) -> GrblStatus:
        """The next status report, skipping ``ok`` and push messages."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while True:
            remaining = deadline - loop.time()
            if remaining <= 0:
                raise self._error(f"no status report within {timeout_s:g} s", DeviceTimeout)
            try:
                line = await self._read_text(remaining, "'?'")
            except DeviceTimeout as exc:
                if not getattr(exc, "detail", "").startswith("no answer"):
                    raise
                raise self._error(f"no status report within {timeout_s:g} s", DeviceTimeout) from None
            if line.startswith("<"):
                try:
                    status = parse_status(line)
                except ValueError as exc:
                    raise self._error(f"bad status report ({exc}): {line[:80]!r}") from None
                if status.wco_mm is not None:
                    self._wco = status.wco_mm
                self.last_status = status
                return status
            if line.startswith("ALARM:"):
                raise self._error(f"{line} while waiting for a status report")
            if line in ("", "ok") or _PUSH.fullmatch(line) or line.startswith("Grbl"):
                continue  # banner after the boot reset, a late ok, [MSG:...]
            raise self._error(f"unexpected answer to '?': {line[:80]!r}")

    async def _command(self, text: str) -> None:
        """Send one line; return on ``ok``, raise on ``error:N``."""
        await self._line.write(text.encode("ascii") + b"\n")
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.timeout_s
        while True:
            remaining = deadline - loop.time()
            if remaining <= 0:
                raise self._error(f"no answer to {text!r} within {self.timeout_s:g} s", DeviceTimeout)
            try:
                line = await self._read_text(remaining, repr(text))
            except DeviceTimeout as exc:
                if not getattr(exc, "detail", "").startswith("no answer"):
                    raise
                # the read waited for what was left of the timeout: name the whole timeout
                raise self._error(f"no answer to {text!r} within {self.timeout_s:g} s", DeviceTimeout) from None
            if line == "ok":
                return
            if line.startswith("error:"):
                raise self._error(f"{text!r} refused: {line}")
            if line.startswith("<") or line == "" or _PUSH.fullmatch(line):
                continue
            self._check_line(line, f"waiting for the answer to {text!r}")
            raise self._error(f"unexpected answer to {text!r}: {line[:80]!r}")

    def _work_mm(self, status: GrblStatus) -> np.ndarray:
        if status.wpos_mm is not None:
            return np.array(status.wpos_mm)
        return np.array(status.mpos_mm) - np.array(self._wco)

    # --- Positioner ------------------------------------------------------------------------------

    def target_mm(self, position_m: Sequence[float]) -> np.ndarray:
        """Table coordinates (mm, one per axis in ``axes``) of a testbed position."""
        try:
            p = np.asarray(position_m, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            p = np.full(1, np.nan)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise self._error(f"position must be three finite numbers in metres, got {position_m!r}")
        with np.errstate(over="ignore", invalid="ignore"):
            mm = (p - self.origin_m) * 1000.0
        if not np.all(np.isfinite(mm)):
            raise self._error(f"position out of range: {position_m!r}")
        if self.axes == "XY":
            if abs(mm[2]) > self.tolerance_mm:
                raise self._error(f"cannot move in z: the table's z is {self.origin_m[2]:g} m, asked {p[2]:g} m")
            mm = mm[:2]
        if self.travel_mm is not None:
            for axis, v, travel in zip(self.axes, mm, self.travel_mm):
                if not -self.tolerance_mm <= v <= travel + self.tolerance_mm:
                    raise self._error(f"{axis} = {v:.3f} mm is outside the travel 0..{travel:g} mm")
        return mm

    async def move_to(self, position_m: tuple[float, float, float]) -> None:
        """Move to ``position_m`` and return once the controller is Idle there."""
        target = self.target_mm(position_m)
        words = " ".join(f"{a}{v:.3f}" for a, v in zip(self.axes, target))
        gcode = f"G0 {words}" if self.feed_mm_min is None else f"G1 {words} F{self.feed_mm_min:g}"

        async def op() -> None:
            await self._command(gcode)
            loop = asyncio.get_running_loop()
            deadline = loop.time() + self.move_timeout_s
            while True:
                await self._line.write(b"?")
                status = await self._next_status(self.timeout_s)
                if status.state in ("Alarm", "Door"):
                    raise self._error(f"controller entered {status.state} during the move to {words}")
                here = self._work_mm(status)[: len(self.axes)]
                if status.state == "Idle" and np.all(np.abs(here - target) <= self.tolerance_mm):
                    return
                if loop.time() >= deadline:
                    raise self._error(f"did not reach {words} within {self.move_timeout_s:g} s "
                                      f"(state {status.state}, at {', '.join(f'{v:.3f}' for v in here)} mm)",
                                      DeviceTimeout)
                await asyncio.sleep(self.poll_interval_s)

        await self._call(op)

    async def position_m(self) -> tuple[float, float, float]:
        """Where the table is now, in testbed coordinates (asks ``?``)."""
        async def op() -> GrblStatus:
            await self._line.write(b"?")
            return await self._next_status(self.timeout_s)

        status = await self._call(op)
        mm = self._work_mm(status)
        out = self.origin_m.copy()
        out[: len(self.axes)] += mm[: len(self.axes)] / 1000.0
        return tuple(float(v) for v in out)

