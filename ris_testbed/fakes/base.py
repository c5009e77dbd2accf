"""The fakes' shells: a device's protocol session on a pseudo-terminal, a TCP port or in memory
(see the package docstring: modes, ``drop()``, ``rx``)."""


from __future__ import annotations

import asyncio
import contextlib
import os
import shutil
import tempfile
import tty
from pathlib import Path
from typing import Any

from ris_core.drivers.links import MemoryLink


MODES = ("normal", "silent", "garbage", "drop")

GARBAGE_LINE = b"\xfe\xff~?!garbage 12 .5 #0K\x00\n"


class Session:
    """Protocol state of one link; ``feed`` takes received bytes and returns the bytes to send."""

    def feed(self, data: bytes, now: float) -> bytes:  # pragma: no cover - interface
        raise NotImplementedError


class FakeDevice:
    """Misbehaviour switch, wire log and lifecycle shared by every fake."""

    kind = "device"

    def __init__(self) -> None:
        self._mode = "normal"
        self.rx = bytearray()
        self.connections = 0
        self.drops = 0
        self._started = False
        self._stopped = False  # stop() was called: a link in memory finds nobody there

    @property
    def mode(self) -> str:
        return self._mode

    @mode.setter
    def mode(self, value: str) -> None:
        if value not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {value!r}")
        self._mode = value

    def new_session(self) -> Session:  # pragma: no cover - interface
        raise NotImplementedError

    # --- in memory ---------------------------------------------------------------------------------

    def memory_link(self, where: str = "") -> MemoryLink:
        """A link to this fake in memory, for a driver's ``link``."""
        return MemoryLink(self, where or f"fake {self.kind}")

    def open_memory(self, link: MemoryLink) -> "MemoryEnd":
        """``MemoryLink.open``: a new session, as a new connection (``OSError``: nobody there)."""
        if self._stopped:
            raise ConnectionRefusedError(111, "Connection refused")
        self._loop = asyncio.get_running_loop()
        self._started = True
        return self._memory_open(link)

    def _memory_open(self, link: MemoryLink) -> "MemoryEnd":  # pragma: no cover - interface
        raise NotImplementedError

    def _memory_closed(self, end: "MemoryEnd") -> None:
        """The driver closed ``end``'s link."""

    def _drop_end(self, end: "MemoryEnd") -> None:
        """``mode = "drop"`` on a link in memory: that link goes."""
        end.link.hang_up()

    def garbage(self, answer: bytes) -> bytes:
        """What the fake sends instead of ``answer`` in garbage mode."""
        return GARBAGE_LINE

    def _process(self, session: Session, data: bytes, now: float) -> tuple[bytes, bool]:
        """(bytes to send, drop the link?) for ``data`` received, honouring ``mode``."""
        self.rx += data
        if self._mode == "silent":
            return b"", False
        out = session.feed(data, now)
        if not out:
            return b"", False
        if self._mode == "drop":
            self._mode = "normal"
            return b"", True
        if self._mode == "garbage":
            return self.garbage(out), False
        return out, False

    async def start(self) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    async def stop(self) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def drop(self) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def describe(self) -> str:  # pragma: no cover - interface
        raise NotImplementedError

    async def __aenter__(self):
        await self.start()
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.stop()


class MemoryEnd:
    """The fake's end of one ``MemoryLink``: the bytes the driver writes go through the fake's
    ``_process`` (so ``mode``, ``rx`` and ``drop`` work as on a pty or a socket)."""

    def __init__(self, device: FakeDevice, session: Session, link: MemoryLink) -> None:
        self.device, self.session, self.link = device, session, link

    def feed(self, data: bytes) -> None:
        out, drop = self.device._process(self.session, data, asyncio.get_running_loop().time())
        if drop:
            self.device._drop_end(self)
            return
        self.link.deliver(out)
        if getattr(self.session, "closing", False):
            self.link.hang_up()

    def close(self) -> None:
        self.device._memory_closed(self)


