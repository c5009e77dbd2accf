"""Drivers without hardware.

``StaticPositioner`` is for a UE that does not move, or that a person moves: ``move_to`` returns
at once (with ``prompt: true`` it first asks on the terminal and waits for Enter).
``StaticRis`` accepts and remembers every configuration (a dry run of the controller, or a board
set by hand). ``StaticPowerSensor`` returns a fixed value (smoke tests of the wiring).
"""

from __future__ import annotations

import asyncio
import sys
from collections.abc import Sequence

from ris_core.config import Bool, Num
from ris_core.drivers import Arguments
from ris_core.errors import DeviceError

__all__ = ["StaticRis", "StaticPowerSensor", "StaticPositioner"]


class StaticRis:
    """Remembers the last configuration in ``states``; there is no board."""

    name = "static"
    ARGUMENTS = Arguments({})

    def __init__(self) -> None:
        self.states: list[int] | None = None
        self.applied = 0

    async def apply(self, states: Sequence[int]) -> None:
        try:
            self.states = [int(s) for s in states]
        except (TypeError, ValueError, OverflowError) as exc:
            raise DeviceError(f"static RIS: states must be integers ({exc})") from None
        self.applied += 1

    async def read_back(self) -> list[int] | None:
        return None if self.states is None else list(self.states)

    async def close(self) -> None:
        return None


class StaticPowerSensor:
    """Always reads ``power_dbm``."""

    name = "static"
    ARGUMENTS = Arguments({"power_dbm": Num(doc="the reading")})

    def __init__(self, power_dbm: float = -60.0) -> None:
        self.power_dbm = self.ARGUMENTS.check(locals())["power_dbm"]

    async def read_dbm(self, n: int) -> list[float]:
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= 100_000:
            raise DeviceError(f"static power sensor: read_dbm needs 1 <= n <= 100000, got {n!r}")
        return [self.power_dbm] * n

    async def close(self) -> None:
        return None


class StaticPositioner:
    """No table. ``prompt``: print the target on stderr and wait for Enter on stdin."""

    name = "static"
    ARGUMENTS = Arguments({"prompt": Bool(doc="ask on the terminal before every move")})

    def __init__(self, prompt: bool = False) -> None:
        self.prompt = self.ARGUMENTS.check(locals())["prompt"]
        self.position_m: tuple[float, float, float] | None = None

    async def move_to(self, position_m: tuple[float, float, float]) -> None:
        try:
            target = tuple(float(v) for v in position_m)
        except (TypeError, ValueError, OverflowError) as exc:
            raise DeviceError(f"static positioner: position must be three numbers ({exc})") from None
        if len(target) != 3:
            raise DeviceError(f"static positioner: position must be three numbers, got {len(target)}")
        if self.prompt:
            text = f"move the UE to x={target[0]:.3f} y={target[1]:.3f} z={target[2]:.3f} m, then press Enter: "
            try:
                await asyncio.to_thread(_ask, text)
            except (EOFError, OSError) as exc:
                raise DeviceError(f"static positioner: cannot prompt on the terminal ({exc or 'end of input'})") from None
        self.position_m = target

    async def close(self) -> None:
        return None


def _ask(text: str) -> None:
    print(text, end="", file=sys.stderr, flush=True)
    if sys.stdin is None or sys.stdin.closed:
        raise EOFError
    line = sys.stdin.readline()
    if line == "":
        raise EOFError
