"""A daemon as one sans-IO node: its endpoint, its core, its timers; events in, commands out.

Every daemon (and ``simulate``, ``netsim`` and ``bench``, which drive the same nodes) is a
:class:`Node` driven the way aioquic drives a QUIC connection, with ``now`` passed in:

- ``receive_datagram(data, addr, now)``: a datagram read from the socket;
- ``handle_timer(now)`` once ``get_timer()`` is due: retransmissions and the node's own timers
  (a UE watchdog, a hold tick, a reply due when modelled hardware is done, telemetry);
- ``complete(command_id, result, now)`` / ``fail(command_id, error, now)``: what a device did
  with a command;
- ``datagrams_to_send(now)``: the ``(bytes, addr)`` pairs to transmit;
- ``next_command()``: what the shell must do (show states on a RIS, read a sensor, move a
  table, write records, stop), as frozen :mod:`ris_core.node.commands`, in order.

A node talks to its peers through its *link*: an :class:`~ris_core.net.endpoint.EndpointCore`
in the daemons (bytes on the wire) and in ``netsim`` (a faulty virtual network), or a
:class:`~ris_core.node.local.LocalLink` in ``simulate`` (the same events, carrying message
objects between nodes in one process: no codec, no loss). Either way a request is served once,
by the node's ``on_request``.

Inside a node, the step after an exchange is a continuation: :meth:`Node.request` and
:meth:`Node.command` take ``then(result, error, now)``, called once with the reply (or the
device's result) or with the failure. A node never blocks and never awaits.
"""

from __future__ import annotations

import heapq
import itertools
from collections import deque
from collections.abc import Callable
from typing import Any

from ris_core.errors import DeviceError
from ris_core.net.endpoint import (
    DatagramDropped, NotificationReceived, VersionMismatch, PeerRestarted, PeerSilent, ReplyReceived, RequestFailed, RequestReceived,
)
from ris_core.net.events import PeerLost
from ris_core.net.protocol import Message, Role
from ris_core.node.commands import Log

__all__ = ["Node", "Then"]

Then = Callable[[Any, "BaseException | None", float], None]  # (result, error, now)


