"""asyncio UDP endpoint: the I/O shell around the sans-IO protocol, auth and transaction cores.

One :class:`UdpEndpoint` per daemon socket. It

* sends requests and waits for their replies (:meth:`UdpEndpoint.request`), retransmitting with
  the :class:`~ris_core.transaction.TransactionTable` and one ``loop.call_at`` timer for the
  whole endpoint;
* serves requests (:meth:`UdpEndpoint.serve`): each new request runs the handler at once, in
  the datagram callback; a handler that waits on a reply of its own (the controller's, for the
  RIS) resumes when that reply is read, one that waits on anything else continues in a task.
  Duplicates are answered from the :class:`~ris_core.transaction.ReplyCache` (or dropped while
  the first copy is still being served);
* drops and counts every datagram that is malformed, unauthenticated, replayed, or from a role
  that has no configured address. Nothing a peer sends can raise out of the endpoint.

Design rule: replies go to the address configured for the requester's role (``reply_address``),
never to the datagram's source address, so a spoofed source cannot turn a daemon into a
reflector. Addresses should be numeric (``("127.0.0.1", 5000)``): ``sendto`` with a host name
would resolve it synchronously on every datagram.
"""

from __future__ import annotations

import asyncio
import inspect
import time
import types
from collections.abc import Awaitable, Callable, Mapping
from typing import Any

from ris_core.auth import AuthenticationError, ReplayWindow
from ris_core.errors import DeviceError, ProtocolError
from ris_core.log import get_logger
from ris_core.protocol import (
    HEADER_SIZE,
    MAX_DATAGRAM,
    MESSAGE_CLASSES,
    REPLY_TYPES,
    Datagram,
    Hello,
    HelloReply,
    Message,
    MsgType,
    Nack,
    NackCode,
    Role,
    decode,
    encode_trusted,
    peek_plain,
)
from ris_core.transaction import (
    CacheStatus,
    ClientTransaction,
    ReplyCache,
    TransactionTable,
    check_transaction_arguments,
)

__all__ = [
    "Addr",
    "Handler",
    "RawHandler",
    "ReplyAddress",
    "PeerTimeout",
    "EndpointClosed",
    "UdpEndpoint",
    "new_boot_id",
    "bound_receive_size",
    "RECEIVE_SIZE",
    "COUNTER_NAMES",
]

Addr = tuple[str, int]
Handler = Callable[[Datagram, Addr], "Message | None | Awaitable[Message | None]"]
RawHandler = Callable[[Role, bytes], "tuple[MsgType, bytes] | None"]
ReplyAddress = Callable[[Role], Addr | None]

_U32 = 0xFFFF_FFFF

COUNTER_NAMES = (
    "datagrams_in",
    "datagrams_out",
    "malformed",
    "unauthenticated",
    "replayed",
    "retransmissions",
    "duplicates",
    "timeouts",
    "silences",
    "dropped_unknown_peer",
    "late_replies",
    "unmatched_replies",
    "unhandled",
    "handler_errors",
    "send_errors",
    "peer_restarts",
)


class PeerTimeout(DeviceError):
    """A request got no reply after all its tries (or within its ``timeout_s``)."""

    def __init__(self, addr: Addr, msg_type: MsgType | None = None, detail: str = "") -> None:
        self.addr = addr
        self.msg_type = msg_type
        what = msg_type.name if msg_type is not None else "request"
        super().__init__(f"{what} to {addr[0]}:{addr[1]}: {detail or 'no reply'}")


class EndpointClosed(DeviceError):
    """The endpoint was closed while a request was pending, or is used after close()."""


RECEIVE_SIZE = MAX_DATAGRAM + 1  # one byte more than any valid datagram: a longer one is seen, and dropped


def bound_receive_size(transport: asyncio.BaseTransport, size: int = RECEIVE_SIZE) -> None:
    """Make asyncio's selector datagram transport read with a ``size``-byte buffer.

    It reads every datagram with ``recvfrom(256 KiB)``. Whether that is cheap depends on glibc's
    malloc state: until the process has freed a large block, a 256 KiB buffer is above the mmap
    threshold and every read costs mmap, mremap and munmap (python/cpython#85451). Measured here:
    18 us per read against 2.4 us with an 8 KiB buffer, about 40 us per hop in a process that
    does little else. A process that has used numpy has usually raised the threshold already,
    so without this the cost depends on what else the process did. ``max_size`` is the
    transport's (undocumented) attribute; uvloop reads into a buffer of its own and has none.
    """
    if hasattr(transport, "max_size"):
        transport.max_size = size


