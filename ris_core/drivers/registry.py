"""The registry: which class stands behind a ``drivers.<kind>`` section of the config.

``type`` is a built-in name (``BUILTIN``), a dotted path ``package.module:Class`` or a name an
installed package registers under one of the entry point groups in ``ENTRY_POINT_GROUPS``; every
other key is a keyword argument of the constructor. ``create_driver`` builds a driver,
``check_driver`` checks a section without building one (``config --check``). A driver class may
declare its arguments (``ARGUMENTS``, an :class:`~ris_core.drivers.arguments.Arguments`).
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable, Mapping
from typing import Any

from ris_core.drivers.arguments import Arguments, DriverArgumentError
from ris_core.drivers.interfaces import KINDS, METHODS
from ris_core.errors import ConfigError

__all__ = ["BUILTIN", "ENTRY_POINT_GROUPS", "CONTEXT_NAMES", "SUPPLIED", "resolve_driver", "create_driver",
           "check_driver", "read_back", "open_driver"]


# Built-in names. Targets are imported only when named, so a missing optional module (or one
# somebody else has not written yet) only matters to configs that use it.
BUILTIN: dict[str, dict[str, str]] = {
    "ris": {
        "emulator": "ris_core.drivers.emulator:EmulatorRis",
        "opensourceris": "ris_core.drivers.opensourceris:OpenSourceRis",
        "openris": "ris_core.drivers.openris:OpenRis",
        "static": "ris_core.drivers.static:StaticRis",
    },
    "power_sensor": {
        "emulator": "ris_core.drivers.emulator:EmulatorPowerSensor",
        "scpi": "ris_core.drivers.scpi:ScpiPowerSensor",
        "static": "ris_core.drivers.static:StaticPowerSensor",
    },
    "positioner": {
        "emulator": "ris_core.drivers.emulator:EmulatorPositioner",
        "grbl": "ris_core.drivers.grbl:GrblPositioner",
        "static": "ris_core.drivers.static:StaticPositioner",
    },
}

ENTRY_POINT_GROUPS: dict[str, str] = {
    "ris": "ris_testbed.ris_drivers",
    "power_sensor": "ris_testbed.power_sensors",
    "positioner": "ris_testbed.positioners",
}

# Constructor parameters with these names are filled from the caller's context, never from YAML.
CONTEXT_NAMES: frozenset[str] = frozenset({"layout", "config", "model"})
# What the daemons put in that context for each kind (the controller builds the RIS driver, the UE
# agent the other two): check_driver counts these as supplied, as the daemon's create_driver will.
_EMULATOR_LINK = frozenset({"config", "endpoint", "emulator_address", "network"})
SUPPLIED: dict[str, frozenset[str]] = {
    "ris": _EMULATOR_LINK | {"layout"},
    "power_sensor": _EMULATOR_LINK,
    "positioner": _EMULATOR_LINK,
}


def _one_line(text: object) -> str:
    return " ".join(str(text).split())


def _entry_points(kind: str) -> dict[str, Any]:
    """Third-party drivers by name (``importlib.metadata.EntryPoint``). importlib.metadata (with
    email, zipfile, lzma) is imported here, on the first look-up past the built-ins, not by every
    daemon at start."""
    import importlib.metadata

    try:
        eps = importlib.metadata.entry_points(group=ENTRY_POINT_GROUPS[kind])
    except Exception:  # a broken distribution must not take the built-ins down with it
        return {}
    return {ep.name: ep for ep in eps}


def _import_target(target: str) -> Any:
    module_name, _, attr = target.partition(":")
    module = importlib.import_module(module_name)
    obj = module
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


def resolve_driver(kind: str, type_name: str) -> tuple[Callable[..., Any], str]:
    """The constructor behind ``type_name`` for ``kind`` and a label for messages.

    Raises ``LookupError`` for an unknown name and ``ImportError``/``AttributeError`` when the
    target cannot be loaded. Built-in names win over entry points of the same name.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown driver kind {kind!r} (expected one of: {', '.join(KINDS)})")
    if type_name in BUILTIN[kind]:
        return _import_target(BUILTIN[kind][type_name]), type_name
    eps = _entry_points(kind)
    if type_name in eps:
        return eps[type_name].load(), type_name
    if ":" in type_name:
        module_name, _, attr = type_name.partition(":")
        if not module_name or not attr:
            raise LookupError(type_name)
        return _import_target(type_name), type_name
    raise LookupError(type_name)


def _unknown_type_message(kind: str, type_name: str) -> str:
    names = sorted(set(BUILTIN[kind]) | set(_entry_points(kind)))
    hint = ""
    for other, table in BUILTIN.items():
        if other != kind and type_name in table:
            hint = f"; {type_name} is a {other} driver"
            break
    return (f"unknown {kind} driver {type_name!r} (expected one of: {', '.join(names)}, "
            f"or a dotted path package.module:Class{hint})")


