"""The one asyncio interpreter of a daemon's node: a socket, one timer, a command registry.

A daemon is its node (:class:`~ris_core.node.base.Node`, sans-IO) and this shell, as aioquic's
``QuicConnectionProtocol`` is the shell of its ``QuicConnection`` and Bluesky's RunEngine carries
out the messages its plans yield. Every datagram read goes into the node with the loop's clock;
then the interpreter *pumps*: it sends what the node wants sent and carries out the node's
commands, each through the handler registered for its type, until the node has nothing left to
say; then it moves its one timer to the node's next deadline if that came earlier.

A handler returns the command's result (the node is answered at once) or an awaitable (a driver's
coroutine, run in a task: a device that takes milliseconds is worth a task, a datagram is not);
a :class:`~ris_core.errors.DeviceError` it raises goes back to the node as the command's
failure. A command that needs no answer (a record, a log line) and fails stops the daemon with
that error (a disk that fails: one line, exit 74).

The socket is a plain non-blocking one watched with ``loop.add_reader`` and read with a buffer one
byte larger than the largest datagram (see :mod:`ris_core.shell.udp` for why not asyncio's
datagram transport).
"""

from __future__ import annotations

import asyncio
import inspect
import socket
from collections.abc import Callable, Mapping
from typing import Any

from ris_core.errors import DeviceError
from ris_core.log import get_logger
from ris_core.net.protocol import Message, Role
from ris_core.node.commands import Log
from ris_core.shell.sockets import close_shell, read_datagram, send_all

__all__ = ["Interpreter", "NodePort", "Handler"]

Handler = Callable[[Any], Any]
_LOG_LEVELS = {"debug", "info", "warning", "error"}


