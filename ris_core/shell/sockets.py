"""A non-blocking UDP socket as both asyncio shells use it (:mod:`ris_core.shell.interpreter` for
the daemons' nodes, :mod:`ris_core.shell.udp` for the tools): a read per wake-up, and
sends that never raise (a full buffer or an unreachable peer is a counted loss that the
retransmissions recover)."""

from __future__ import annotations

import asyncio
import socket
from collections.abc import Callable, Iterable

from ris_core.net.protocol import MAX_DATAGRAM

__all__ = ["RECEIVE_SIZE", "bind_socket", "read_datagram", "send_all", "close_shell"]

RECEIVE_SIZE = MAX_DATAGRAM + 1  # one byte more than any valid datagram: a longer one is seen, and dropped


def read_datagram(sock, deliver: Callable[[bytes, tuple, float], None], now: float) -> int:
    """Read one datagram to ``deliver(data, addr, now)``; the receive errors (0 or 1).

    One read per wake-up, as asyncio's datagram transport does: the reader is level-triggered, so
    a socket with more queued is read again on the loop's next turn (after the timers and the
    other callbacks due: a busy socket never starves them). The loop is stop-and-wait, so after a
    datagram the socket is nearly always empty, and reading on until it says so cost a failed
    ``recvfrom`` and its exception per datagram (measured: 9 % of the loop's CPU per trial)."""
    try:
        data, addr = sock.recvfrom(RECEIVE_SIZE)
    except (BlockingIOError, InterruptedError):
        return 0
    except OSError:  # e.g. ICMP port unreachable after a send to a peer that is down
        return 1
    deliver(data, addr, now)
    return 0


def send_all(sock, datagrams: Iterable[tuple[bytes, tuple]], log) -> int:
    """Send each ``(data, addr)``; the send errors (a failure other than a full buffer is logged)."""
    errors = 0
    for data, addr in datagrams:
        try:
            sock.sendto(data, addr)
        except (BlockingIOError, InterruptedError):
            errors += 1  # the socket buffer is full: as good as lost, retries handle it
        except OSError as exc:
            errors += 1
            log.warning("send_failed", addr=addr, error=str(exc))
    return errors


async def bind_socket(host: str, port: int, *, receive_buffer_bytes: int | None = None) -> socket.socket:
    """A non-blocking UDP socket bound to ``host:port`` (0: ephemeral); ``OSError`` propagates.
    ``receive_buffer_bytes``: SO_RCVBUF asked for (the kernel caps it at net.core.rmem_max)."""
    infos = await asyncio.get_running_loop().getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    family, _, proto, _, sockaddr = infos[0]
    sock = socket.socket(family, socket.SOCK_DGRAM, proto)
    try:
        sock.setblocking(False)
        if receive_buffer_bytes is not None:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, receive_buffer_bytes)
        sock.bind(sockaddr)
    except OSError:
        sock.close()
        raise
    return sock


async def close_shell(loop, sock, tasks) -> None:
    """The end of a shell: cancel its running ``tasks`` (and wait for them), stop reading ``sock``
    and close it."""
    pending = list(tasks)
    for task in pending:
        task.cancel()
    if pending:
        await asyncio.gather(*pending, return_exceptions=True)
    if sock is not None:
        loop.remove_reader(sock.fileno())
        sock.close()