def new_boot_id() -> int:
    """Microseconds since the epoch: non-zero and larger after every restart."""
    return max(time.time_ns() // 1000, 1)


class _ReplyWaiter:
    """The future a request waits on, which wakes its task at once when the reply comes.

    An ``asyncio.Future`` runs its callbacks on the next turn of the event loop, so a task that
    awaits a reply resumes one loop iteration (a ``select`` call and the loop's bookkeeping) after
    the datagram was read. This one calls them right away when completed outside any task (in the
    datagram or timer callback, where nothing else is running) and only defers them when
    completed from a running task (e.g. ``close()``). Every request of a trial is on the critical
    path, so the UE and the controller each save an iteration per reply.

    It is a Future-compatible object (the ``_asyncio_future_blocking`` protocol), awaited only
    inside :meth:`UdpEndpoint.request`; it implements what a Task uses of a future.
    """

    __slots__ = ("_loop", "_state", "_value", "_callbacks", "_asyncio_future_blocking")

    _PENDING, _RESULT, _EXCEPTION, _CANCELLED = range(4)

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._state = self._PENDING
        self._value: Any = None
        self._callbacks: list[tuple[Callable[[Any], Any], Any]] = []
        self._asyncio_future_blocking = False

    def get_loop(self) -> asyncio.AbstractEventLoop:
        return self._loop

    def done(self) -> bool:
        return self._state != self._PENDING

    def cancelled(self) -> bool:
        return self._state == self._CANCELLED

    def result(self) -> Any:
        state = self._state
        if state == self._RESULT:
            return self._value
        if state == self._EXCEPTION:
            raise self._value
        if state == self._CANCELLED:
            raise asyncio.CancelledError(*(() if self._value is None else (self._value,)))
        raise asyncio.InvalidStateError("result is not set")

    def exception(self) -> BaseException | None:
        if self._state == self._EXCEPTION:
            return self._value
        self.result()  # raises for pending and cancelled
        return None

    def add_done_callback(self, fn: Callable[[Any], Any], *, context: Any = None) -> None:
        if self._state != self._PENDING:
            self._loop.call_soon(fn, self, context=context)
        else:
            self._callbacks.append((fn, context))

    def remove_done_callback(self, fn: Callable[[Any], Any]) -> int:
        before = len(self._callbacks)
        self._callbacks = [(f, c) for f, c in self._callbacks if f != fn]
        return before - len(self._callbacks)

    def set_result(self, value: Any) -> None:
        self._finish(self._RESULT, value)

    def set_exception(self, exc: BaseException) -> None:
        self._finish(self._EXCEPTION, exc)

    def cancel(self, msg: Any = None) -> bool:
        if self._state != self._PENDING:
            return False
        self._state, self._value = self._CANCELLED, msg
        self._run_callbacks(defer=True)  # called by Task.cancel(), possibly from another task
        return True

    def _finish(self, state: int, value: Any) -> None:
        if self._state != self._PENDING:
            raise asyncio.InvalidStateError("already done")
        self._state, self._value = state, value
        self._run_callbacks(defer=asyncio.current_task(self._loop) is not None)

    def _run_callbacks(self, *, defer: bool) -> None:
        callbacks, self._callbacks = self._callbacks, []
        for fn, context in callbacks:
            if defer:
                self._loop.call_soon(fn, self, context=context)
            elif context is None:
                fn(self)
            else:
                context.run(fn, self)

    def __await__(self):
        if self._state == self._PENDING:
            self._asyncio_future_blocking = True
            yield self
        return self.result()


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, endpoint: UdpEndpoint, closed: asyncio.Future[None]) -> None:
        self._endpoint = endpoint
        self._closed = closed

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self._endpoint._on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        # e.g. ICMP port unreachable after sending to a peer that is down: retries handle it.
        self._endpoint.counters["send_errors"] += 1

    def connection_lost(self, exc: Exception | None) -> None:
        if not self._closed.done():
            self._closed.set_result(None)


