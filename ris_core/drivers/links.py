"""The links the built-in drivers talk over, all with one small asyncio interface: ``open()``,
``write(bytes)``, ``readline(timeout_s, eol, what)`` (read until a terminator, with a timeout),
``read_available(timeout_s)``, ``discard_input()``, ``close()`` and ``is_open``.

* :class:`SerialLine`: a pyserial port (a device path, a pty, or any pyserial URL); the blocking
  calls run in a worker thread.
* :class:`TcpStream`: a TCP connection (asyncio streams).
* :class:`MemoryLink`: a link to an object in the same process: a sans-IO fake device
  (ris_testbed.fakes) or a script of expected exchanges (ris_testbed.fakes.memory). Nothing real
  waits on it, so on a virtual-clock event loop its timeouts cost no wall time.

Every failure is a ``DeviceError`` naming ``where``: ``LinkLost`` when the transport went away
(the next call reconnects), ``DeviceTimeout`` when the device did not answer in time. A driver
keeps its link in the public attribute ``link``; a test (or the fake lab) may replace it with a
``MemoryLink`` before the first call.
"""

from __future__ import annotations

import asyncio
import threading
from typing import Any, Protocol, runtime_checkable

from ris_core.errors import DeviceError

__all__ = ["Link", "LinkLost", "DeviceTimeout", "SerialLine", "TcpStream", "MemoryLink", "one_line"]


def one_line(text: object) -> str:
    return " ".join(str(text).split())


class LinkLost(DeviceError):
    """The transport went away (EOF, EIO, refused, unplugged); the next call reconnects."""


class DeviceTimeout(DeviceError):
    """The device did not answer in time."""




def _link_error(where: str, detail: str, cls: type[DeviceError]) -> DeviceError:
    err = cls(one_line(f"{where}: {detail}"))
    err.detail = detail  # type: ignore[attr-defined]
    return err


def _timeout(where: str, timeout_s: float, what: str, partial: bytes) -> DeviceError:
    to = f" to {what}" if what else ""
    detail = (f"incomplete answer{to} within {timeout_s:g} s: {partial[:80]!r}" if partial
              else f"no answer{to} within {timeout_s:g} s")
    return _link_error(where, detail, DeviceTimeout)


@runtime_checkable
class Link(Protocol):
    """What a driver needs of its transport (see the module docstring)."""

    where: str

    @property
    def is_open(self) -> bool: ...

    async def open(self) -> None: ...

    async def write(self, data: bytes) -> None: ...

    async def readline(self, timeout_s: float, eol: bytes = b"\n", what: str = "") -> bytes: ...

    async def read_available(self, timeout_s: float, max_bytes: int = 65536) -> bytes: ...

    async def discard_input(self) -> None: ...

    async def close(self) -> None: ...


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

    def _lost(self, exc: BaseException | str) -> DeviceError:
        detail = exc if isinstance(exc, str) else f"{type(exc).__name__}: {exc}"
        return _link_error(self.where, detail, LinkLost)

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
        if not line.endswith(eol):
            raise _timeout(self.where, timeout_s, what, line)
        return line[: -len(eol)]

    async def readline(self, timeout_s: float, eol: bytes = b"\n", what: str = "") -> bytes:
        """One line without its terminator (a trailing \\r is stripped too); ``what`` names the
        command being answered in the timeout message."""
        port = self._require()
        line = await asyncio.to_thread(self._readline_blocking, port, timeout_s, eol, what)
        return line.rstrip(b"\r")

    def _read_available_blocking(self, port, timeout_s: float, max_bytes: int) -> bytes:
        with self._io_lock:
            try:
                port.timeout = timeout_s
                data = port.read(1)  # wait up to timeout_s for the first byte
                if data and max_bytes > 1:
                    waiting = min(port.in_waiting, max_bytes - 1)
                    if waiting:
                        data += port.read(waiting)
            except (*_serial_errors(), TypeError, AttributeError) as exc:
                raise self._lost(exc) from None
        return data

    async def read_available(self, timeout_s: float, max_bytes: int = 65536) -> bytes:
        """Whatever has arrived (at most ``max_bytes``), waiting up to ``timeout_s`` for the first
        byte (``b""`` if none); for callers that assemble lines themselves and must not lose half
        a line to a timeout."""
        port = self._require()
        return await asyncio.to_thread(self._read_available_blocking, port, timeout_s, max_bytes)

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


