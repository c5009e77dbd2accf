"""Drivers tested in memory: the driver's exact bytes out and the device's bytes in, with time
injected.

* :func:`in_memory` puts a ``MemoryLink`` to a fake device (ris_testbed.fakes) in a driver's
  ``link``: the driver's production code talks to the fake's sans-IO session directly.
* :func:`expected_protocol` connects a driver to a script of ``(bytes out, bytes in)`` pairs and
  checks that the driver wrote exactly those bytes, in that order, and that the whole script was
  used (after PyMeasure's ``pymeasure.test.expected_protocol``).
* :class:`VirtualClockLoop` is an asyncio event loop whose clock jumps to the next timer whenever
  nothing is ready to run: the drivers' own ``loop.time()`` deadlines, ``asyncio.timeout`` and
  ``asyncio.sleep`` fire at once in wall time, in the order and at the instants they would have.
  In the tests, the marker ``virtual_clock`` runs a test and its fixtures on it (tests/conftest.py).
"""

from __future__ import annotations

import asyncio
import contextlib
import selectors
import time
from collections.abc import AsyncIterator, Callable, Sequence
from typing import Any

from ris_core.drivers.links import MemoryLink

__all__ = ["VirtualClockLoop", "ScriptedDevice", "expected_protocol", "in_memory", "HANG_UP"]

HANG_UP = object()  # as the bytes in of a pair: the device closes the link instead of answering


class _VirtualSelector(selectors.DefaultSelector):
    def __init__(self) -> None:
        super().__init__()
        self.loop: VirtualClockLoop | None = None

    def select(self, timeout: float | None = None):
        ready = super().select(0)
        loop = self.loop
        if ready or timeout == 0 or loop is None:
            return ready
        if timeout is None or loop.threads_busy:
            # Nothing scheduled (only real I/O or a thread can wake the loop), or a worker thread
            # (to_thread, getaddrinfo) runs in real time: wait for real and let the clock follow,
            # so that the thread's result is not outrun by the timers.
            start = time.monotonic()
            ready = super().select(timeout)
            loop.advance(time.monotonic() - start)
            return ready
        loop.advance(timeout)
        return []


class VirtualClockLoop(asyncio.SelectorEventLoop):
    """An event loop on a virtual clock: when no callback is ready and no I/O is waiting, the
    clock jumps to the next timer instead of sleeping. Callbacks, I/O and threads work as usual
    (while a worker thread runs, the clock follows real time)."""

    def __init__(self) -> None:
        selector = _VirtualSelector()
        super().__init__(selector)
        selector.loop = self
        self._virtual_now = time.monotonic()
        self.threads_busy = 0

    def time(self) -> float:
        return self._virtual_now

    def advance(self, seconds: float) -> None:
        self._virtual_now += max(0.0, seconds)

    def run_in_executor(self, executor, func, *args):
        future = super().run_in_executor(executor, func, *args)
        self.threads_busy += 1

        def done(_):
            self.threads_busy -= 1

        future.add_done_callback(done)
        return future


class ScriptedDevice:
    """A ``MemoryLink`` peer that plays a script of ``(bytes out, bytes in)`` pairs.

    ``bytes out`` is what the driver must write next (written in any chunks), ``None`` for
    nothing: the device speaks first (a banner at connection). ``bytes in`` is the device's
    answer, ``None`` for no answer (the driver's timeout fires), or ``HANG_UP``. A write that
    is not the script's next bytes is recorded (the driver sees the link closed, so it fails
    fast) and :meth:`check` reports it; so does a script not used to the end.
    """

    def __init__(self, pairs: Sequence[tuple[bytes | None, Any]]) -> None:
        self.pairs = list(pairs)
        self.index = 0
        self.received = bytearray()  # bytes of the current pair so far
        self.written = bytearray()  # every byte the driver wrote
        self.failure: str | None = None
        self.connections = 0
        self._link: MemoryLink | None = None

    def open_memory(self, link: MemoryLink) -> "ScriptedDevice":
        self.connections += 1
        self._link = link
        self.received.clear()
        self._play_unprompted()
        return self

    def _answer(self, reply: Any) -> None:
        if reply is HANG_UP:
            self._link.hang_up()
        elif reply:
            self._link.deliver(reply)

    def _play_unprompted(self) -> None:
        while self.index < len(self.pairs) and self.pairs[self.index][0] is None:
            reply = self.pairs[self.index][1]
            self.index += 1
            self._answer(reply)
            if reply is HANG_UP:
                return

    def feed(self, data: bytes) -> None:
        self.written += data
        if self.failure is not None:
            self._link.hang_up()
            return
        self.received += data
        while self.received:
            if self.index >= len(self.pairs):
                self._fail(f"the driver wrote {bytes(self.received)!r} after the end of the script")
                return
            want = self.pairs[self.index][0]
            got = bytes(self.received)
            if got.startswith(want):
                del self.received[: len(want)]
                reply = self.pairs[self.index][1]
                self.index += 1
                self._answer(reply)
                if reply is HANG_UP:
                    self.received.clear()
                    return
                self._play_unprompted()
            elif want.startswith(got):
                return  # the rest is still to come
            else:
                self._fail(f"pair {self.index}: expected {want!r}, the driver wrote {got!r}")
                return

    def _fail(self, message: str) -> None:
        self.failure = message
        self.received.clear()
        self._link.hang_up()

    def close(self) -> None:
        pass

    def check(self) -> None:
        """``AssertionError`` unless the driver wrote exactly the script's bytes, all of them."""
        if self.failure is not None:
            raise AssertionError(self.failure)
        if self.received:
            raise AssertionError(f"pair {self.index}: the driver wrote only {bytes(self.received)!r} "
                                 f"of {self.pairs[self.index][0]!r}")
        if self.index < len(self.pairs):
            raise AssertionError(f"the script was not used to the end: pair {self.index} of {len(self.pairs)}, "
                                 f"{self.pairs[self.index]!r}, was never reached")


def in_memory(driver: Any, device: Any) -> Any:
    """``driver`` with a ``MemoryLink`` to ``device`` (a fake, or any peer with ``open_memory``)
    in its ``link``, named as the driver names its port; returns the driver."""
    maker = getattr(device, "memory_link", None)
    driver.link = maker(driver.where) if maker is not None else MemoryLink(device, driver.where)
    return driver


@contextlib.asynccontextmanager
async def expected_protocol(driver_factory: Callable[[], Any],
                            pairs: Sequence[tuple[bytes | None, Any]]) -> AsyncIterator[Any]:
    """``async with expected_protocol(factory, [(out, in), ...]) as driver:`` use the driver; on
    leaving, the driver is closed and the script checked (exact bytes, in order, all used)."""
    device = ScriptedDevice(pairs)
    driver = in_memory(driver_factory(), device)
    try:
        yield driver
    finally:
        await driver.close()
    device.check()