class Interpreter:
    """Carries one node's commands out on the running loop. ``handlers`` maps a command type to
    its handler; :class:`~ris_core.node.commands.Log` is handled here."""

    def __init__(self, node, sock: socket.socket, handlers: Mapping[type, Handler], *, name: str) -> None:
        self.node = node
        self.handlers = dict(handlers)
        self.send_errors = 0
        self._sock: socket.socket | None = sock
        self._loop = asyncio.get_running_loop()
        self._timer: asyncio.TimerHandle | None = None
        self._timer_when: float | None = None
        self._tasks: set[asyncio.Task] = set()
        self._pumping = False
        self._closed = False
        self._done = asyncio.Event()
        self.error: BaseException | None = None  # what stopped the daemon, if anything did
        self._log = get_logger(name)
        self._loop.add_reader(sock.fileno(), self._readable)

    # --- what the shell around it uses ----------------------------------------------------------

    @property
    def local_address(self) -> tuple[str, int]:
        assert self._sock is not None
        host, port = self._sock.getsockname()[:2]
        return host, port

    @property
    def counters(self) -> dict[str, int]:
        return {**self.node.link.counters, "send_errors": self.send_errors}

    @property
    def peer_boot_ids(self) -> dict[Role, int]:
        return self.node.link.peer_boot_ids

    @property
    def closed(self) -> bool:
        return self._closed

    def notify(self, addr, message: Message) -> None:
        """Fire and forget a notification (telemetry to the monitor)."""
        if not self._closed:
            self.node.link.send_notification(addr, message)
            self.pump()

    @property
    def port(self) -> "NodePort":
        """The node's endpoint as a driver outside the project may use it (an ``endpoint`` in a
        driver's context): ``request(...)`` returning a future, as :class:`~ris_core.shell.udp.UdpEndpoint`'s."""
        return NodePort(self)

    def now(self) -> float:
        return self._loop.time()

    def begin(self, start) -> None:
        """The node's start, ``start(now)``, then the first pump."""
        start(self.now())
        self.kick()

    def kick(self) -> None:
        """Pump after the node was driven from outside (e.g. its start)."""
        self.pump()

    async def wait(self, stop: asyncio.Event | None = None) -> None:
        """Until the node stops (``node.stopped``), a command fails fatally, or ``stop`` is set."""
        waiters = [asyncio.ensure_future(self._done.wait())]
        if stop is not None:
            waiters.append(asyncio.ensure_future(stop.wait()))
        try:
            await asyncio.wait(waiters, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for w in waiters:
                w.cancel()

    async def close(self) -> None:
        """Cancel running commands, stop the timer and close the socket."""
        if self._closed:
            return
        self._closed = True
        if self._timer is not None:
            self._timer.cancel()
        await close_shell(self._loop, self._sock, self._tasks)
        self._sock = None

    # --- the pump -------------------------------------------------------------------------------

    def _readable(self) -> None:
        sock = self._sock
        if self._closed or sock is None:
            return
        self.send_errors += read_datagram(sock, self.node.receive_datagram, self._loop.time())
        self.pump()

    def pump(self) -> None:
        if self._pumping or self._closed:
            return
        self._pumping = True
        node = self.node
        try:
            while True:
                self._send(node.datagrams_to_send(self.now()))
                cmd = node.next_command()
                if cmd is None:
                    break
                self._carry_out(cmd)
        finally:
            self._pumping = False
        if node.stopped is not None and self._may_end():
            self.error = node.stopped[1]
            self._done.set()
        self._pumped()

    # what a shell on another clock (ris_core.shell.clocked) changes of the pump
    def _may_end(self) -> bool:
        """Whether a stopped node ends the daemon now (the wall clock: at once)."""
        return True

    def _pumped(self) -> None:
        """After the node had its say: move the one timer to its next deadline."""
        self._arm_timer()

    def _send(self, datagrams) -> None:
        if self._sock is not None:
            self.send_errors += send_all(self._sock, datagrams, self._log)

    def _carry_out(self, cmd) -> None:
        kind = type(cmd)
        if kind is Log:
            getattr(self._log, cmd.level if cmd.level in _LOG_LEVELS else "info")(cmd.event, **cmd.fields)
            return
        handler = self.handlers.get(kind)
        cid = getattr(cmd, "id", None)
        if handler is None:
            self._fatal(TypeError(f"no handler for {kind.__name__}"))
            return
        try:
            result = handler(cmd)
        except Exception as exc:
            self._failed(cid, exc)
            return
        if inspect.isawaitable(result):
            task = asyncio.ensure_future(result)
            self._tasks.add(task)
            task.add_done_callback(lambda t, cid=cid: self._finished(cid, t))
        elif cid is not None:
            self.node.complete(cid, result, self.now())

    def _finished(self, cid, task: asyncio.Task) -> None:
        self._tasks.discard(task)
        if self._closed:
            return
        if task.cancelled():
            self._failed(cid, DeviceError("cancelled"))
        elif (exc := task.exception()) is not None:
            self._failed(cid, exc)
        elif cid is not None:
            self.node.complete(cid, task.result(), self.now())
        self.pump()

    def _failed(self, cid, exc: BaseException) -> None:
        if cid is None or not isinstance(exc, DeviceError):
            self._fatal(exc)
            return
        self.node.fail(cid, exc, self.now())  # the node's clock (a shared virtual one: ris_core/shell/clocked.py)

    def _fatal(self, exc: BaseException) -> None:
        if self.error is None:
            self.error = exc
        self._done.set()

    # --- the one timer ----------------------------------------------------------------------------

    def _arm_timer(self) -> None:
        """One asyncio timer, at the node's next deadline."""
        if self._closed:
            return
        when = self.node.get_timer()
        if when == self._timer_when:
            return
        # A deadline that moved later or went away (a reply ended its retransmission timer, an
        # answered request needs no Ack) cancels the armed timer: left armed, it would wake the
        # loop for nothing about once a trial (measured: the loop 10 % faster, 6,000 trials).
        if self._timer is not None:
            self._timer.cancel()
        self._timer_when = when
        self._timer = None if when is None else self._loop.call_at(when, self._on_timer, when)

    def _on_timer(self, when: float) -> None:
        self._timer = self._timer_when = None
        # asyncio may run a timer up to one clock resolution early: treat it as on time
        self.node.handle_timer(max(self._loop.time(), when))
        self.pump()


class NodePort:
    """Requests through a node's link, awaited (see :attr:`Interpreter.port`): for drivers that
    talk to a peer over the daemon's own socket, such as a lab's wrapper of the emulated RIS."""

    def __init__(self, shell: Interpreter) -> None:
        self._shell = shell

    def request(self, addr, message: Message, *, peer_role: Role | None = None, max_tries: int | None = None,
                timeout_s: float | None = None, persist: bool = False, txn_id: int | None = None,
                on_silent: Callable[[float], Any] | None = None) -> asyncio.Future:
        from ris_core.shell.udp import EndpointClosed, PeerTimeout

        shell = self._shell
        if shell.closed:
            raise EndpointClosed("endpoint is closed")
        fut = shell._loop.create_future()

        def then(ev, failure, now: float) -> None:
            if fut.done():
                return
            if failure is not None:
                fut.set_exception(PeerTimeout(tuple(addr), failure.request_type, failure.detail))
            else:
                fut.set_result(ev)

        txn = shell.node.request(addr, message, shell.now(), then, peer_role=peer_role, persist=persist,
                                 timeout_s=timeout_s, max_tries=max_tries, on_silent=on_silent)
        fut.add_done_callback(lambda f: shell.node.cancel_request(txn) if f.cancelled() else None)
        shell.pump()
        return fut