class PtyFake(FakeDevice):
    """A serial device on a pseudo-terminal; ``path`` is a stable symlink to the slave side.

    The fake holds the slave open itself, so a driver may open and close it any number of times
    without the master seeing a hang-up; ``drop()`` closes the pty and makes a new one (the old
    slave reads EOF/EIO, as a USB adapter that was unplugged).
    """

    def __init__(self, link_path: str | os.PathLike | None = None) -> None:
        super().__init__()
        self._link_arg = Path(link_path) if link_path is not None else None
        self._tmpdir: str | None = None
        self.path: str = ""
        self.slave_name: str = ""
        self._master: int | None = None
        self._slave: int | None = None
        self._session: Session | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._memory: MemoryEnd | None = None  # the one link in memory, when there is one

    def _memory_open(self, link: MemoryLink) -> MemoryEnd:
        # As on the pty: the device's side of the line lives from start (or drop) to the next
        # drop, and a driver that closes and reopens the port finds the same session.
        fresh = self._session is None
        if fresh:
            self._session = self.new_session()
            self.connections += 1
        if self._memory is not None:  # one port, one user: a new opening replaces the old one
            self._memory.link.hang_up()
        self._memory = MemoryEnd(self, self._session, link)
        if fresh:
            self.on_link_up()
        return self._memory

    def _memory_closed(self, end: MemoryEnd) -> None:
        if self._memory is end:
            self._memory = None

    def _drop_end(self, end: MemoryEnd) -> None:
        self.drop()

    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line editing, no CR/LF translation
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self.slave_name = os.ttyname(slave)
        tmp = f"{self.path}.new"
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        os.symlink(self.slave_name, tmp)
        os.replace(tmp, self.path)  # atomic: a driver never sees the link missing
        self._session = self.new_session()
        self._loop.add_reader(master, self._on_readable)
        self.connections += 1
        self.on_link_up()

    def on_link_up(self) -> None:
        """Hook: called when a (new) pty is ready, e.g. to print a start-up banner."""

    def _close_pty(self) -> None:
        if self._master is not None:
            with contextlib.suppress(Exception):
                self._loop.remove_reader(self._master)
            with contextlib.suppress(OSError):
                os.close(self._master)
        if self._slave is not None:
            with contextlib.suppress(OSError):
                os.close(self._slave)
        self._master = self._slave = None

    async def start(self) -> None:
        if self._started:
            return
        self._stopped = False
        self._loop = asyncio.get_running_loop()
        if self._link_arg is None:
            self._tmpdir = tempfile.mkdtemp(prefix="ris-fake-")
            self.path = str(Path(self._tmpdir) / f"tty-{self.kind}")
        else:
            self.path = str(self._link_arg)
        self._open_pty()
        self._started = True

    async def stop(self) -> None:
        self._stopped = True
        if not self._started:
            return
        self._started = False
        if self._memory is not None:
            self._memory.link.hang_up()
            self._memory = None
        self._close_pty()
        with contextlib.suppress(FileNotFoundError):
            if self.slave_name:  # a pty was made (in memory, ``path`` only names the fake)
                os.unlink(self.path)
        if self._tmpdir is not None:
            shutil.rmtree(self._tmpdir, ignore_errors=True)
            self._tmpdir = None

    def drop(self) -> None:
        """Hang up the current pty and offer a new one behind the same ``path`` (in memory: hang
        up the link; the driver's next ``open()`` is a new connection)."""
        if not self._started:
            return
        self.drops += 1
        if self._master is None:  # in memory: the next opening finds a new session
            end, self._memory, self._session = self._memory, None, None
            if end is not None:
                end.link.hang_up()
            return
        self._close_pty()
        self._open_pty()

    def send(self, data: bytes) -> None:
        """Write to the driver; output nobody reads is dropped rather than blocking the loop."""
        if self._memory is not None:
            self._memory.link.deliver(data)
            return
        if self._master is None or not data:
            return
        try:
            os.write(self._master, data)
        except (BlockingIOError, OSError):
            pass

    def _on_readable(self) -> None:
        try:
            data = os.read(self._master, 4096)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if not data:
            return
        out, drop = self._process(self._session, data, self._loop.time())
        if drop:
            self.drop()
        else:
            self.send(out)

    def describe(self) -> str:
        return f"{self.path} (-> {self.slave_name})"


class TcpFake(FakeDevice):
    """A network device on ``host:port`` (port 0: the OS picks; read ``port`` after ``start``)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0) -> None:
        super().__init__()
        self.host = host
        self.port = port
        self._server: asyncio.base_events.Server | None = None
        self._writers: set[asyncio.StreamWriter] = set()
        self._tasks: set[asyncio.Task] = set()
        self._memory_ends: set[MemoryEnd] = set()

    def _memory_open(self, link: MemoryLink) -> MemoryEnd:
        end = MemoryEnd(self, self.new_session(), link)  # as TCP: every connection its own session
        self.connections += 1
        self._memory_ends.add(end)
        return end

    def _memory_closed(self, end: MemoryEnd) -> None:
        self._memory_ends.discard(end)

    async def start(self) -> None:
        if self._started:
            return
        self._stopped = False
        self._server = await asyncio.start_server(self._client, self.host, self.port)
        self.port = self._server.sockets[0].getsockname()[1]
        self._started = True

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        if task is not None:
            self._tasks.add(task)
        self._writers.add(writer)
        self.connections += 1
        session = self.new_session()
        loop = asyncio.get_running_loop()
        try:
            while True:
                data = await reader.read(4096)
                if not data:
                    break
                out, drop = self._process(session, data, loop.time())
                if drop or getattr(session, "closing", False):
                    if out:
                        writer.write(out)
                    break
                if out:
                    writer.write(out)
                    await writer.drain()
        except (ConnectionError, OSError, asyncio.CancelledError):
            pass
        finally:
            self._writers.discard(writer)
            writer.close()
            if task is not None:
                self._tasks.discard(task)

    def drop(self) -> None:
        """Close every client connection; the server keeps listening."""
        self.drops += 1
        for writer in list(self._writers):
            writer.close()
        self._writers.clear()
        for end in list(self._memory_ends):
            end.link.hang_up()
        self._memory_ends.clear()

    async def stop(self) -> None:
        self._stopped = True
        if not self._started:
            return
        self._started = False
        for end in list(self._memory_ends):
            end.link.hang_up()
        self._memory_ends.clear()
        if self._server is None:  # only ever used in memory
            return
        self._server.close()
        for writer in list(self._writers):
            writer.close()
        for task in list(self._tasks):
            task.cancel()
        if self._tasks:
            await asyncio.gather(*self._tasks, return_exceptions=True)
        with contextlib.suppress(Exception):
            await asyncio.wait_for(self._server.wait_closed(), 1.0)

    def describe(self) -> str:
        return f"{self.host}:{self.port}"
