"""The emulated devices as a node sees them: requests to ``channel-emulator`` over the node's own link.

When a daemon's driver is of type ``emulator`` (``drivers.ris.type``, ``drivers.power_sensor.type``,
``drivers.positioner.type``), the device *is* a peer: an ``Apply``, ``Measure`` or ``Move``
request through the node's endpoint, not a command for the shell. :class:`EmulatorDevice` asks
it the way every emulated driver must:

- as one transaction however long the emulator is silent (persistent, until
  ``network.peer_timeout_s``), so a retransmission it has already served is answered from its
  reply cache and never executed twice; a warning names its address while it is silent;
- a ``Nack(BUSY)`` (a restarted emulator whose RIS the controller has not configured again yet)
  is asked again after a backoff (``rto_s``, doubling to 1 s) until the same deadline;
- any other answer than the one asked for is a :class:`~ris_core.errors.DeviceError`, one line
  naming the emulator's address and the request.
"""

from __future__ import annotations

from collections.abc import Callable

from ris_core.errors import DeviceError, WrongExperiment
from ris_core.net.protocol import Nack, NackCode, Role
from ris_core.node.commands import Log

__all__ = ["EmulatorDevice"]


class EmulatorDevice:
    """The channel emulator at ``addr``, asked by ``node`` (see the module docstring)."""

    def __init__(self, node, addr, *, peer_timeout_s: float, rto_s: float) -> None:
        self.node = node
        self.addr = tuple(addr)
        self.peer_timeout_s = peer_timeout_s
        self.rto_s = rto_s
        self._silent: dict[str, Callable[[float], None]] = {}
        self._asks = 0

    @property
    def where(self) -> str:
        return f"{self.addr[0]}:{self.addr[1]}"

    def ask(self, message, reply_type, now: float, then, *, deadline: float | None = None,
            busy_wait_s: float | None = None) -> None:
        """Send ``message``; ``then(reply, None, now)`` with a ``reply_type`` reply, else
        ``then(None, DeviceError, now)``."""
        deadline = now + self.peer_timeout_s if deadline is None else deadline
        busy_wait_s = self.rto_s if busy_wait_s is None else busy_wait_s
        name = type(message).__name__

        def replied(ev, failure, t: float) -> None:
            if failure is not None:
                then(None, DeviceError(f"channel-emulator at {self.where} did not answer for "
                                       f"{self.peer_timeout_s:g} s"), t)
                return
            msg = ev.message
            if type(msg) is reply_type:
                then(msg, None, t)
                return
            if isinstance(msg, Nack) and msg.code == NackCode.BUSY and t < deadline:
                self.node.emit(Log("info", "peer_busy", {"request": name, "reason": msg.text}))
                self._asks += 1
                self.node.set_timer(f"busy {self._asks}", t + min(busy_wait_s, max(deadline - t, 0.0)),
                                    lambda t2: self.ask(message, reply_type, t2, then, deadline=deadline,
                                                        busy_wait_s=min(busy_wait_s * 2.0, 1.0)))
                return
            if isinstance(msg, Nack) and msg.code == NackCode.WRONG_EXPERIMENT:  # a usage error: exit 2
                then(None, WrongExperiment(f"channel-emulator at {self.where}: {msg.text}"), t)
            elif isinstance(msg, Nack):
                then(None, DeviceError(f"channel-emulator at {self.where} refused {name}: {msg.text}"), t)
            else:
                then(None, DeviceError(f"channel-emulator answered {type(msg).__name__} to {name}"), t)

        self.node.request(self.addr, message, now, replied, peer_role=Role.EMULATOR, persist=True,
                          timeout_s=max(deadline - now, 1e-3), on_silent=self._silent_logger(name))

    def _silent_logger(self, name: str) -> Callable[[float], None]:
        log = self._silent.get(name)
        if log is None:
            def log(waited_s: float) -> None:
                self.node.emit(Log("warning", "peer_silent", {"peer": self.where, "request": name,
                                                             "waited_s": round(waited_s, 1), "retrying": True}))

            self._silent[name] = log
        return log