class Node:
    """The base of the three daemons' nodes (see the module docstring).

    Subclasses implement :meth:`on_request` (a request to serve: answer with
    ``self.link.send_reply`` now or later, or ``decline``), and may override
    :meth:`on_peer_restarted` and :meth:`on_notification`."""

    role: Role

    def __init__(self, link) -> None:
        self.link = link
        self._commands: deque = deque()
        self._awaiting: dict[int, Then] = {}  # command id -> its continuation
        self._replies: dict[int, tuple[Then, Callable[[float], None] | None]] = {}  # txn id -> continuation
        self._timers: list = []  # heap of (when, order, name)
        self._timer_calls: dict[str, tuple[float, Callable[[float], None]]] = {}
        self._order = itertools.count()
        self._ids = itertools.count(1)
        self.stopped: tuple[int, BaseException | None] | None = None

    # --- inputs ---------------------------------------------------------------------------------

    def receive_datagram(self, data: bytes, addr, now: float) -> None:
        self.link.receive_datagram(data, addr, now)
        self.process(now)

    def handle_timer(self, now: float) -> None:
        link_timer = self.link.get_timer()
        if link_timer is not None and link_timer <= now:
            self.link.handle_timer(now)
        timers, calls = self._timers, self._timer_calls
        while timers and timers[0][0] <= now:
            when, _, name = heapq.heappop(timers)
            entry = calls.get(name)
            if entry is None or entry[0] != when:
                continue  # cancelled or moved since
            del calls[name]
            entry[1](now)
        self.process(now)

    def complete(self, command_id: int, result: Any, now: float) -> None:
        then = self._awaiting.pop(command_id, None)
        if then is not None:
            then(result, None, now)
        self.process(now)

    def fail(self, command_id: int, error: BaseException, now: float) -> None:
        then = self._awaiting.pop(command_id, None)
        if then is not None:
            then(None, error, now)
        self.process(now)

    # --- outputs --------------------------------------------------------------------------------

    def get_timer(self) -> float | None:
        link_timer = self.link.get_timer()
        timers = self._timers
        while timers and self._timer_calls.get(timers[0][2], (None,))[0] != timers[0][0]:
            heapq.heappop(timers)  # a cancelled or moved timer's stale entry
        own = timers[0][0] if timers else None
        if link_timer is None:
            return own
        return link_timer if own is None or link_timer < own else own

    def datagrams_to_send(self, now: float | None = None) -> list:
        return self.link.datagrams_to_send(now)

    def next_command(self):
        return self._commands.popleft() if self._commands else None

    # --- for subclasses -------------------------------------------------------------------------

    def process(self, now: float) -> None:
        """Act on every event the link has for this node."""
        link = self.link
        while (ev := link.next_event()) is not None:
            kind = type(ev)
            if kind is ReplyReceived:
                entry = self._replies.pop(ev.txn_id, None)
                if entry is not None:
                    entry[0](ev, None, now)
            elif kind is RequestReceived:
                self.on_request(ev, now)
            elif kind is RequestFailed:
                entry = self._replies.pop(ev.txn_id, None)
                if entry is not None:
                    entry[0](None, ev, now)
            elif kind is PeerSilent:
                entry = self._replies.get(ev.txn_id)
                if entry is not None and entry[1] is not None:
                    entry[1](ev.waited_s)
            elif kind is PeerRestarted:
                self.on_peer_restarted(ev.peer_role, ev.boot_id, now)
            elif kind is PeerLost:
                self.on_peer_lost(ev.peer_role, ev.instance, now)
            elif kind is NotificationReceived:
                self.on_notification(ev, now)
            elif kind is VersionMismatch:  # once per source address: one line naming both versions
                self._commands.append(Log("warning", "wrong_version", {"detail": ev.detail}))
            elif kind is DatagramDropped:  # counted by the link; said only at debug level
                self._commands.append(Log("debug", "drop", {"reason": ev.reason, "source": ev.addr,
                                                            "detail": ev.detail}))

    def request(self, addr, message: Message, now: float, then: Then, *, peer_role: Role | None = None,
                persist: bool = False, timeout_s: float | None = None, max_tries: int | None = None,
                on_silent: Callable[[float], None] | None = None) -> int:
        """Send a request; ``then(ReplyReceived, None, now)`` or ``then(None, RequestFailed, now)``."""
        txn = self.link.send_request(addr, message, now, peer_role=peer_role, persist=persist, timeout_s=timeout_s,
                                     max_tries=max_tries)
        self._replies[txn] = (then, on_silent)
        return txn

    def cancel_request(self, txn_id: int) -> None:
        self._replies.pop(txn_id, None)
        self.link.cancel_request(txn_id)

    def command(self, make: Callable[[int], Any], then: Then | None = None) -> int:
        """Queue the command ``make(id)`` for the shell; ``then`` gets its completion."""
        cid = next(self._ids)
        self._commands.append(make(cid))
        if then is not None:
            self._awaiting[cid] = then
        return cid

    def emit(self, command) -> None:
        """Queue a command that needs no completion (a record, a log line)."""
        self._commands.append(command)

    def set_timer(self, name: str, when: float, call: Callable[[float], None]) -> None:
        """Call ``call(now)`` at ``when`` (replacing the timer of that name)."""
        self._timer_calls[name] = (when, call)
        heapq.heappush(self._timers, (when, next(self._order), name))

    def cancel_timer(self, name: str) -> None:
        self._timer_calls.pop(name, None)

    def timer_at(self, name: str) -> float | None:
        entry = self._timer_calls.get(name)
        return None if entry is None else entry[0]

    def stop(self, code: int = 0, error: BaseException | None = None) -> None:
        """Ask the shell to stop the daemon (``error`` is raised there: one line, its exit status)."""
        if self.stopped is None:
            self.stopped = (code, error)

    # --- hooks ----------------------------------------------------------------------------------

    def on_request(self, request: RequestReceived, now: float) -> None:  # pragma: no cover - abstract
        self.link.decline(request)

    def on_peer_restarted(self, role: Role, boot_id: int, now: float) -> None:
        pass

    def on_notification(self, event: NotificationReceived, now: float) -> None:
        pass

    def on_peer_lost(self, role: Role, instance: int, now: float) -> None:
        pass


def device_error(exc: BaseException) -> DeviceError:
    return exc if isinstance(exc, DeviceError) else DeviceError(f"{type(exc).__name__}: {exc}")