class TcpStream:
    """A TCP connection to ``host:port`` (asyncio streams). ``timeout_s`` bounds the connection
    and each send (a peer that stopped reading); reads carry their own timeout. End of stream is
    ``LinkLost``."""

    LIMIT_BYTES = 64 * 1024  # the longest line readline accepts

    def __init__(self, host: str, port: int, where: str, timeout_s: float) -> None:
        self.host, self.port, self.where, self.timeout_s = host, port, where, timeout_s
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None

    @property
    def is_open(self) -> bool:
        return self._writer is not None

    async def open(self) -> None:
        if self._writer is not None:
            return
        try:
            async with asyncio.timeout(self.timeout_s):
                self._reader, self._writer = await asyncio.open_connection(self.host, self.port,
                                                                           limit=self.LIMIT_BYTES)
        except TimeoutError:
            raise _link_error(self.where, f"no connection within {self.timeout_s:g} s", LinkLost) from None
        except OSError as exc:
            raise _link_error(self.where, f"cannot connect: {exc.strerror or exc}", LinkLost) from None

    def _require(self) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
        if self._writer is None:
            raise _link_error(self.where, "not connected", LinkLost)
        return self._reader, self._writer

    async def write(self, data: bytes) -> None:
        _, writer = self._require()
        try:
            writer.write(data)
            async with asyncio.timeout(self.timeout_s):
                await writer.drain()
        except TimeoutError:
            raise _link_error(self.where, f"cannot send {data[:40]!r} within {self.timeout_s:g} s",
                              DeviceTimeout) from None
        except OSError as exc:
            raise _link_error(self.where, f"link lost: {exc}", LinkLost) from None

    async def readline(self, timeout_s: float, eol: bytes = b"\n", what: str = "") -> bytes:
        reader, _ = self._require()
        to = f" to {what}" if what else ""
        try:
            async with asyncio.timeout(timeout_s):
                raw = await reader.readuntil(eol)
        except TimeoutError:
            raise _timeout(self.where, timeout_s, what, b"") from None
        except asyncio.IncompleteReadError as exc:
            got = f" (got {exc.partial[:80]!r})" if exc.partial else ""
            raise _link_error(self.where, f"connection closed while waiting for the answer{to}{got}",
                              LinkLost) from None
        except asyncio.LimitOverrunError:
            raise _link_error(self.where, f"answer{to} is longer than {self.LIMIT_BYTES // 1024} KiB "
                              "without a terminator", DeviceError) from None
        except OSError as exc:
            raise _link_error(self.where, f"link lost: {exc}", LinkLost) from None
        return raw[: -len(eol)].rstrip(b"\r")

    async def read_available(self, timeout_s: float, max_bytes: int = 65536) -> bytes:
        reader, _ = self._require()
        try:
            async with asyncio.timeout(timeout_s):
                data = await reader.read(max_bytes)
        except TimeoutError:
            return b""
        except OSError as exc:
            raise _link_error(self.where, f"link lost: {exc}", LinkLost) from None
        if not data:
            raise _link_error(self.where, "connection closed", LinkLost)
        return data

    async def discard_input(self) -> None:
        while await self.read_available(0.0):
            pass

    async def close(self) -> None:
        writer, self._writer, self._reader = self._writer, None, None
        if writer is not None:
            writer.close()
            try:
                async with asyncio.timeout(0.5):
                    await writer.wait_closed()
            except Exception:
                pass


