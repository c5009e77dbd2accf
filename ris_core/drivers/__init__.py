"""Swappable hardware: the three driver interfaces, the registry that builds drivers from YAML, and
the plumbing the built-in drivers share (bounded reconnects, an asyncio wrapper round pyserial).

The daemons only ever see the three protocols below; which class stands behind them is chosen by
the ``drivers`` section of the config::

    drivers:
      ris:          {type: opensourceris, port: /dev/ttyUSB0, bit_map: {rows: 16, cols: 16}}
      power_sensor: {type: scpi, host: 192.168.0.20, query: "FETC?"}
      positioner:   {type: grbl, port: /dev/ttyACM0, origin_m: [0.34, 0.0, 0.0]}

``type`` is a built-in name (see ``BUILTIN``), a dotted path ``package.module:Class`` or a name
that an installed package registers under one of the entry point groups in
``ENTRY_POINT_GROUPS``. Every other key is a keyword argument of the constructor. Constructors do
no I/O; the first call (or the optional ``open()``) connects. A driver class may declare its
arguments (``ARGUMENTS``, an :class:`Arguments`: name -> a spec of ris_core.config); its
constructor checks them with that declaration and ``check_driver`` (``config --check``, every
daemon at start) checks the same values without building the driver.

Rules every driver keeps: blocking I/O never runs on the event loop; every wait has a timeout; the
only exception a driver lets out of ``apply``/``read_dbm``/``move_to`` is ``DeviceError``, whose
message names the device and the port; ``close()`` may be called any number of times.
"""

from __future__ import annotations

import asyncio
import importlib
import importlib.metadata
import inspect
import threading
from collections.abc import Awaitable, Callable, Mapping, Sequence
from typing import Any, Protocol, TypeVar, runtime_checkable

from ris_core.drivers.arguments import (
    RECONNECT_ARGUMENTS,
    Arguments,
    DriverArgumentError,
    check_bool,
    check_number,
    check_str,
)
from ris_core.errors import ConfigError, DeviceError
from ris_core.log import get_logger

__all__ = [
    "RisDriver",
    "PowerSensor",
    "Positioner",
    "PathFollower",
    "KINDS",
    "BUILTIN",
    "ENTRY_POINT_GROUPS",
    "CONTEXT_NAMES",
    "create_driver",
    "check_driver",
    "resolve_driver",
    "Arguments",
    "SUPPLIED",
    "RECONNECT_ARGUMENTS",
    "read_back",
    "open_driver",
    "DriverArgumentError",
    "LinkLost",
    "DeviceTimeout",
    "ReconnectingDriver",
    "SerialLine",
    "check_number",
    "check_bool",
    "check_str",
    "states_array",
]

T = TypeVar("T")
log = get_logger("drivers")


# --- the interfaces --------------------------------------------------------------------------------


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
_METHODS: dict[str, tuple[str, ...]] = {
    "ris": ("apply", "close"),
    "power_sensor": ("read_dbm", "close"),
    "positioner": ("move_to", "close"),
}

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


# --- the registry --------------------------------------------------------------------------------


def _one_line(text: object) -> str:
    return " ".join(str(text).split())


def _entry_points(kind: str) -> dict[str, importlib.metadata.EntryPoint]:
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

    missing = [m for m in _METHODS[kind] if not inspect.iscoroutinefunction(getattr(driver, m, None))]
    if missing or not isinstance(driver, KINDS[kind]):
        raise fail("type", f"{label} does not implement {KINDS[kind].__name__} "
                           f"(needs async {', async '.join(missing or _METHODS[kind])})")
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


# --- plumbing for the built-in drivers -----------------------------------------------------------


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


class LinkLost(DeviceError):
    """The transport went away (EOF, EIO, refused, unplugged); the next call reconnects."""


class DeviceTimeout(DeviceError):
    """The device did not answer in time."""


