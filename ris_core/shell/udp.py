"""The asyncio shell around :class:`~ris_core.net.endpoint.EndpointCore`: a socket, one timer, plain futures.

Every datagram read goes into the core with the loop's clock; whatever the core then wants sent is
sent, its events are dispatched (a reply completes the future its request waits on; a new request
goes to the handler), and the one timer is moved if the core's next deadline came earlier. The
protocol, the retransmissions, the reply cache and the replay checks are all the core's.

The socket is a plain non-blocking one watched with ``loop.add_reader``, read with a buffer one
byte larger than the largest datagram. asyncio's datagram transport reads every datagram into a
fresh 256 KiB buffer, above glibc's mmap threshold until the process has freed a large block, so
each read cost an mmap, a copy and a munmap (python/cpython#85451): measured here, about 30 % of
the loop's time per trial went to it. The reader also takes every datagram that is waiting before
it flushes what the core has to send.

A handler (:meth:`UdpEndpoint.serve`) is called in the datagram callback and never waits there: it
returns the reply, or None (no reply), or :data:`ANSWER_LATER` (it calls :meth:`UdpEndpoint.reply`
itself, e.g. once the RIS has acknowledged), or an awaitable, which runs in a task and whose
result is the reply.
"""

from __future__ import annotations

import asyncio
import inspect
import socket
from collections.abc import Awaitable, Callable, Mapping
from typing import Any

from ris_core.net.endpoint import (
    COUNTER_NAMES, Addr, DatagramDropped, EndpointCore, FailureReason, NotificationReceived, PeerRestarted, PeerSilent, ReplyReceived,
    RequestAcknowledged, RequestFailed, RequestReceived, VersionMismatch, new_boot_id,
)
from ris_core.errors import DeviceError
from ris_core.log import get_logger
from ris_core.shell.sockets import bind_socket, close_shell, read_datagram, send_all
from ris_core.net.protocol import Hello, Message, MsgType, Nack, NackCode, Role
from ris_core.net.transaction import RetransmissionPolicy

__all__ = [
    "Addr", "Handler", "PeerTimeout", "EndpointClosed", "UdpEndpoint", "ANSWER_LATER", "new_boot_id",
    "COUNTER_NAMES", "RequestReceived", "ReplyReceived",
]

Handler = Callable[[RequestReceived], "Message | None | object | Awaitable[Message | None]"]
ANSWER_LATER = object()  # a handler's promise to call UdpEndpoint.reply() itself


class PeerTimeout(DeviceError):
    """A request got no reply after all its tries (or within its ``timeout_s``)."""

    def __init__(self, addr: Addr, msg_type: MsgType | None = None, detail: str = "") -> None:
        self.addr = addr
        self.msg_type = msg_type
        what = msg_type.name if msg_type is not None else "request"
        super().__init__(f"{what} to {addr[0]}:{addr[1]}: {detail or 'no reply'}")


class EndpointClosed(DeviceError):
    """The endpoint was closed while a request was pending, or is used after close()."""