class MemoryLink:
    """A link to a peer in the same process (a fake device, a script of exchanges).

    The peer has ``open_memory(link) -> end``; the end has ``feed(data)`` (the bytes the driver
    wrote) and ``close()``; the peer answers with ``link.deliver(data)`` and hangs up with
    ``link.hang_up()``, at any time. ``open_memory`` may raise ``OSError`` (nobody there). Reads
    wait on the event loop's clock, so a virtual-clock loop makes a timeout instant.
    """

    def __init__(self, peer: Any, where: str = "memory") -> None:
        self.peer, self.where = peer, where
        self._end: Any = None
        self._buffer = bytearray()
        self._eof = False
        self._arrived: asyncio.Event | None = None

    @property
    def is_open(self) -> bool:
        return self._end is not None

    def _event(self) -> asyncio.Event:
        if self._arrived is None:
            self._arrived = asyncio.Event()
        return self._arrived

    async def open(self) -> None:
        if self._end is not None:
            return
        self._buffer.clear()
        self._eof = False
        try:
            self._end = self.peer.open_memory(self)
        except OSError as exc:
            raise _link_error(self.where, f"cannot connect: {exc.strerror or exc}", LinkLost) from None

    # --- the peer's side ---------------------------------------------------------------------------

    def deliver(self, data: bytes) -> None:
        """Bytes from the peer to the driver (dropped once the link is closed, as on a wire)."""
        if self._end is None or self._eof or not data:
            return
        self._buffer += data
        self._event().set()

    def hang_up(self) -> None:
        """The peer went away: reads see the end of the stream, writes fail, ``open()`` reconnects."""
        if self._end is None:
            return
        self._eof = True
        self._event().set()

    # --- the driver's side ---------------------------------------------------------------------------

    def _require(self) -> Any:
        if self._end is None:
            raise _link_error(self.where, "not connected", LinkLost)
        return self._end

    async def write(self, data: bytes) -> None:
        end = self._require()
        if self._eof:
            raise _link_error(self.where, "link lost: the other end hung up", LinkLost)
        end.feed(bytes(data))
        await asyncio.sleep(0)  # a write yields, as a real one does

    async def _wait(self, ready, timeout_s: float) -> bool:
        try:
            async with asyncio.timeout(timeout_s):
                while not ready():
                    event = self._event()
                    event.clear()
                    await event.wait()
        except TimeoutError:
            return False
        return True

    async def readline(self, timeout_s: float, eol: bytes = b"\n", what: str = "") -> bytes:
        self._require()
        arrived = await self._wait(lambda: eol in self._buffer or self._eof, timeout_s)
        i = self._buffer.find(eol)
        if i >= 0:
            line = bytes(self._buffer[:i])
            del self._buffer[: i + len(eol)]
            return line.rstrip(b"\r")
        partial = bytes(self._buffer)
        self._buffer.clear()  # consumed, as a serial read that timed out
        if arrived:  # end of stream
            to = f" to {what}" if what else ""
            got = f" (got {partial[:80]!r})" if partial else ""
            raise _link_error(self.where, f"connection closed while waiting for the answer{to}{got}", LinkLost)
        raise _timeout(self.where, timeout_s, what, partial)

    async def read_available(self, timeout_s: float, max_bytes: int = 65536) -> bytes:
        self._require()
        await self._wait(lambda: self._buffer or self._eof, timeout_s)
        if not self._buffer and self._eof:
            raise _link_error(self.where, "connection closed", LinkLost)
        data = bytes(self._buffer[:max_bytes])
        del self._buffer[:max_bytes]
        return data

    async def discard_input(self) -> None:
        self._require()
        self._buffer.clear()

    async def close(self) -> None:
        end, self._end = self._end, None
        self._buffer.clear()
        if end is not None:
            try:
                end.close()
            except Exception:  # closing must not raise, as on any link
                pass