class ReconnectingDriver:
    """Lazy connect, bounded reconnects, one operation at a time and an idempotent ``close()``.

    Subclasses set ``self.where`` (e.g. ``"opensourceris on /dev/ttyUSB0"``) and implement
    ``_connect()`` (raise ``DeviceError``) and ``_disconnect()`` (never raise). Operations run
    through ``_call``: a link that is gone when an operation starts (the device was unplugged or
    restarted since the last call) is replaced once, transparently; a silent or garbling device
    raises ``DeviceError`` at once and the next call reconnects from scratch.
    """

    where: str = "device"

    def __init__(self, *, reconnect_attempts: int = 3, reconnect_delay_s: float = 0.2) -> None:
        a = Arguments(RECONNECT_ARGUMENTS).check(locals())
        self.reconnect_attempts, self.reconnect_delay_s = a["reconnect_attempts"], a["reconnect_delay_s"]
        self._lock: asyncio.Lock | None = None
        self._connected = False
        self._closed = False
        self.connects = 0  # successful connections so far (for logs and tests)

    def _error(self, detail: str, cls: type[DeviceError] = DeviceError) -> DeviceError:
        exc = cls(_one_line(f"{self.where}: {detail}"))
        exc.detail = detail  # type: ignore[attr-defined]
        return exc

    async def _connect(self) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    async def _disconnect(self) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def _get_lock(self) -> asyncio.Lock:
        if self._lock is None:
            self._lock = asyncio.Lock()
        return self._lock

    async def _drop(self) -> None:
        self._connected = False
        try:
            await self._disconnect()
        except Exception:  # closing a dead link must not mask the error that killed it
            pass

    async def _connect_bounded(self) -> None:
        last: BaseException | None = None
        for attempt in range(self.reconnect_attempts):
            if attempt:
                await asyncio.sleep(self.reconnect_delay_s)
            try:
                await self._connect()
            except DeviceError as exc:
                last = exc
                await self._drop()
                continue
            except (OSError, EOFError, asyncio.IncompleteReadError) as exc:
                last = exc
                await self._drop()
                continue
            except BaseException:
                await self._drop()
                raise
            self._connected = True
            self.connects += 1
            if self.connects > 1 or attempt:
                log.info("device_connected", device=self.where, attempt=attempt + 1, connects=self.connects)
            return
        detail = getattr(last, "detail", None) or f"{type(last).__name__}: {last}"
        n = self.reconnect_attempts
        raise self._error(f"cannot connect ({n} attempt{'s' if n != 1 else ''}): {detail}")

    async def open(self) -> None:
        """Connect now (rather than on the first call); ``DeviceError`` if the device is not there."""
        await self._call(_noop)

    async def _call(self, op: Callable[[], Awaitable[T]]) -> T:
        if self._closed:
            raise self._error("driver is closed")
        async with self._get_lock():
            fresh = not self._connected
            if fresh:
                await self._connect_bounded()
            try:
                return await op()
            except LinkLost as exc:
                await self._drop()
                if fresh:
                    raise
                log.warning("device_link_lost", device=self.where, error=str(exc), action="reconnecting")
            except DeviceError:
                await self._drop()
                raise
            except BaseException as exc:  # cancelled, or a bug/OS error we did not map: resync next time
                await self._drop()
                if isinstance(exc, Exception):
                    raise self._error(f"{type(exc).__name__}: {exc}") from exc
                raise
            # The link we reused had gone stale between calls: one fresh try.
            await self._connect_bounded()
            try:
                return await op()
            except BaseException as exc:
                await self._drop()
                if isinstance(exc, Exception) and not isinstance(exc, DeviceError):
                    raise self._error(f"{type(exc).__name__}: {exc}") from exc
                raise

    async def close(self) -> None:
        """Release the device; safe to call more than once."""
        if self._closed:
            return
        self._closed = True
        if self._lock is not None and self._lock.locked():
            async with self._lock:
                await self._drop()
        else:
            await self._drop()


async def _noop() -> None:
    return None


def _serial_errors() -> tuple[type[BaseException], ...]:
    """What pyserial raises when a port goes away: its own exception, OSError, and (on POSIX)
    termios.error, which tcdrain/tcflush raise unwrapped on a hung-up tty."""
    import serial

    errors: list[type[BaseException]] = [serial.SerialException, OSError]
    try:
        import termios

        errors.append(termios.error)
    except ImportError:  # Windows
        pass
    return tuple(errors)


