"""A non-blocking UDP socket as both asyncio shells use it (:mod:`ris_core.shell.interpreter` for
the daemons' nodes, :mod:`ris_core.shell.udp` for the tools): a burst of reads per wake-up, and
sends that never raise (a full buffer or an unreachable peer is a counted loss that the
retransmissions recover)."""

from __future__ import annotations

import asyncio
import socket
from collections.abc import Callable, Iterable

from ris_core.net.protocol import MAX_DATAGRAM

__all__ = ["RECEIVE_SIZE", "BURST", "bind_socket", "read_burst", "send_all", "close_shell"]

RECEIVE_SIZE = MAX_DATAGRAM + 1  # one byte more than any valid datagram: a longer one is seen, and dropped
BURST = 64  # datagrams read per wake-up at most, so one busy socket never starves the loop


def read_burst(sock, deliver: Callable[[bytes, tuple, float], None], now: float) -> int:
    """Read up to :data:`BURST` datagrams, each to ``deliver(data, addr, now)``; the receive errors."""
    errors = 0
    for _ in range(BURST):
        try:
            data, addr = sock.recvfrom(RECEIVE_SIZE)
        except (BlockingIOError, InterruptedError):
            break
        except OSError:  # e.g. ICMP port unreachable after a send to a peer that is down
            errors += 1
            continue
        deliver(data, addr, now)
    return errors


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


async def bind_socket(host: str, port: int) -> socket.socket:
    """A non-blocking UDP socket bound to ``host:port`` (0: ephemeral); ``OSError`` propagates."""
    infos = await asyncio.get_running_loop().getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    family, _, proto, _, sockaddr = infos[0]
    sock = socket.socket(family, socket.SOCK_DGRAM, proto)
    try:
        sock.setblocking(False)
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