class UdpEndpoint:
    """A bound UDP socket speaking the testbed protocol. Create with :meth:`create`."""

    def __init__(
        self,
        role: Role,
        *,
        key: bytes | None,
        require_auth: bool,
        boot_id: int,
        on_peer_restart: Callable[[Role, int], Any] | None,
        reply_cache_size: int,
        replay_window: int,
    ) -> None:
        if require_auth and key is None:
            raise ValueError("require_auth needs a key")
        self.role = Role(role)
        self.boot_id = boot_id
        self.on_peer_restart = on_peer_restart
        # Called with every datagram that passed the checks (auth, replay), once it has been served
        # (up to the handler's first wait) or matched, including retransmissions answered from the
        # reply cache: "this peer is alive".
        self.on_peer_datagram: Callable[[Datagram], Any] | None = None
        self.peer_boot_ids: dict[Role, int] = {}
        self.counters: dict[str, int] = dict.fromkeys(COUNTER_NAMES, 0)
        self._key = key
        self._require_auth = require_auth
        self._seq = 0
        self._table = TransactionTable()
        self._cache = ReplyCache(reply_cache_size)
        self._replay = ReplayWindow(replay_window)
        self._handler: Handler | None = None
        self._raw: dict[int, tuple[MsgType, RawHandler]] = {}
        self._reply_address: dict[Role, Addr] | None = None
        self._tasks: set[asyncio.Task[Any]] = set()
        self._inline: set[_InlineHandler] = set()  # handlers waiting on a reply, without a task
        self._timer: asyncio.TimerHandle | None = None
        self._timer_when: float | None = None
        self._closed = False
        self._loop = asyncio.get_running_loop()
        self._transport: asyncio.DatagramTransport | None = None
        self._closed_fut: asyncio.Future[None] = self._loop.create_future()
        self._log = get_logger("udp", role=self.role.name)

    @classmethod
    async def create(
        cls,
        host: str,
        port: int,
        role: Role,
        key: bytes | None = None,
        require_auth: bool = False,
        *,
        boot_id: int | None = None,
        on_peer_restart: Callable[[Role, int], Any] | None = None,
        reply_cache_size: int = 1024,
        replay_window: int = 2048,
    ) -> UdpEndpoint:
        """Bind ``host:port`` (port 0 = ephemeral). ``OSError`` (e.g. port in use) propagates.

        ``key`` enables authentication of what we send and verification of what we receive;
        ``require_auth`` additionally drops untagged datagrams. ``on_peer_restart(role,
        boot_id)`` is called (a coroutine result is scheduled) when a peer shows a larger boot_id
        than before.
        """
        ep = cls(
            role,
            key=key,
            require_auth=require_auth,
            boot_id=new_boot_id() if boot_id is None else boot_id,
            on_peer_restart=on_peer_restart,
            reply_cache_size=reply_cache_size,
            replay_window=replay_window,
        )
        transport, _ = await ep._loop.create_datagram_endpoint(
            lambda: _Protocol(ep, ep._closed_fut), local_addr=(host, port)
        )
        bound_receive_size(transport)
        ep._transport = transport
        return ep

    # ------------------------------------------------------------------------------ public API

    @property
    def local_address(self) -> Addr:
        """(host, port) actually bound."""
        assert self._transport is not None
        sockname = self._transport.get_extra_info("sockname")
        return sockname[0], sockname[1]

    @property
    def closed(self) -> bool:
        return self._closed

    def serve(
        self, handler: Handler, reply_address: ReplyAddress | Mapping[Role, Addr]
    ) -> None:
        """Serve requests with ``handler(datagram, source_addr) -> reply | None`` (a coroutine
        function, or a plain one that answers at once).

        ``reply_address(role)`` gives the configured address of a requester role (a mapping
        works too; a function is asked once per role, here); requests from a role without one
        are dropped unserved. A handler returning
        None sends nothing and lets a retransmission be served afresh; one that raises is
        answered with ``Nack(INTERNAL)``. :class:`Hello` is answered by the endpoint itself.
        Handlers of different requests may run concurrently; serialise inside if needed.
        """
        if isinstance(reply_address, Mapping):
            table = dict(reply_address)
        else:
            table = {role: reply_address(role) for role in Role}
        self._reply_address = {role: addr for role, addr in table.items() if addr is not None}
        self._handler = handler

    def serve_raw(self, msg_type: MsgType, handler: RawHandler) -> None:
        """Serve requests of ``msg_type`` from their payload bytes first, without a
        :class:`Datagram`, the general handler or its checks, where nothing else has to happen.

        ``handler(sender_role, payload)`` returns ``(reply_type, reply_payload)`` (a reply type
        allowed for the request, its payload in the codec's layout), or None *having done
        nothing* when the request needs the general path: the :meth:`serve` handler then serves
        it (anything that waits, is refused, or is not the plain case). A handler decodes the
        payload before it changes anything, with the message class's ``decode_payload``: the
        :class:`ProtocolError` of a payload that does not decode sends the datagram to the
        general path too, which counts it as malformed. A request goes to the
        handler only when it is untagged on an endpoint without a key, well formed, from a peer
        boot already known and not a duplicate, and no ``on_peer_datagram`` watches every
        datagram; anything else takes the general path, which checks, counts and caches it as
        always. The reply is sent at once and cached for retransmissions like any other.

        Why: in the live loop each object and each layer a hop goes through costs it more than
        in a warm process (docs/benchmarks.md). The emulator's two trial requests served this
        way take about 0.03 ms (4 %) off a trial.
        """
        mtype = MsgType(msg_type)
        if not mtype.is_request:
            raise ValueError(f"{mtype.name} is not a request")
        self._raw[int(mtype)] = (mtype, handler)

    async def request(
        self,
        addr: Addr,
        message: Message,
        *,
        rto_s: float = 0.05,
        max_tries: int = 8,
        backoff: float = 2.0,
        max_rto_s: float = 1.0,
        timeout_s: float | None = None,
        peer_role: Role | None = None,
        txn_id: int | None = None,
        persist: bool = False,
        on_silent: Callable[[float], Any] | None = None,
    ) -> Datagram:
        """Send request ``message`` to ``addr`` and return the reply datagram.

        The reply may be a :class:`Nack`; the caller inspects ``reply.message``. With
        ``peer_role`` replies from other roles are ignored. Raises :class:`PeerTimeout` when the
        tries are exhausted or ``timeout_s`` has passed, :class:`ProtocolError` if the message
        cannot be encoded (too large), :class:`EndpointClosed` if the endpoint closes meanwhile.

        ``txn_id`` continues an earlier transaction of the same request (one that raised
        :class:`PeerTimeout`): the peer's reply cache then answers it instead of executing the
        request again. Prefer :meth:`request_persistent` (``persist=True`` with ``timeout_s``,
        ``on_silent``), which keeps one transaction going instead.
        """
        if self._closed:
            raise EndpointClosed("endpoint is closed")
        if type(message) not in _REQUEST_CLASSES and (not isinstance(message, Message) or not message.is_request):
            raise ValueError(f"{type(message).__name__} is not a request message")
        table = self._table
        if txn_id is None:
            txn_id = table.allocate_id()
        elif txn_id in table:
            raise ValueError(f"txn_id {txn_id} is still pending")
        check_transaction_arguments(txn_id, rto_s, max_tries, backoff, max_rto_s, timeout_s, persist)
        # Encoded before any state exists, so an unencodable message fails fast (ProtocolError).
        # Sent before the transaction is set up: no reply can be read before this coroutine
        # suspends, and the peer (the next step of the trial) starts on it sooner.
        self._send_raw(self._encode(message, txn_id), addr)
        loop = self._loop
        fut = _ReplyWaiter(loop)
        now = loop.time()
        tx = ClientTransaction(
            txn_id,
            lambda: self._encode(message, txn_id),  # retransmissions: a fresh seq each
            now,
            rto_s,
            max_tries,
            backoff,
            max_rto_s,
            timeout_s=timeout_s,
            peer_role=peer_role,
            request_type=message.MSG_TYPE,
            context=(addr, fut, on_silent),
            persist=persist,
            sent=True,  # the first transmission went out above
        )
        table.add(tx)
        when = tx.next_timeout()  # only this transaction is new: the timer need not come later
        if when is not None and (self._timer_when is None or when < self._timer_when):
            self._arm_timer()
        try:
            return await fut
        finally:
            if self._table.get(txn_id) is tx:  # the caller was cancelled
                self._table.cancel(txn_id)

    def request_persistent(
        self,
        addr: Addr,
        message: Message,
        *,
        timeout_s: float,
        rto_s: float = 0.05,
        max_tries: int = 8,
        backoff: float = 2.0,
        max_rto_s: float = 1.0,
        peer_role: Role | None = None,
        on_silent: Callable[[float], Any] | None = None,
    ) -> Awaitable[Datagram]:
        """:meth:`request` that keeps trying a silent peer for ``timeout_s`` as one transaction.

        After the first backoff ladder (``max_tries`` tries from ``rto_s``) is exhausted,
        ``on_silent(waited_s)`` is called (e.g. to log a warning) and the request goes on being
        retransmitted every ``max_rto_s`` under the *same* txn_id (``on_silent`` again after every
        further ``max_tries`` tries), so a peer that executed it but whose reply was lost answers
        from its reply cache and never executes it twice (a Feedback bit is credited once; a
        Trigger does not start a second adaptation). Raises :class:`PeerTimeout` once
        ``timeout_s`` has passed without a reply. Returns the request's coroutine (await it):
        no coroutine of its own stands between the caller and the reply.
        """
        return self.request(addr, message, rto_s=rto_s, max_tries=max_tries, backoff=backoff, max_rto_s=max_rto_s,
                            timeout_s=timeout_s, peer_role=peer_role, persist=True, on_silent=on_silent)

    async def ping(self, addr: Addr, **kwargs: Any) -> Datagram:
        """Send :class:`Hello`; the reply header carries the peer's role and boot_id."""
        return await self.request(addr, Hello(), **kwargs)

    async def close(self) -> None:
        """Fail pending requests, cancel running handlers and close the socket."""
        if self._closed:
            return
        self._closed = True
        self._cancel_timer()
        for handler in list(self._inline):
            handler.cancel()
        for tx in self._table.pending():
            self._table.cancel(tx.txn_id)
            fut = tx.context[1]
            if not fut.done():
                fut.set_exception(EndpointClosed("endpoint closed"))
        tasks = list(self._tasks)
        for task in tasks:
            task.cancel()
        if tasks:
            await asyncio.gather(*tasks, return_exceptions=True)
        if self._transport is not None:
            self._transport.close()
            await self._closed_fut

    # ------------------------------------------------------------------------------ sending

    def _next_seq(self) -> int:
        self._seq += 1
        if self._seq > _U32:
            # seq never wraps (receivers compare it as a plain integer): start a new boot.
            self.boot_id = max(self.boot_id + 1, new_boot_id())
            self._seq = 1
            self._log.info("seq_exhausted_new_boot", boot_id=self.boot_id)
        return self._seq

    def _encode(self, message: Message, txn_id: int) -> bytes:
        # every argument is the endpoint's own or was checked where it came in (request() checks
        # the message, a reply's type is checked by _answer): only the size can still be wrong
        return encode_trusted(
            message,
            role=self.role,
            boot_id=self.boot_id,
            seq=self._next_seq(),
            txn_id=txn_id,
            key=self._key,
        )

    def _send_raw(self, data: bytes, addr: Addr) -> None:
        if self._closed or self._transport is None:
            return
        try:
            self._transport.sendto(data, addr)
        except OSError as exc:
            self.counters["send_errors"] += 1
            self._log.warning("send_failed", addr=addr, error=str(exc))
            return
        self.counters["datagrams_out"] += 1

    # ------------------------------------------------------------------------------ timers

    def _cancel_timer(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
        self._timer = None
        self._timer_when = None

    def _arm_timer(self) -> None:
        """Make sure the timer fires no later than the earliest pending timeout.

        The timer is moved only when a deadline comes earlier than it: a timer that fires with
        nothing due (its request was answered) just re-arms for what is pending then. One timer
        per RTO instead of a call_at and a cancel per request, which at thousands of requests a
        second was a measurable part of a daemon's time.
        """
        if self._closed:
            return
        when = self._table.next_timeout()
        if when is None:
            return
        if self._timer_when is not None and self._timer_when <= when:
            return
        self._cancel_timer()
        self._timer_when = when
        self._timer = self._loop.call_at(when, self._on_timer, when)

    def _on_timer(self, when: float) -> None:
        self._timer = None
        self._timer_when = None
        # asyncio may run a timer up to one clock resolution early: treat it as on time.
        self._run_timers(max(self._loop.time(), when))

    def _run_timers(self, now: float) -> None:
        actions = self._table.handle_timeout(now)
        for tx in actions.send:
            addr, _, _ = tx.context
            if tx.tries > 1:
                self.counters["retransmissions"] += 1
            self._send_raw(tx.datagram_factory(), addr)
        for tx in actions.silent:
            self.counters["silences"] += 1
            on_silent = tx.context[2]
            if on_silent is not None:
                try:
                    on_silent(now - tx.started_at)
                except Exception:
                    self._log.exception("on_silent_failed", txn_id=tx.txn_id)
        for tx in actions.failed:
            addr, fut, _ = tx.context
            self.counters["timeouts"] += 1
            if not fut.done():
                fut.set_exception(PeerTimeout(addr, tx.request_type, tx.failure or ""))
        self._arm_timer()

    # ------------------------------------------------------------------------------ receiving

    def _on_datagram(self, data: bytes, addr: Addr) -> None:
        if self._closed:
            return
        c = self.counters
        c["datagrams_in"] += 1
        if self._raw and self._key is None and self.on_peer_datagram is None and self._serve_raw(data):
            return
        try:
            dg = decode(data, key=self._key, require_auth=self._require_auth)
        except AuthenticationError as exc:
            c["unauthenticated"] += 1
            self._log.debug("drop_unauthenticated", source=addr, reason=str(exc))
            return
        except ProtocolError as exc:
            c["malformed"] += 1
            self._log.debug("drop_malformed", source=addr, reason=str(exc))
            return
        role = dg.sender_role
        if role is self.role and dg.boot_id == self.boot_id:
            # One of our own datagrams reflected back at us.
            c["replayed"] += 1
            return
        if dg.authenticated:
            verdict = self._replay.accept(role, dg.boot_id, dg.seq)
            if not verdict.accepted:
                c["replayed"] += 1
                self._log.debug("drop_replayed", source=addr, verdict=verdict.value)
                return
        if self.peer_boot_ids.get(role) != dg.boot_id:
            self._track_boot(dg)
        if dg.msg_type in _REQUEST_TYPES:
            self._on_request(dg, addr)
        else:
            self._on_reply(dg)
        if self.on_peer_datagram is not None:  # after serving: bookkeeping, not on the trial's path
            try:
                self.on_peer_datagram(dg)
            except Exception:
                self._log.exception("on_peer_datagram_failed", peer=role.name)

    def _serve_raw(self, data: bytes) -> bool:
        """Serve ``data`` through its :meth:`serve_raw` handler if it may be (True if served)."""
        if len(data) < HEADER_SIZE or data[3] not in self._raw:
            return False  # no raw handler for this type: decode checks the header once, not twice
        peek = peek_plain(data)
        if peek is None:
            return False
        msg_type, role, boot_id, txn_id, payload = peek
        entry = self._raw[msg_type]
        if self.peer_boot_ids.get(role) != boot_id or role is self.role:
            return False  # not served so; a new peer boot (the general path tracks it); a reflection
        reply_addr = self._reply_address.get(role) if self._reply_address is not None else None
        key = (int(role), boot_id, txn_id)
        if reply_addr is None or key in self._cache:
            return False  # counted there; a duplicate is answered there, from the cache
        mtype, handler = entry
        try:
            out = handler(role, payload)
        except ProtocolError:
            return False  # the payload does not decode: the general path decodes it again, counts it
        except Exception as exc:
            reply: Any = self._handler_failed(mtype, role, exc)
        else:
            if out is None:
                return False
            reply = _RawReply(*out)
        self._answer(mtype, txn_id, reply, reply_addr, key)
        return True

    def _track_boot(self, dg: Datagram) -> None:
        role = dg.sender_role
        previous = self.peer_boot_ids.get(role)
        if previous is not None and dg.boot_id <= previous:
            return
        self.peer_boot_ids[role] = dg.boot_id
        if previous is None:
            return
        self.counters["peer_restarts"] += 1
        self._cache.forget_before(int(role), dg.boot_id)
        self._log.info("peer_restarted", peer=role.name, boot_id=dg.boot_id)
        if self.on_peer_restart is None:
            return
        try:
            result = self.on_peer_restart(role, dg.boot_id)
            if inspect.isawaitable(result):
                self._spawn(result)
        except Exception:
            self._log.exception("on_peer_restart_failed", peer=role.name)

    def _on_reply(self, dg: Datagram) -> None:
        tx = self._table.handle_reply(dg)
        if tx is None:
            self.counters["late_replies"] = self._table.counters["late_replies"]
            self.counters["unmatched_replies"] = self._table.counters["unmatched_replies"]
            return
        fut = tx.context[1]
        if not fut.done():
            fut.set_result(dg)  # runs the requester on (see _ReplyWaiter): keep this last

    def _on_request(self, dg: Datagram, addr: Addr) -> None:
        c = self.counters
        if self._reply_address is None or self._handler is None:
            c["unhandled"] += 1
            return
        reply_addr = self._reply_address.get(dg.sender_role)
        if reply_addr is None:
            c["dropped_unknown_peer"] += 1
            self._log.debug("drop_unknown_peer", peer=dg.sender_role.name, source=addr)
            return
        key = (int(dg.sender_role), dg.boot_id, dg.txn_id)
        lookup = self._cache.begin(key)
        if lookup.status is CacheStatus.DONE:
            c["duplicates"] += 1
            self._send_raw(self._encode(lookup.reply, dg.txn_id), reply_addr)
            return
        if lookup.status is CacheStatus.IN_PROGRESS:
            c["duplicates"] += 1
            return
        # The handler runs at once, inside this callback, up to its first real suspension: a
        # handler that never waits (the emulator's) is answered here without a task or another
        # turn of the event loop; one that waits for a reply of its own (the controller's, for
        # the RIS) resumes when that reply is read (_InlineHandler); anything else continues in
        # a task from where it stopped. Python 3.12's eager tasks start handlers the same way.
        try:
            if dg.msg_type is MsgType.HELLO:
                result: Any = HelloReply()
            else:
                result = self._handler(dg, addr)
            if result is None or isinstance(result, Message):
                pass  # answered synchronously (the common case first: isawaitable is slow)
            elif isinstance(result, _CoroutineType):  # inspect.iscoroutine without its call
                _InlineHandler(self, result, dg, reply_addr, key).step()
                return
            elif inspect.isawaitable(result):
                self._spawn(self._serve_rest(result, _NOT_STEPPED, dg, reply_addr, key))
                return
        except Exception as exc:
            result = self._handler_failed(dg.msg_type, dg.sender_role, exc)
        self._answer(dg.msg_type, dg.txn_id, result, reply_addr, key)

    def _finish_handler(self, dg: Datagram, reply_addr: Addr, key: tuple[int, int, int],
                        stop: BaseException | None, reply: Any = None) -> None:
        """A handler coroutine ended: with ``reply``, or by raising ``stop`` (called from the
        except block that caught it, so a failure is logged with its traceback)."""
        if stop is None:
            self._answer(dg.msg_type, dg.txn_id, reply, reply_addr, key)
        elif isinstance(stop, Exception):
            reply = self._handler_failed(dg.msg_type, dg.sender_role, stop)
            self._answer(dg.msg_type, dg.txn_id, reply, reply_addr, key)
        else:  # cancelled (the endpoint closed) or worse: nothing to answer
            self._cache.abandon(key)

    def _spawn(self, coro: Awaitable[Any]) -> None:
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def _handler_failed(self, request_type: MsgType, peer: Role, exc: Exception) -> Message:
        self.counters["handler_errors"] += 1
        # called from the except block that caught ``exc``: .exception() logs its traceback
        self._log.exception("handler_failed", msg_type=request_type.name, peer=peer.name)
        return Nack(NackCode.INTERNAL, f"{type(exc).__name__}: {exc}")

    async def _serve_rest(
        self, awaitable: Any, waiting_on: Any, dg: Datagram, reply_addr: Addr, key: tuple[int, int, int]
    ) -> None:
        """The rest of a handler that suspended (``waiting_on``: what its coroutine yielded)."""
        try:
            if waiting_on is _NOT_STEPPED:
                reply = await awaitable
            else:
                reply = await _Resumed(awaitable, waiting_on)
        except asyncio.CancelledError:
            self._cache.abandon(key)
            raise
        except Exception as exc:
            reply = self._handler_failed(dg.msg_type, dg.sender_role, exc)
        self._answer(dg.msg_type, dg.txn_id, reply, reply_addr, key)

    def _answer(self, request_type: MsgType, txn_id: int, reply: Any, reply_addr: Addr,
                key: tuple[int, int, int]) -> None:
        if reply is None:
            self._cache.abandon(key)
            return
        if not isinstance(reply, _REPLIES) or reply.MSG_TYPE not in REPLY_TYPES.get(request_type, ()):
            self.counters["handler_errors"] += 1
            self._log.error(
                "handler_bad_reply", msg_type=request_type.name, reply=type(reply).__name__
            )
            reply = Nack(NackCode.INTERNAL, f"bad reply type {type(reply).__name__}")
        try:
            data = self._encode(reply, txn_id)
        except ProtocolError as exc:
            self.counters["handler_errors"] += 1
            self._log.error("reply_unencodable", msg_type=request_type.name, error=str(exc))
            reply = Nack(NackCode.INTERNAL, "reply could not be encoded")
            data = self._encode(reply, txn_id)
        self._send_raw(data, reply_addr)  # first: the peer is waiting for it
        self._cache.complete(key, reply)


class _RawReply:
    """A reply given as its payload bytes (:meth:`UdpEndpoint.serve_raw`): all the encoder needs
    of a message, and what the reply cache keeps to answer a retransmission."""

    __slots__ = ("MSG_TYPE", "_payload")

    def __init__(self, msg_type: int, payload: bytes) -> None:
        self.MSG_TYPE = msg_type
        self._payload = payload

    def encode_payload(self) -> bytes:
        return self._payload


_REPLIES = (Message, _RawReply)
_NOT_STEPPED = object()
_CoroutineType = types.CoroutineType  # what an `async def` handler returns
_REQUEST_TYPES = frozenset(t for t in MsgType if t.is_request)
_REQUEST_CLASSES = frozenset(MESSAGE_CLASSES[t] for t in _REQUEST_TYPES)  # a type check per request


class _InlineHandler:
    """Drives a handler coroutine without a task while it waits only on reply waiters.

    The controller's handler sends a request to the RIS and waits for its reply: driven by
    hand, it resumes inside the datagram callback that reads the reply and answers there, with
    no task to create, schedule and clean up (two loop iterations per trial). If the coroutine
    waits on anything else (a lock held by another request, a sleep, a device's I/O), it is
    handed to a task from where it stopped. Cancelled by :meth:`UdpEndpoint.close`.
    """

    __slots__ = ("_ep", "_coro", "_dg", "_reply_addr", "_key", "_done")

    def __init__(self, ep: UdpEndpoint, coro: Any, dg: Datagram, reply_addr: Addr,
                 key: tuple[int, int, int]) -> None:
        self._ep, self._coro, self._dg, self._reply_addr, self._key = ep, coro, dg, reply_addr, key
        self._done = False

    def step(self, exc: BaseException | None = None) -> None:
        if self._done:  # e.g. a wakeup that was deferred past a cancellation
            return
        ep = self._ep
        try:
            yielded = self._coro.send(None) if exc is None else self._coro.throw(exc)
        except StopIteration as stop:
            self._done = True
            ep._inline.discard(self)
            ep._finish_handler(self._dg, self._reply_addr, self._key, None, stop.value)
            return
        except BaseException as error:  # noqa: BLE001 - reported as the handler's failure
            self._done = True
            ep._inline.discard(self)
            ep._finish_handler(self._dg, self._reply_addr, self._key, error)
            if not isinstance(error, (Exception, asyncio.CancelledError)):
                raise
            return
        if type(yielded) is _ReplyWaiter and not ep._closed:
            yielded._asyncio_future_blocking = False
            ep._inline.add(self)
            yielded.add_done_callback(self._wakeup)
        else:
            self._done = True  # the task drives it from now on
            ep._inline.discard(self)
            ep._spawn(ep._serve_rest(self._coro, yielded, self._dg, self._reply_addr, self._key))

    def _wakeup(self, waiter: _ReplyWaiter) -> None:
        # the coroutine is suspended in the waiter's __await__, which reads the result itself
        self.step()

    def cancel(self) -> None:
        self.step(asyncio.CancelledError())


class _Resumed:
    """Awaitable that continues a coroutine already stepped once, which yielded ``waiting_on``.

    A task awaiting this first waits on ``waiting_on`` (the future the coroutine is suspended
    on), then drives the coroutine on: values and exceptions (a cancellation) go through to it.
    """

    __slots__ = ("_coro", "_waiting_on")

    def __init__(self, coro: Any, waiting_on: Any) -> None:
        self._coro = coro
        self._waiting_on = waiting_on

    def __await__(self):
        coro, yielded = self._coro, self._waiting_on
        self._waiting_on = None
        while True:
            try:
                sent = yield yielded
            except GeneratorExit:
                coro.close()
                raise
            except BaseException as exc:  # noqa: BLE001 - thrown in by the task: pass it on
                try:
                    yielded = coro.throw(exc)
                except StopIteration as stop:
                    return stop.value
            else:
                try:
                    yielded = coro.send(sent)
                except StopIteration as stop:
                    return stop.value
