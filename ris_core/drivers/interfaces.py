"""The three driver interfaces the daemons see (``RisDriver``, ``PowerSensor``, ``Positioner``),
the optional ``PathFollower`` extra of a positioner, and what ``states`` means to a RIS driver.

They are ``typing.Protocol``s: a driver does not inherit from anything, it has the coroutines.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

if TYPE_CHECKING:
    import numpy as np

__all__ = ["RisDriver", "PowerSensor", "Positioner", "PathFollower", "KINDS", "METHODS", "states_array"]


@runtime_checkable
class RisDriver(Protocol):
    """A reconfigurable intelligent surface.

    Optional extras a driver may have: ``name: str``, ``async open()`` (connect now instead of on
    the first call) and ``async read_back() -> list[int] | None`` (the states the board reports).
    """

    async def apply(self, states: Sequence[int]) -> None:
        """Show ``states`` (one alphabet index per element, in layout order); return once shown."""
        ...

    async def close(self) -> None:
        """Release the device. Idempotent."""
        ...


@runtime_checkable
class PowerSensor(Protocol):
    """Something that measures the received power at the UE."""

    async def read_dbm(self, n: int) -> list[float]:
        """``n`` consecutive readings in dBm."""
        ...

    async def close(self) -> None:
        """Release the device. Idempotent."""
        ...


@runtime_checkable
class Positioner(Protocol):
    """Something that puts the UE antenna at a position."""

    async def move_to(self, position_m: tuple[float, float, float]) -> None:
        """Move to ``position_m`` (testbed coordinates, metres); return on arrival."""
        ...

    async def close(self) -> None:
        """Release the device. Idempotent."""
        ...


@runtime_checkable
class PathFollower(Protocol):
    """Optional extra of a positioner: follow a path without stopping and say where it is when.

    ``start_path`` returns once moving (``DeviceError`` in one line for a path or speed the device
    cannot do, before anything moves); ``position_now`` gives (testbed position m, host time s)
    from a fresh report; ``position_at(t_s)`` the position at a host time, from the reports around
    it; ``path_done`` is true at the end and raises the ``DeviceError`` that stopped the path.
    """

    async def start_path(self, waypoints_m: Sequence[Sequence[float]], speed_m_s: float) -> Any: ...

    async def position_now(self) -> tuple[tuple[float, float, float], float]: ...

    async def position_at(self, t_s: float) -> tuple[float, float, float]: ...

    def path_done(self) -> bool: ...

    async def wait_path(self) -> Any: ...

    async def stop_path(self) -> None: ...


KINDS: dict[str, type] = {"ris": RisDriver, "power_sensor": PowerSensor, "positioner": Positioner}
METHODS: dict[str, tuple[str, ...]] = {
    "ris": ("apply", "close"),
    "power_sensor": ("read_dbm", "close"),
    "positioner": ("move_to", "close"),
}


def states_array(states: Any, alphabet_size: int) -> "np.ndarray":
    """``states`` as a 1-D int64 array of indices in [0, alphabet_size); ``ValueError`` with the
    reason otherwise (drivers turn it into a ``DeviceError``)."""
    import numpy as np

    try:
        s = np.asarray(states)
    except Exception as exc:  # ragged nesting and the like
        raise ValueError(f"states must be a sequence of integers ({exc})") from None
    if s.ndim != 1:
        raise ValueError(f"states must be a flat sequence of integers, got shape {s.shape}")
    if s.dtype == bool or not (np.issubdtype(s.dtype, np.integer) or np.issubdtype(s.dtype, np.floating)):
        if s.size:
            raise ValueError(f"states must be integers, got {s[:4].tolist()!r}")
        s = s.astype(np.int64)
    if np.issubdtype(s.dtype, np.floating):
        if not np.all(np.isfinite(s)) or np.any(s != np.round(s)) or np.any(np.abs(s) > 2.0**53):
            raise ValueError(f"states must be integers, got {s[:8].tolist()}")
    s = s.astype(np.int64)
    bad = (s < 0) | (s >= alphabet_size)
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"state {int(s[i])} of element index {i} is outside the alphabet 0..{alphabet_size - 1}")
    return s