def _prepare(kind: str, spec: Mapping, *, source: str, context: Mapping, supplied: frozenset[str] = frozenset()):
    """Everything ``create_driver`` checks before it calls the constructor: (factory, label,
    keyword arguments, the constructor's defaults, fail). ``supplied``: context names that will be
    there at start although ``context`` does not hold them (``check_driver``)."""
    if kind not in KINDS:
        raise ValueError(f"unknown driver kind {kind!r} (expected one of: {', '.join(KINDS)})")
    where = f"drivers.{kind}"

    def fail(key: str | None, message: str) -> ConfigError:
        path = f"{where}.{key}" if key else where
        return ConfigError(_one_line(f"{source}: {path}: {message}"))

    if not isinstance(spec, Mapping):
        raise fail(None, f"must be a mapping with a type, got {spec!r}")
    type_name = spec.get("type")
    if not isinstance(type_name, str) or not type_name:
        raise fail("type", "missing (a built-in name or package.module:Class)")

    try:
        factory, label = resolve_driver(kind, type_name)
    except LookupError:
        raise fail("type", _unknown_type_message(kind, type_name)) from None
    except Exception as exc:  # ImportError, AttributeError, or anything a module raises on import
        raise fail("type", f"cannot load {type_name}: {type(exc).__name__}: {exc}") from None
    if not callable(factory):
        raise fail("type", f"{type_name} is not a class or function")

    try:
        signature = inspect.signature(factory)
    except (TypeError, ValueError):
        signature = None

    kwargs = {k: v for k, v in spec.items() if k != "type"}
    defaults: dict[str, Any] = {}
    for key in kwargs:
        if not isinstance(key, str):
            raise fail(None, f"keys must be strings, got {key!r}")
    if signature is not None:
        params = {
            name: p for name, p in signature.parameters.items()
            if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
        }
        reserved = CONTEXT_NAMES | set(context) | supplied
        takes_any = any(p.kind is p.VAR_KEYWORD for p in signature.parameters.values())
        settable = [n for n in params if n not in reserved]
        for key in kwargs:
            if key in reserved and key in params:
                raise fail(key, f"is supplied by the program, not the config ({label})")
            if key not in params and not takes_any:
                raise fail(key, f"unknown argument for {label} (expected one of: {', '.join(settable) or 'none'})")
        for name, p in params.items():
            if p.default is not p.empty:
                defaults[name] = p.default
            if name in kwargs:
                continue
            if name in context:
                kwargs[name] = context[name]
            elif p.default is p.empty and name not in supplied:
                if name in reserved:
                    raise fail("type", f"{label} needs {name!r}, which this program does not supply")
                raise fail(name, f"missing required argument for {label}")
        positional = [
            n for n, p in signature.parameters.items()
            if p.kind is p.POSITIONAL_ONLY and p.default is p.empty
        ]
        if positional:
            raise fail("type", f"{label} takes positional-only arguments ({', '.join(positional)}); "
                               "a driver must take keyword arguments")
    return factory, label, kwargs, defaults, fail


def create_driver(kind: str, spec: Mapping, *, source: str, context: Mapping | None = None) -> Any:
    """Build the ``kind`` driver ("ris", "power_sensor" or "positioner") that ``spec`` describes.

    ``spec`` is the ``drivers.<kind>`` mapping: ``type`` plus constructor keyword arguments.
    ``context`` holds objects the program can supply (``layout``, ``config``, ``model`` ...); an
    entry is passed only if the constructor has a parameter of that name. Every mistake raises a
    one-line ``ConfigError`` naming ``source`` and the key.
    """
    factory, label, kwargs, _, fail = _prepare(kind, spec, source=source, context=dict(context or {}))
    try:
        driver = factory(**kwargs)
    except DriverArgumentError as exc:
        raise fail(exc.key, f"{exc.message} ({label})") from None
    except ConfigError as exc:
        raise fail(None, f"{label}: {exc}") from None
    except (TypeError, ValueError) as exc:
        raise fail(None, f"{label}: {exc}") from None

    missing = [m for m in METHODS[kind] if not inspect.iscoroutinefunction(getattr(driver, m, None))]
    if missing or not isinstance(driver, KINDS[kind]):
        raise fail("type", f"{label} does not implement {KINDS[kind].__name__} "
                           f"(needs async {', async '.join(missing or METHODS[kind])})")
    return driver


def check_driver(kind: str, spec: Mapping, *, source: str, layout: Any = None) -> None:
    """What ``create_driver`` would refuse, found without building the driver (no port is opened,
    no host looked up): the type, the argument names and, for a driver that declares its
    ``ARGUMENTS``, every value, with the RIS ``layout`` for checks that need it (``bit_map``)."""
    context = {"layout": layout} if layout is not None and "layout" in SUPPLIED[kind] else {}
    factory, label, kwargs, defaults, fail = _prepare(kind, spec, source=source, context=context,
                                                      supplied=SUPPLIED[kind])
    declared = getattr(factory, "ARGUMENTS", None)
    if isinstance(declared, Arguments):  # without a declaration, the constructor checks at start
        try:
            declared.check({**defaults, **kwargs})
        except DriverArgumentError as exc:
            raise fail(exc.key, f"{exc.message} ({label})") from None
    check_install = getattr(factory, "check_install", None)  # a driver's optional packages (an extra)
    if callable(check_install):
        try:
            check_install(spec)
        except ConfigError as exc:
            raise ConfigError(f"{source}: drivers.{kind}: {exc}") from None


async def read_back(driver: Any) -> list[int] | None:
    """The states a RIS reports back, or ``None`` if the driver cannot read back."""
    fn = getattr(driver, "read_back", None)
    if fn is None:
        return None
    return await fn()


async def open_driver(driver: Any) -> None:
    """Connect now if the driver supports it (the optional ``open()`` extra); else do nothing."""
    fn = getattr(driver, "open", None)
    if fn is not None:
        await fn()
