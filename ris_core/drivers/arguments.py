"""How a driver declares the arguments it takes from YAML, and the checks the built-in drivers share.

A driver class's ``ARGUMENTS`` (an :class:`Arguments`) maps each argument to a spec of
ris_core.config (the config schema's own classes). The constructor checks its parameters with it,
and ``check_driver`` checks a config's values with it, so ``config --check`` refuses exactly what
the constructor would, without building the driver.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

from ris_core.config import Num, _Spec
from ris_core.errors import ConfigError

__all__ = ["Arguments", "DriverArgumentError", "RECONNECT_ARGUMENTS", "check_value", "check_number", "check_bool",
           "check_str"]


class DriverArgumentError(ValueError):
    """A constructor argument is wrong; ``key`` names it so the config error can point at it."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(f"{key}: {message}")
        self.key = key
        self.message = message


def check_value(spec: _Spec, key: str, value: Any) -> Any:
    """``value`` checked by ``spec`` (a ris_core.config spec), or ``DriverArgumentError`` naming
    the key (``tiles[0]``, ``bit_map.rows``: the spec's own path inside the argument)."""
    try:
        return spec.check(value, key)
    except ConfigError as exc:
        # A spec's message is "<where>: <what is wrong>", where starts with key and holds no ": ".
        where, _, message = str(exc).partition(": ")
        raise DriverArgumentError(where, message) from None


class Arguments:
    """The keyword arguments a driver takes from YAML: name -> spec (``ris_core.config``'s Num,
    Str, Host, SerialPort, List, Opt ...), and ``across``, the checks that involve several of them
    or the layout. The constructor calls ``check`` with its own parameters; ``check_driver`` calls
    it with the config's values and the constructor's defaults: one rule for both.
    """

    def __init__(self, specs: Mapping[str, _Spec],
                 across: Callable[[dict[str, Any], Mapping[str, Any]], Mapping[str, Any] | None] | None = None) -> None:
        self.specs = dict(specs)
        self.across = across

    def check(self, values: Mapping[str, Any]) -> dict[str, Any]:
        """The declared arguments of ``values`` checked and converted; ``across(checked, values)``
        may add derived ones (a built ``BitMap``). ``values`` may hold context (``layout``) too."""
        out = {name: check_value(spec, name, values[name]) for name, spec in self.specs.items() if name in values}
        if self.across is not None:
            out.update(self.across(out, values) or {})
        return out


# The arguments every ReconnectingDriver takes (spread into a driver's ARGUMENTS).
RECONNECT_ARGUMENTS: dict = {
    "reconnect_attempts": Num(integer=True, ge=1, doc="connection attempts before an operation fails"),
    "reconnect_delay_s": Num(ge=0, doc="pause between two attempts"),
}


# --- checks by hand, for drivers without a declaration (the documented helpers of docs/drivers.md) --


def check_number(key: str, value: Any, *, gt: float | None = None, ge: float | None = None,
                 le: float | None = None, integer: bool = False) -> float | int:
    """``value`` as a finite number within bounds, or ``DriverArgumentError`` naming ``key``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise DriverArgumentError(key, f"must be {'an integer' if integer else 'a number'}, got {value!r}")
    if integer and not float(value).is_integer():
        raise DriverArgumentError(key, f"must be an integer, got {value!r}")
    if gt is not None and not value > gt:
        raise DriverArgumentError(key, f"must be > {gt}, got {value!r}")
    if ge is not None and not value >= ge:
        raise DriverArgumentError(key, f"must be >= {ge}, got {value!r}")
    if le is not None and not value <= le:
        raise DriverArgumentError(key, f"must be <= {le}, got {value!r}")
    return int(value) if integer else float(value)


def check_bool(key: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise DriverArgumentError(key, f"must be true or false, got {value!r}")
    return value


def check_str(key: str, value: Any) -> str:
    if not isinstance(value, str) or not value:
        raise DriverArgumentError(key, f"must be a non-empty string, got {value!r}")
    return value