class SerialLine:
    """A pyserial port seen from asyncio: every blocking call runs in a worker thread.

    ``url`` is anything ``serial.serial_for_url`` opens: a device path (/dev/ttyUSB0, a pty, a
    /dev/serial/by-id link) or e.g. ``socket://host:port`` for a serial-over-TCP bridge. Errors come
    out as ``LinkLost`` (the port went away) or ``DeviceTimeout``, both naming ``where``.
    """

    def __init__(self, url: str, baudrate: int, where: str) -> None:
        self.url = url
        self.baudrate = baudrate
        self.where = where
        self._port = None
        self._io_lock = threading.Lock()  # an abandoned (cancelled) read must finish before the next

    @property
    def is_open(self) -> bool:
        return self._port is not None

    def _lost(self, exc: BaseException | str) -> LinkLost:
        detail = exc if isinstance(exc, str) else f"{type(exc).__name__}: {exc}"
        err = LinkLost(_one_line(f"{self.where}: {detail}"))
        err.detail = detail  # type: ignore[attr-defined]
        return err

    def _open_blocking(self):
        import serial  # pyserial; imported here so importing the registry stays cheap

        try:
            port = serial.serial_for_url(self.url, baudrate=self.baudrate, timeout=0.1, write_timeout=2.0)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise self._lost(f"cannot open: {exc}") from None
        try:
            port.reset_input_buffer()
        except Exception:
            pass  # a dead port shows up on the first read or write
        return port

    async def open(self) -> None:
        if self._port is None:
            self._port = await asyncio.to_thread(self._open_blocking)

    def _require(self):
        if self._port is None:
            raise self._lost("port is not open")
        return self._port

    def _write_blocking(self, port, data: bytes) -> None:
        with self._io_lock:
            try:
                port.write(data)
                port.flush()
            except _serial_errors() as exc:
                raise self._lost(exc) from None

    async def write(self, data: bytes) -> None:
        port = self._require()
        await asyncio.to_thread(self._write_blocking, port, data)

    def _readline_blocking(self, port, timeout_s: float, eol: bytes, what: str) -> bytes:
        with self._io_lock:
            try:
                port.timeout = timeout_s
                line = port.read_until(eol)
            except (*_serial_errors(), TypeError, AttributeError) as exc:
                # TypeError/AttributeError: pyserial reading a port closed under it
                raise self._lost(exc) from None
        to = f" to {what}" if what else ""
        if not line.endswith(eol):
            detail = (f"incomplete answer{to} within {timeout_s:g} s: {line[:80]!r}" if line
                      else f"no answer{to} within {timeout_s:g} s")
            err = DeviceTimeout(_one_line(f"{self.where}: {detail}"))
            err.detail = detail  # type: ignore[attr-defined]
            raise err
        return line[: -len(eol)]

    async def readline(self, timeout_s: float, eol: bytes = b"\n", what: str = "") -> bytes:
        """One line without its terminator (a trailing \\r is stripped too); ``what`` names the
        command being answered in the timeout message."""
        port = self._require()
        line = await asyncio.to_thread(self._readline_blocking, port, timeout_s, eol, what)
        return line.rstrip(b"\r")

    def _read_available_blocking(self, port, timeout_s: float) -> bytes:
        with self._io_lock:
            try:
                port.timeout = timeout_s
                data = port.read(1)  # wait up to timeout_s for the first byte
                if data:
                    waiting = port.in_waiting
                    if waiting:
                        data += port.read(waiting)
            except (*_serial_errors(), TypeError, AttributeError) as exc:
                raise self._lost(exc) from None
        return data

    async def read_available(self, timeout_s: float) -> bytes:
        """Whatever has arrived, waiting up to ``timeout_s`` for the first byte (``b""`` if none);
        for callers that assemble lines themselves and must not lose half a line to a timeout."""
        port = self._require()
        return await asyncio.to_thread(self._read_available_blocking, port, timeout_s)

    def _discard_blocking(self, port) -> None:
        with self._io_lock:
            try:
                port.reset_input_buffer()
            except _serial_errors() as exc:
                raise self._lost(exc) from None

    async def discard_input(self) -> None:
        port = self._require()
        await asyncio.to_thread(self._discard_blocking, port)

    def _close_blocking(self, port) -> None:
        try:
            port.cancel_read()  # wake a reader thread that a cancelled task left behind
        except Exception:
            pass
        try:
            port.close()
        except Exception:
            pass

    async def close(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            await asyncio.to_thread(self._close_blocking, port)
