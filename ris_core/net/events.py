"""The events an :class:`~ris_core.net.endpoint.EndpointCore` reports (``next_event()``), in a
module of their own so the core stays readable; import them from :mod:`ris_core.net.endpoint`."""

from __future__ import annotations

from dataclasses import dataclass

from ris_core.net.protocol import Message, MsgType, Role

__all__ = [
    "Addr", "Peer", "RequestReceived", "ReplyReceived", "RequestAcknowledged", "VersionMismatch", "FailureReason",
    "RequestFailed", "PeerSilent", "PeerRestarted", "PeerLost", "DatagramDropped", "NotificationReceived",
]

Addr = tuple[str, int]
Peer = tuple[Role, int]  # (role, instance)


@dataclass(slots=True, eq=False)
class RequestReceived:
    """A new request (not a retransmission) to serve: answer it with
    :meth:`EndpointCore.send_reply` (now or later), or :meth:`EndpointCore.decline` it."""

    peer_role: Role
    boot_id: int
    txn_id: int
    message: Message
    authenticated: bool
    addr: Addr  # the source address: for logs only, never for replies
    received_at: float  # when it arrived: a reply tells the requester how long it was held
    instance: int = 0

    @property
    def peer(self) -> Peer:
        return (self.peer_role, self.instance)

    @property
    def key(self) -> tuple[Peer, int, int]:
        return ((self.peer_role, self.instance), self.boot_id, self.txn_id)


@dataclass(slots=True)
class ReplyReceived:
    txn_id: int
    peer_role: Role
    boot_id: int
    message: Message
    rtt_s: float  # from the first transmission to this reply
    hold_s: float = 0.0  # how long the peer says it held the request (within rtt_s)
    instance: int = 0


@dataclass(slots=True)
class RequestAcknowledged:
    """The server is serving request ``txn_id`` (first Ack only); it is not resent meanwhile.
    ``expected_s``: the service time it announced, from its receipt of the request (None: unknown)."""

    txn_id: int
    request_type: MsgType
    expected_s: float | None
    waited_s: float  # since the request was first sent


@dataclass(slots=True)
class VersionMismatch:
    """A peer speaks another protocol version (once per source address); ``detail`` is one line
    for the log: "peer speaks protocol v2, this is v3"."""

    addr: Addr
    version: int
    detail: str


class FailureReason:
    """Why a request failed (:class:`RequestFailed`)."""

    TRIES = "tries"  # every try went unanswered
    TIMEOUT = "timeout"  # the request's overall timeout passed
    CLOSED = "closed"  # the endpoint was closed
    LOST = "lost"  # the peer left the shared virtual clock's run (dead): nothing will answer


@dataclass(slots=True)
class RequestFailed:
    txn_id: int
    request_type: MsgType
    reason: str
    detail: str


@dataclass(slots=True)
class PeerSilent:
    """A persistent request went unanswered for a whole ladder of tries; it goes on."""

    txn_id: int
    request_type: MsgType
    waited_s: float


@dataclass(slots=True)
class PeerRestarted:
    peer_role: Role
    boot_id: int
    instance: int = 0


@dataclass(slots=True)
class PeerLost:
    """A UE left the run for good (the shared virtual clock's LOST turn, ris_core/node/vclock.py):
    given by that link, not the endpoint, which cannot tell a dead peer from a quiet one."""

    peer_role: Role
    instance: int


@dataclass(slots=True)
class DatagramDropped:
    """A datagram acted on nothing; ``reason`` is the counter it went to (for debug logs)."""

    reason: str
    addr: Addr
    detail: str = ""


@dataclass(slots=True)
class NotificationReceived:
    peer_role: Role
    boot_id: int
    message: Message
    instance: int = 0