class UdpEndpoint:
    """A bound UDP socket speaking the testbed protocol. Create with :meth:`create`."""

    def __init__(self, core: EndpointCore, on_peer_restart: Callable[[Role, int], Any] | None) -> None:
        self.core = core
        self.on_peer_restart = on_peer_restart
        self.on_notification: Callable[[NotificationReceived], Any] | None = None
        self.send_errors = 0
        self._loop = asyncio.get_running_loop()
        self._sock: socket.socket | None = None
        self._handler: Handler | None = None
        self._waiters: dict[int, tuple[asyncio.Future[ReplyReceived], Addr, Callable[[float], Any] | None]] = {}
        self._tasks: set[asyncio.Task[Any]] = set()
        self._timer: asyncio.TimerHandle | None = None
        self._timer_when: float | None = None
        self._dispatching = False
        self._closed = False
        self._log = get_logger("udp", role=core.role.name)

    @classmethod
    async def create(cls, host: str, port: int, role: Role, key: bytes | None = None, require_auth: bool = False, *,
                     boot_id: int | None = None, on_peer_restart: Callable[[Role, int], Any] | None = None,
                     policy: RetransmissionPolicy | None = None, reply_cache_size: int = 1024,
                     replay_window: int = 2048, instance: int = 0,
                     receive_buffer_bytes: int | None = None) -> UdpEndpoint:
        """Bind ``host:port`` (port 0 = ephemeral). ``OSError`` (e.g. port in use) propagates.

        ``key`` enables authentication of what we send and verification of what we receive;
        ``require_auth`` additionally drops untagged datagrams. ``on_peer_restart(role, boot_id)``
        is called (a coroutine result is scheduled) when a peer shows a larger boot_id than before.
        ``instance`` tells this process from others of its role (which UE of several; 0 for one).
        ``receive_buffer_bytes``: the socket's SO_RCVBUF (None: the system's default).
        """
        core = EndpointCore(role, boot_id=boot_id, key=key, require_auth=require_auth, policy=policy,
                            reply_cache_size=reply_cache_size, replay_window=replay_window, instance=instance)
        ep = cls(core, on_peer_restart)
        sock = await bind_socket(host, port, receive_buffer_bytes=receive_buffer_bytes)
        ep._sock = sock
        ep._loop.add_reader(sock.fileno(), ep._readable)
        return ep

    # --- public API -------------------------------------------------------------------------------------

    @property
    def local_address(self) -> Addr:
        assert self._sock is not None
        sockname = self._sock.getsockname()
        return sockname[0], sockname[1]

    @property
    def role(self) -> Role:
        return self.core.role

    @property
    def boot_id(self) -> int:
        return self.core.boot_id

    @property
    def peer_boot_ids(self) -> dict[Role, int]:
        return self.core.peer_boot_ids

    @property
    def counters(self) -> dict[str, int]:
        return {**self.core.counters, "send_errors": self.send_errors}

    @property
    def closed(self) -> bool:
        return self._closed

    def last_heard(self, role: Role) -> float | None:
        """Loop time of the last datagram accepted from ``role`` (a retransmission included)."""
        return self.core.last_heard.get(role)

    def serve(self, handler: Handler, reply_address: Callable[[Role], Addr | None] | Mapping[Role, Addr]) -> None:
        """Serve requests with ``handler(request)`` (see the module docstring).

        ``reply_address(role)`` gives the configured address of a requester role (a mapping works
        too); requests from a role without one are dropped unserved. A handler that raises is
        answered ``Nack(INTERNAL)``. :class:`Hello` is answered by the endpoint core itself.
        """
        if isinstance(reply_address, Mapping):
            table = dict(reply_address)
        else:
            table = {role: reply_address(role) for role in Role}
        self.core.reply_address = {role: tuple(addr) for role, addr in table.items() if addr is not None}
        self._handler = handler

    def acknowledge(self, request: RequestReceived, expected_s: float | None) -> bool:
        """Tell the requester at once that ``request`` is being served and takes ``expected_s``
        from its arrival (docs/protocol.md §7), for a handler that knows when it will be done;
        any other slow request is acknowledged by the core after its ack delay. Sent with the
        handler's flush when called from a handler. False if the request is answered already."""
        if self._closed:
            return False
        sent = self.core.acknowledge(request, expected_s, self._loop.time())
        if not self._dispatching:
            self._send()
        return sent

    def reply(self, request: RequestReceived, message: Message | None) -> None:
        """Answer a request the handler deferred (:data:`ANSWER_LATER`); None declines it."""
        if self._closed:
            return
        if message is None:
            self.core.decline(request)
        else:
            self.core.send_reply(request, message, self._loop.time())
        self._flush()

    def request(self, addr: Addr, message: Message, *, peer_role: Role | None = None, max_tries: int | None = None,
                timeout_s: float | None = None, persist: bool = False, txn_id: int | None = None,
                on_silent: Callable[[float], Any] | None = None) -> asyncio.Future[ReplyReceived]:
        """Send request ``message`` to ``addr``; the future's result is the :class:`ReplyReceived`
        (a :class:`Nack` included: the caller inspects ``.message``).

        It fails with :class:`PeerTimeout` once the tries are used up or ``timeout_s`` has passed,
        :class:`EndpointClosed` if the endpoint closes meanwhile; a message that cannot be encoded
        raises :class:`~ris_core.errors.ProtocolError` at once. ``persist`` keeps one transaction
        (one txn_id, so the peer never executes it twice) going past the tries until ``timeout_s``,
        calling ``on_silent(waited_s)`` after every unanswered ladder. Cancelling the future
        cancels the request.
        """
        if self._closed:
            raise EndpointClosed("endpoint is closed")
        txn = self.core.send_request(addr, message, self._loop.time(), peer_role=peer_role, max_tries=max_tries,
                                     timeout_s=timeout_s, persist=persist, txn_id=txn_id)
        fut: asyncio.Future[ReplyReceived] = self._loop.create_future()
        self._waiters[txn] = (fut, tuple(addr), on_silent)
        fut.add_done_callback(lambda f, txn=txn: self._request_done(txn, f))
        self._arm_timer()
        self._flush()
        return fut

    def notify(self, addr: Addr, message: Message) -> None:
        """Fire and forget a notification (e.g. Telemetry to a monitor)."""
        if not self._closed:
            self.core.send_notification(addr, message)
            self._flush()

    async def ping(self, addr: Addr, **kwargs: Any) -> ReplyReceived:
        """Send :class:`Hello`; the reply tells the peer's role and boot_id."""
        return await self.request(addr, Hello(), **kwargs)

    async def close(self) -> None:
        """Fail pending requests, cancel running handlers and close the socket."""
        if self._closed:
            return
        self._closed = True
        self._cancel_timer()
        self.core.fail_all()
        self._dispatch()
        await close_shell(self._loop, self._sock, self._tasks)

    # --- the shell ----------------------------------------------------------------------------------------

    def _readable(self) -> None:
        sock = self._sock
        if self._closed or sock is None:
            return
        self.send_errors += read_datagram(sock, self.core.receive_datagram, self._loop.time())
        self._flush()

    def _flush(self) -> None:
        """Dispatch the core's events, then send what the core has to send.

        A reply or request made while events are dispatched (a handler answering at once) is sent
        by the flush that dispatches, after the loop. The timer is re-armed only when a deadline may
        have come earlier: a new request (:meth:`request`), a retransmission (:meth:`_on_timer`), a
        request received and not answered at once (its Ack is due), an Ack received (the re-ask
        time); any other datagram only ends or delays transactions, and while one is pending a timer
        is armed no later than its deadline. (Re-arming on every datagram measured 7 % of the loop.)"""
        if self._dispatching:
            return
        self._dispatching = True
        try:
            self._dispatch()
        finally:
            self._dispatching = False
        self._send()

    def _send(self) -> None:
        if self._sock is not None and not self._closed:
            self.send_errors += send_all(self._sock, self.core.datagrams_to_send(), self._log)

    def _dispatch(self) -> None:
        core = self.core
        rearm = False
        while (ev := core.next_event()) is not None:
            kind = type(ev)
            if kind is ReplyReceived:
                entry = self._waiters.pop(ev.txn_id, None)
                if entry is not None and not entry[0].done():
                    entry[0].set_result(ev)
            elif kind is RequestReceived:
                self._serve(ev)
                rearm = True
            elif kind is RequestFailed:
                entry = self._waiters.pop(ev.txn_id, None)
                if entry is not None and not entry[0].done():
                    exc = (EndpointClosed("endpoint closed") if ev.reason == FailureReason.CLOSED
                           else PeerTimeout(entry[1], ev.request_type, ev.detail))
                    entry[0].set_exception(exc)
            elif kind is PeerSilent:
                entry = self._waiters.get(ev.txn_id)
                if entry is not None and entry[2] is not None:
                    self._call("on_silent", entry[2], ev.waited_s)
            elif kind is PeerRestarted:
                self._log.info("peer_restarted", peer=ev.peer_role.name, boot_id=ev.boot_id)
                if self.on_peer_restart is not None:
                    self._call("on_peer_restart", self.on_peer_restart, ev.peer_role, ev.boot_id)
            elif kind is DatagramDropped:
                self._log.debug("drop", reason=ev.reason, source=ev.addr, detail=ev.detail)
            elif kind is NotificationReceived and self.on_notification is not None:
                self._call("on_notification", self.on_notification, ev)
            elif kind is RequestAcknowledged:
                rearm = True
            elif kind is VersionMismatch:
                self._log.warning("wrong_version", detail=ev.detail)  # once per source address
        if rearm:
            self._arm_timer()

    def _call(self, what: str, fn: Callable[..., Any], *args: Any) -> None:
        try:
            result = fn(*args)
            if inspect.isawaitable(result):
                self._spawn(result)
        except Exception:
            self._log.exception(f"{what}_failed")

    def _serve(self, request: RequestReceived) -> None:
        if self._handler is None:
            self.core.decline(request)
            return
        try:
            result = self._handler(request)
        except Exception as exc:
            result = self._handler_failed(request, exc)
        if result is ANSWER_LATER:
            return
        if result is None or isinstance(result, Message):
            self.reply(request, result)
        elif inspect.isawaitable(result):
            self._spawn(self._answer(request, result))
        else:
            self.reply(request, result)  # not a message: the core answers Nack(INTERNAL)

    async def _answer(self, request: RequestReceived, awaitable: Awaitable[Any]) -> None:
        try:
            reply = await awaitable
        except asyncio.CancelledError:
            self.core.decline(request)
            raise
        except Exception as exc:
            reply = self._handler_failed(request, exc)
        self.reply(request, reply)

    def _handler_failed(self, request: RequestReceived, exc: Exception) -> Message:
        self.core.counters["handler_errors"] += 1
        # called from the except block that caught ``exc``: .exception() logs its traceback
        self._log.exception("handler_failed", msg_type=request.message.MSG_TYPE.name, peer=request.peer_role.name)
        return Nack(NackCode.INTERNAL, f"{type(exc).__name__}: {exc}")

    def _spawn(self, awaitable: Awaitable[Any]) -> None:
        task = asyncio.ensure_future(awaitable)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def _request_done(self, txn_id: int, fut: asyncio.Future[Any]) -> None:
        if fut.cancelled() and not self._closed:  # the caller gave up: so does the core
            self._waiters.pop(txn_id, None)
            self.core.cancel_request(txn_id)

    # --- the one timer -----------------------------------------------------------------------------------

    def _cancel_timer(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
        self._timer = self._timer_when = None

    def _arm_timer(self) -> None:
        # Moved only when a deadline comes earlier than it: a timer that fires with nothing due just
        # re-arms for what is pending then (one timer per RTO, not a call_at and a cancel per request).
        if self._closed:
            return
        when = self.core.get_timer()
        if when is None or (self._timer_when is not None and self._timer_when <= when):
            return
        self._cancel_timer()
        self._timer_when = when
        self._timer = self._loop.call_at(when, self._on_timer, when)

    def _on_timer(self, when: float) -> None:
        self._timer = self._timer_when = None
        # asyncio may run a timer up to one clock resolution early: treat it as on time.
        self.core.handle_timer(max(self._loop.time(), when))
        self._arm_timer()
        self._flush()

