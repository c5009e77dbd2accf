"""``ReconnectingDriver``: the connection discipline the built-in drivers share (lazy connect,
bounded reconnects, one operation at a time, an idempotent ``close()``, every failure one
``DeviceError``). The transport is a link of ris_core.drivers.links."""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from typing import TypeVar

from ris_core.drivers.arguments import RECONNECT_ARGUMENTS, Arguments
from ris_core.drivers.links import LinkLost, one_line
from ris_core.errors import DeviceError
from ris_core.log import get_logger

__all__ = ["ReconnectingDriver"]

T = TypeVar("T")
log = get_logger("drivers")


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
        exc = cls(one_line(f"{self.where}: {detail}"))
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
