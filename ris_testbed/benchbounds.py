"""Bounds of the loop, measured: the same processes and hops as the loop, with parts of its code.

Between the floor (bare UDP) and the loop (the three daemons), ``ris-testbed bench`` runs five
bounds, each as three processes exchanging the six datagrams of a trial on 127.0.0.1:

- ``struct``: every hop unpacks what it receives and packs the next datagram with the codec's
  own struct layouts, fused header and payload, and no objects: the wire format's own cost;
- ``codec``: every hop decodes what it receives with the real codec and builds and encodes the
  real next message, with fixed contents (no core decides anything);
- ``cores``: as ``codec``, and every hop also runs what the daemons run for it: the controller
  core (Algorithm 1), the UE core over the same scan as the loop, and the emulator's request
  handler (channel and sounder).
- ``lean``: the cores as in ``cores``, the trial's six messages packed and unpacked as in
  ``struct``: what the loop would cost with the present cores and a codec as cheap as struct.
- ``txn``: ``lean`` with the real transaction and reply-cache cores of ``ris_core.transaction``
  on every request and reply: the least a lean hot path must add for a trial to survive a lost
  or duplicated datagram.

None has the rest of the endpoint (Datagrams, reply waiters, tasks, replay window, counters) or
the daemons' glue (drivers, counters, logging, trace files). So ``codec - struct`` is what the
codec's objects and checks cost, ``cores - codec`` and ``lean - struct`` what the cores cost,
``txn - lean`` what the transactions cost and ``loop - cores`` what the endpoint and the glue
cost, in live processes and with caches as cold as the loop's, which a profile of one process
cannot show. Only ``txn`` retransmits (one datagram in flight on loopback is not lost); a run of
the others that loses one fails after its timeout instead of reporting a figure.

This module imports only the standard library and numpy at the top, like ``bench``.
"""

from __future__ import annotations

import asyncio
import json
import signal
import time
from typing import Any

import numpy as np

__all__ = ["LEVELS", "bench_bound", "bound_node_main"]

LEVELS = ("struct", "codec", "cores", "lean", "txn")
_BOOT = "import sys; from ris_testbed.benchbounds import bound_node_main; sys.exit(bound_node_main(sys.argv[1:]))"
_FIXED_LABEL = "G1_10"  # the fixed TrialReady label: the floor's size (bench.datagram_sizes)
_BOOT_ID = 1  # every node's: nothing restarts in a bound


def _node_roles() -> dict[str, Any]:
    """The protocol role of each node (imported here: the module's top imports no ris_core)."""
    from ris_core.protocol import Role

    return {"ris": Role.EMULATOR, "ctl": Role.CONTROLLER, "ue": Role.UE}


class _TrialTimes:
    """Per-trial latency as ``bench.trial_latencies`` takes it: from the request whose reply is
    TrialReady until the Readings of the Measure that follows."""

    def __init__(self) -> None:
        self.latency_ns: list[int] = []
        self._asked = self._started = self._first = self._last = 0

    @property
    def span_ns(self) -> int:
        return self._last - self._first

    def asked(self) -> None:
        """A Trigger or Feedback goes out now."""
        self._asked = time.perf_counter_ns()

    def trial_ready(self) -> None:
        self._started = self._asked

    def readings(self) -> int:
        """Readings came: the trial ends if one was running. Returns the trials so far."""
        if self._started:
            now = time.perf_counter_ns()
            self.latency_ns.append(now - self._started)
            self._first = self._first or self._started
            self._last, self._started = now, 0
        return len(self.latency_ns)


class _Wire:
    """Encode a message as ``role`` and send it to a node (no transaction: the bounds need none)."""

    def __init__(self, transport: asyncio.DatagramTransport, addr: dict[str, tuple[str, int]], role: Any) -> None:
        from ris_core.protocol import encode

        self._encode = encode
        self._sendto = transport.sendto
        self._addr = addr
        self._role = role
        self._seq = 0
        self._txn = 0

    def next_txn(self) -> int:
        self._txn += 1
        return self._txn

    def request(self, message: Any, to: str) -> None:
        self.reply(message, self.next_txn(), to)

    def reply(self, message: Any, txn_id: int, to: str) -> None:
        self._sendto(self._encoded(message, txn_id), self._addr[to])

    def _encoded(self, message: Any, txn_id: int) -> bytes:
        self._seq += 1
        return self._encode(message, role=self._role, boot_id=_BOOT_ID, seq=self._seq, txn_id=txn_id)


class _RisNode:
    """The emulated RIS and sounder: the emulator's handler (``cores``) or fixed echoes."""

    def __init__(self, cfg: dict, level: str, wire: _Wire) -> None:
        from channel_emulator.daemon import Emulator
        from ris_core import protocol as p

        self._p = p
        self._emulator = Emulator(cfg) if level == "cores" else None
        self._readings = tuple([-60.0] * cfg["scan"]["repeats"])
        self._wire = wire

    def on_datagram(self, data: bytes, src: Any) -> None:
        p = self._p
        dg = p.decode(data)
        msg = dg.message
        if self._emulator is not None:
            reply = self._emulator.handle(dg, src)
        elif type(msg) is p.Apply:
            reply = p.Applied.echo(msg)
        else:
            reply = p.Readings(msg.position_index, msg.measurement_index, self._readings, -60.0)
        self._wire.reply(reply, dg.txn_id, "ctl" if dg.sender_role is p.Role.CONTROLLER else "ue")


class _CtlNode:
    """The controller: the core's actions carried out as the daemon does (Apply, wait for the
    echo, then the UE's reply), or, for ``codec``, the same two actions made without the core."""

    def __init__(self, cfg: dict, level: str, wire: _Wire) -> None:
        from ris_controller import core as ctl
        from ris_controller.core import build_controller
        from ris_core import protocol as p
        from ris_core.signal_model import layout_from_config

        self._p, self._ctl = p, ctl
        layout = layout_from_config(cfg)
        self._core = build_controller(cfg, layout) if level == "cores" else None
        self._fixed = np.zeros(layout.num_elements, dtype=np.uint8)
        self._wire = wire
        self._pending: list = []
        self._apply = None
        self._config_id = 0
        self._ue_txn = 0
        self.configured = asyncio.get_running_loop().create_future()

    def start(self) -> None:
        if self._core is None:
            self.configured.set_result(None)
        else:
            self._carry_out(self._core.start())

    def _carry_out(self, actions: list) -> None:
        p, ctl = self._p, self._ctl
        while actions:
            act = actions.pop(0)
            kind = type(act)
            if kind is ctl.ApplyConfiguration:
                self._pending = actions  # carried out once the RIS echoed the configuration
                self._config_id = (self._config_id + 1) & 0xFFFFFFFF
                self._send_apply(act.states)
                return
            if kind is ctl.TrialReady:
                self._send_trial_ready(act)
            elif kind is ctl.AdaptationFinished:
                self._wire.reply(p.Finished(act.adaptation[1], act.trials, p.FinishReason(int(act.reason))),
                                 self._ue_txn, "ue")
        if not self.configured.done():
            self.configured.set_result(None)

    def _send_apply(self, states: np.ndarray) -> None:
        states = np.array(states, dtype=np.uint8)  # as the emulator driver: a read-only copy, packed once
        states.setflags(write=False)
        self._apply = self._p.Apply(self._config_id, states, 1)
        self._wire.request(self._apply, "ris")

    def _send_trial_ready(self, act: Any) -> None:
        self._wire.reply(self._p.TrialReady(act.adaptation[1], act.trial, act.label[:32]), self._ue_txn, "ue")

    def on_datagram(self, data: bytes, src: Any) -> None:
        p, ctl = self._p, self._ctl
        dg = p.decode(data)
        msg = dg.message
        kind = type(msg)
        if kind is p.Applied:
            if msg.config_id != self._config_id or msg.packed_states != self._apply.packed_states:
                raise RuntimeError("bound: the RIS echoed another configuration")
            self._carry_out(self._pending)
            return
        self._ue_txn = dg.txn_id
        key = (dg.boot_id, msg.adaptation_id)
        if self._core is None:
            trial = msg.trial % 0xFFFF + 1 if kind is p.Feedback else 1
            self._carry_out([ctl.ApplyConfiguration(0, self._fixed), ctl.TrialReady(key, trial, _FIXED_LABEL)])
        elif kind is p.Feedback:
            self._carry_out(self._core.handle(ctl.Feedback(key, msg.trial, msg.worse, msg.above_threshold)))
        else:
            self._carry_out(self._core.handle(ctl.Trigger(key)))


class _UeNode:
    """The UE: the UE core's scan (``cores``), or ``trials`` trials of fixed bits (``codec``)."""

    def __init__(self, cfg: dict, level: str, wire: _Wire, trials: int) -> None:
        from ris_core import protocol as p
        from ris_core.scan import scan_positions
        from ue_agent import core as ue

        from .bench import LOOP_THRESHOLD_DBM

        self._p, self._ue = p, ue
        self._core = ue.UeCore(scan_positions(cfg), LOOP_THRESHOLD_DBM, cfg["scan"]["repeats"]) \
            if level == "cores" else None
        self._wire = wire
        self._trials = trials
        self._n = cfg["scan"]["repeats"]
        self.done: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self.times = _TrialTimes()

    def start(self) -> None:
        if self._core is None:
            self._ask_controller(self._p.Trigger(1))
        else:
            self._carry_out(self._core.start())

    def _ask_controller(self, message: Any) -> None:
        self.times.asked()
        self._wire.request(message, "ctl")

    def _carry_out(self, actions: list) -> None:
        p, ue = self._p, self._ue
        for act in actions:
            kind = type(act)
            if kind is ue.Measure:
                self._wire.request(p.Measure(act.position_index, act.measurement_index, act.n), "ris")
            elif kind is ue.SendFeedback:
                self._ask_controller(p.Feedback(act.adaptation_id, act.trial, act.worse, act.above_threshold))
            elif kind is ue.SendTrigger:
                self._ask_controller(p.Trigger(act.adaptation_id))
            elif kind is ue.MoveTo:
                self._wire.request(p.Move(act.position_index, tuple(float(v) for v in act.position_m)), "ris")
            elif kind is ue.ScanComplete:
                self._finish()

    def _finish(self, error: Exception | None = None) -> None:
        if not self.done.done():
            if error is None:
                self.done.set_result(None)
            else:
                self.done.set_exception(error)

    def on_datagram(self, data: bytes, src: Any) -> None:
        p, ue, core = self._p, self._ue, self._core
        msg = p.decode(data).message
        kind = type(msg)
        if kind is p.Readings:
            done = self.times.readings()
            if core is not None:
                self._carry_out(core.handle(ue.Readings(msg.position_index, msg.measurement_index,
                                                        msg.readings_dbm, msg.truth_dbm)))
            elif done >= self._trials:
                self._finish()
            else:
                self._ask_controller(p.Feedback(msg.position_index, done % 0xFFFF + 1, True, False))
        elif kind is p.TrialReady:
            self.times.trial_ready()
            if core is None:
                self._wire.request(p.Measure(msg.adaptation_id, msg.trial, self._n), "ris")
            else:
                self._carry_out(core.handle(ue.TrialReady(msg.adaptation_id, msg.trial, msg.label)))
        elif kind is p.Finished and core is not None:
            self._carry_out(core.handle(ue.Finished(msg.adaptation_id, msg.trials, int(msg.reason))))
        elif kind is p.Arrived and core is not None:
            self._carry_out(core.handle(ue.Arrived(msg.position_index)))
        else:  # a Nack, or a message this bound never asks for
            self._finish(RuntimeError(f"bound: unexpected {msg!r}"))


class _Fused:
    """The trial's six datagrams in the codec's own layouts, header and payload fused into one
    struct each (a TrialReady's label follows its fixed part), sent as ``role``. Only magic and
    version are checked on the way in: the bounds talk to each other."""

    def __init__(self, cfg: dict, role: str, transport: asyncio.DatagramTransport,
                 addr: dict[str, tuple[str, int]]) -> None:
        import struct

        from ris_core import protocol as p
        from ris_core.signal_model import layout_from_config

        self.m = layout_from_config(cfg).num_elements
        self.n = cfg["scan"]["repeats"]
        head = p._HEADER.format

        def fused(payload: str) -> struct.Struct:
            return struct.Struct(head + payload.lstrip("<>!=@"))
        states = f"{(self.m + 7) // 8}s"
        t = self.types = p.MsgType
        self.layouts = {
            t.FEEDBACK: fused(p._FEEDBACK.format), t.APPLY: fused(p._STATES_HEAD.format + states),
            t.APPLIED: fused(p._STATES_HEAD.format + states), t.TRIAL_READY: fused(p._TRIAL_READY.format),
            t.MEASURE: fused(p._MEASURE.format), t.READINGS: fused(p._READINGS_HEAD.format + f"{self.n}d"),
        }
        self._header = p._HEADER
        self._magic, self._version, self.header_size = p.MAGIC, p.VERSION, p.HEADER_SIZE
        self._role = _node_roles()[role]
        self._sendto, self._addr = transport.sendto, addr
        self._seq = 0

    def unpack(self, data: bytes) -> tuple:
        """The fields of a trial datagram (a TrialReady's up to its label)."""
        f = self.layouts[data[3]].unpack_from(data)
        if f[0] != self._magic or f[1] != self._version:
            raise RuntimeError("bound: not a datagram of the testbed")
        return f

    def send(self, msg_type: int, txn_id: int, fields: tuple, to: str, tail: bytes = b"") -> None:
        self._sendto(self._pack(msg_type, txn_id, fields, tail), self._addr[to])

    def _pack(self, msg_type: int, txn_id: int, fields: tuple, tail: bytes) -> bytes:
        layout = self.layouts[msg_type]
        self._seq += 1
        return layout.pack(self._magic, self._version, msg_type, self._role, 0, _BOOT_ID, self._seq, txn_id,
                           layout.size - self.header_size + len(tail), *fields) + tail

    def send_payload(self, msg_type: int, txn_id: int, payload: bytes, to: str) -> None:
        self._sendto(self._pack_payload(msg_type, txn_id, payload), self._addr[to])

    def _pack_payload(self, msg_type: int, txn_id: int, payload: bytes) -> bytes:
        self._seq += 1
        return self._header.pack(self._magic, self._version, msg_type, self._role, 0, _BOOT_ID, self._seq, txn_id,
                                 len(payload)) + payload


class _StructNode:
    """Any of the three nodes at the ``struct`` level: one ``unpack_from`` of the whole datagram
    and one ``pack`` of the next, in the real layout (``bench.datagram_sizes`` bytes), with
    ``trials`` trials of fixed contents."""

    def __init__(self, cfg: dict, role: str, transport: asyncio.DatagramTransport,
                 addr: dict[str, tuple[str, int]], trials: int) -> None:
        self._wire = w = _Fused(cfg, role, transport, addr)
        self._t = w.types
        self._node = role
        self._trials = trials
        self._readings = (-60.0,) * w.n
        self._states = bytes((w.m + 7) // 8)
        self._label = _FIXED_LABEL.encode("ascii")
        self._txn = self._ue_txn = self._trial = 0
        self.done: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self.times = _TrialTimes()

    def start(self) -> None:
        if self._node == "ue":
            self.times.asked()
            self._txn += 1
            self._wire.send(self._t.FEEDBACK, self._txn, (7, len(self.times.latency_ns) % 0xFFFF + 1, 1), "ctl")

    def on_datagram(self, data: bytes, src: Any) -> None:
        t, w = self._t, self._wire
        msg_type = data[3]
        f = w.unpack(data)
        txn_id, body = f[7], f[9:]
        if msg_type == t.APPLY:
            w.send(t.APPLIED, txn_id, body, "ctl")
        elif msg_type == t.MEASURE:
            w.send(t.READINGS, txn_id, (body[0], body[1], -60.0, w.n, *self._readings), "ue")
        elif msg_type == t.FEEDBACK:
            self._ue_txn, self._trial = txn_id, body[1]
            self._txn += 1
            w.send(t.APPLY, self._txn, (self._txn, w.m, 1, self._states), "ris")
        elif msg_type == t.APPLIED:
            w.send(t.TRIAL_READY, self._ue_txn, (body[0], self._trial % 0xFFFF + 1, len(self._label)), "ue",
                   self._label)
        elif msg_type == t.TRIAL_READY:
            self.times.trial_ready()
            self._txn += 1
            w.send(t.MEASURE, self._txn, (body[0], body[1], w.n), "ris")
        elif self.times.readings() >= self._trials:  # Readings: the trial's last hop
            self.done.set_result(None)
        else:
            self.start()


# --- lean: the cores behind fused structs -------------------------------------------------------
# The cores level with the trial's six messages packed and unpacked as the struct level does,
# no message objects: what the loop could cost with the present cores and a codec that costs what
# struct does, before any endpoint. Move, Arrived, Trigger and Finished (a few per position) still
# go through the codec.

class _LeanRis:
    def __init__(self, cfg: dict, wire: _Wire, fused: _Fused) -> None:
        from channel_emulator.daemon import Emulator
        from ris_core import protocol as p

        self._p, self._wire, self._fused, self._t = p, wire, fused, fused.types
        self._emulator = Emulator(cfg)
        self._pending: bytes | None = None  # an answered configuration, packed, to show next

    def _flush(self) -> None:
        packed, self._pending = self._pending, None
        if packed is not None:  # off the trial's path, as the emulator defers it
            self._emulator.channel.apply(np.unpackbits(np.frombuffer(packed, np.uint8), count=self._fused.m))

    def on_datagram(self, data: bytes, src: Any) -> None:
        t, f = self._t, self._fused
        msg_type = data[3]
        if msg_type == t.APPLY:
            fields = f.unpack(data)
            self._flush()
            self._pending = fields[12]
            asyncio.get_running_loop().call_soon(self._flush)
            self._emulator.configured = True
            f.send_payload(t.APPLIED, fields[7], data[f.header_size:], "ctl")  # the echo
        elif msg_type == t.MEASURE:
            fields = f.unpack(data)
            self._flush()
            channel = self._emulator.channel
            readings = self._emulator.sounder.readings_dbm_tuple(channel.signal_mw, fields[9], fields[10], fields[11])
            f.send(t.READINGS, fields[7], (fields[9], fields[10], channel.power_dbm, fields[11], *readings), "ue")
        else:
            dg = self._p.decode(data)
            self._flush()
            to = "ue" if dg.sender_role is self._p.Role.UE else "ctl"
            self._wire.reply(self._emulator.handle(dg, src), dg.txn_id, to)


class _LeanCtl(_CtlNode):
    """The core's actions as _CtlNode carries them out, the Apply and TrialReady fused."""

    def __init__(self, cfg: dict, wire: _Wire, fused: _Fused) -> None:
        super().__init__(cfg, "cores", wire)
        self._fused = fused
        self._sent = b""  # the payload of the Apply in flight: the echo must be the same bytes

    def _send_apply(self, states: np.ndarray) -> None:
        f = self._fused
        fields = (self._config_id, f.m, 1, np.packbits(states).tobytes())
        self._sent = self._p._STATES_HEAD.pack(*fields[:3]) + fields[3]
        f.send(f.types.APPLY, self._config_id, fields, "ris")

    def _send_trial_ready(self, act: Any) -> None:
        label = act.label[:32].encode("ascii")
        f = self._fused
        f.send(f.types.TRIAL_READY, self._ue_txn, (act.adaptation[1], act.trial, len(label)), "ue", label)

    def on_datagram(self, data: bytes, src: Any) -> None:
        f = self._fused
        msg_type = data[3]
        if msg_type == f.types.APPLIED:
            if data[f.header_size:] != self._sent:
                raise RuntimeError("bound: the RIS echoed another configuration")
            self._carry_out(self._pending)
        elif msg_type == f.types.FEEDBACK:
            fields = f.unpack(data)
            self._ue_txn = fields[7]
            flags = fields[11]
            self._carry_out(self._core.handle(self._ctl.Feedback((fields[5], fields[9]), fields[10], bool(flags & 1),
                                                                 bool(flags & 2))))
        else:  # Trigger, through the codec as _CtlNode reads it
            super().on_datagram(data, src)


class _LeanUe(_UeNode):
    """The UE core's scan with the trial's messages fused (the per-position ones as _UeNode)."""

    def __init__(self, cfg: dict, wire: _Wire, fused: _Fused) -> None:
        super().__init__(cfg, "cores", wire, 0)
        self._fused = fused

    def _carry_out(self, actions: list) -> None:
        ue, t, f = self._ue, self._fused.types, self._fused
        for act in actions:  # in order: the rest one at a time as _UeNode carries them out
            kind = type(act)
            if kind is ue.Measure:
                f.send(t.MEASURE, self._wire.next_txn(), (act.position_index, act.measurement_index, act.n), "ris")
            elif kind is ue.SendFeedback:
                self.times.asked()
                flags = (1 if act.worse else 0) | (2 if act.above_threshold else 0)
                f.send(t.FEEDBACK, self._wire.next_txn(), (act.adaptation_id, act.trial, flags), "ctl")
            else:
                super()._carry_out([act])

    def on_datagram(self, data: bytes, src: Any) -> None:
        ue, t, f = self._ue, self._fused.types, self._fused
        msg_type = data[3]
        if msg_type == t.READINGS:
            fields = f.unpack(data)
            self.times.readings()
            self._carry_out(self._core.handle(ue.Readings(fields[9], fields[10], fields[13:], fields[11])))
        elif msg_type == t.TRIAL_READY:
            fields = f.unpack(data)
            self.times.trial_ready()
            label = data[f.layouts[msg_type].size:].decode("ascii")
            self._carry_out(self._core.handle(ue.TrialReady(fields[9], fields[10], label)))
        else:
            super().on_datagram(data, src)


# --- txn: the lean bound with the real transaction and reply-cache cores ------------------------
# The least an endpoint has to do so that a trial survives a lost or duplicated datagram, done with
# ris_core.transaction as UdpEndpoint uses it, and nothing else of the endpoint: every request a
# ClientTransaction in a TransactionTable (retransmitted by one timer for the node, armed only
# when a deadline comes earlier, as the endpoint arms it); every reply matched against it (one
# small object a reply); every served request begun and completed in a ReplyCache, a duplicate
# answered from it. No Datagram, no reply waiter, no coroutine, no counters or logs.

class _Reply:
    """What a transaction matches a reply on (a Datagram's txn_id, sender_role, msg_type)."""

    __slots__ = ("txn_id", "sender_role", "msg_type")

    def __init__(self, txn_id: int, sender_role: int, msg_type: int) -> None:
        self.txn_id, self.sender_role, self.msg_type = txn_id, sender_role, msg_type


class _Txns:
    """One node's transactions and reply cache, shared by its _WireTxn and _FusedTxn."""

    RTO_S, MAX_TRIES = 0.05, 8  # the daemons' defaults (network.rto_s, network.max_tries)

    def __init__(self, sendto: Any, addr: dict[str, tuple[str, int]]) -> None:
        from ris_core import protocol as p
        from ris_core import transaction as t

        self._t = t
        self._table = t.TransactionTable()
        self._cache = t.ReplyCache(1024)
        self._header = p._HEADER
        self.request_types = frozenset(int(m) for m in p.MsgType if m.is_request)
        self._peer = _node_roles()
        self._addr_of_role = {int(role): addr[name] for name, role in self._peer.items()}
        self._sendto, self._addr = sendto, addr
        self._loop = asyncio.get_running_loop()
        self._timer_when: float | None = None
        self._boot_of: dict[int, int] = {}  # each peer role's boot, as a request showed it
        self.on_failed = self._raise  # a request out of tries: no figure from this run

    @staticmethod
    def failure(tx: Any) -> RuntimeError:
        return RuntimeError(f"bound: no reply to {tx.request_type!r} after {tx.tries} tries")

    def _raise(self, tx: Any) -> None:
        raise self.failure(tx)

    def allocate_id(self) -> int:
        return self._table.allocate_id()

    def sent_request(self, txn_id: int, msg_type: int, to: str, factory: Any) -> None:
        tx = self._t.ClientTransaction(txn_id, factory, self._loop.time(), self.RTO_S, self.MAX_TRIES,
                                       peer_role=self._peer[to], request_type=msg_type, context=to, sent=True)
        self._table.add(tx)
        when = tx.next_timeout()
        if self._timer_when is None or when < self._timer_when:
            self._timer_when = when
            self._loop.call_at(when, self._on_timer)

    def sent_reply(self, to: str, txn_id: int, data: bytes) -> None:
        # the bounds run without a key: the same bytes answer a duplicate (no fresh seq needed)
        role = int(self._peer[to])
        self._cache.complete((role, self._boot_of.get(role, 0), txn_id), data)

    def accept(self, data: bytes) -> bool:
        """False for a duplicate request (answered from the cache, or dropped while in progress)
        and for a reply that completes nothing. It unpacks the header once more than the node
        does after it (about 0.2 us a hop), which a path built this way would share."""
        _, _, msg_type, role, _, boot_id, _, txn_id, _ = self._header.unpack_from(data)
        if msg_type in self.request_types:
            lookup = self._cache.begin((role, boot_id, txn_id))
            if lookup.status is self._t.CacheStatus.NEW:
                self._boot_of[role] = boot_id
                return True
            if lookup.status is self._t.CacheStatus.DONE:
                self._sendto(lookup.reply, self._addr_of_role[role])
            return False
        return self._table.handle_reply(_Reply(txn_id, role, msg_type)) is not None

    def _on_timer(self) -> None:
        self._timer_when = None
        actions = self._table.handle_timeout(self._loop.time())
        for tx in actions.send:
            self._sendto(tx.datagram_factory(), self._addr[tx.context])
        for tx in actions.failed:
            self.on_failed(tx)
        when = self._table.next_timeout()
        if when is not None:
            self._timer_when = when
            self._loop.call_at(when, self._on_timer)


class _WireTxn(_Wire):
    """_Wire whose requests are transactions and whose replies are cached (Move, Arrived,
    Trigger, Finished: the messages the lean nodes still send through the codec)."""

    def __init__(self, transport: asyncio.DatagramTransport, addr: dict[str, tuple[str, int]], role: Any,
                 txns: _Txns) -> None:
        super().__init__(transport, addr, role)
        self._txns = txns

    def request(self, message: Any, to: str) -> None:
        txn_id = self._txns.allocate_id()
        self._sendto(self._encoded(message, txn_id), self._addr[to])
        self._txns.sent_request(txn_id, message.MSG_TYPE, to, lambda: self._encoded(message, txn_id))

    def reply(self, message: Any, txn_id: int, to: str) -> None:
        data = self._encoded(message, txn_id)
        self._sendto(data, self._addr[to])
        self._txns.sent_reply(to, txn_id, data)


class _FusedTxn(_Fused):
    """_Fused whose requests are transactions (under ids of the table's, whatever the node
    passes) and whose replies are cached."""

    def __init__(self, cfg: dict, role: str, transport: asyncio.DatagramTransport,
                 addr: dict[str, tuple[str, int]], txns: _Txns) -> None:
        super().__init__(cfg, role, transport, addr)
        self._txns = txns
        self._requests = txns.request_types

    def send(self, msg_type: int, txn_id: int, fields: tuple, to: str, tail: bytes = b"") -> None:
        txns = self._txns
        if msg_type in self._requests:
            txn_id = txns.allocate_id()
            self._sendto(self._pack(msg_type, txn_id, fields, tail), self._addr[to])
            txns.sent_request(txn_id, msg_type, to, lambda: self._pack(msg_type, txn_id, fields, tail))
        else:
            data = self._pack(msg_type, txn_id, fields, tail)
            self._sendto(data, self._addr[to])
            txns.sent_reply(to, txn_id, data)

    def send_payload(self, msg_type: int, txn_id: int, payload: bytes, to: str) -> None:  # a reply (Applied)
        data = self._pack_payload(msg_type, txn_id, payload)
        self._sendto(data, self._addr[to])
        self._txns.sent_reply(to, txn_id, data)


def _txn_node(role: str, cfg: dict, transport: asyncio.DatagramTransport, addr: dict[str, tuple[str, int]],
              wire_role: Any) -> tuple[Any, Any]:
    """A lean node on transactions, and the datagram callback that lets only what they accept in."""
    txns = _Txns(transport.sendto, addr)
    node = {"ris": _LeanRis, "ctl": _LeanCtl, "ue": _LeanUe}[role](
        cfg, _WireTxn(transport, addr, wire_role, txns), _FusedTxn(cfg, role, transport, addr, txns))
    if role == "ue":  # the UE waits for its scan: a lost request ends it with the error
        txns.on_failed = lambda tx: node._finish(txns.failure(tx))
    on_datagram, accept = node.on_datagram, txns.accept

    def guarded(data: bytes, src: Any) -> None:
        if accept(data):
            on_datagram(data, src)
    return node, guarded


async def _bound_node(role: str, spec: dict) -> int:
    from ris_core.log import configure_logging
    from ris_core.udp import bound_receive_size

    from .bench import _FloorProtocol, _loop_config, proc_memory_kb

    configure_logging("json", "warning")
    cfg = _loop_config(tuple(spec["points"]), spec["max_trials"])
    loop = asyncio.get_running_loop()
    addr = {name: ("127.0.0.1", port) for name, port in spec["ports"].items()}
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    proto = _FloorProtocol(lambda data, src: None)
    transport, _ = await loop.create_datagram_endpoint(lambda: proto, local_addr=addr[role])
    bound_receive_size(transport)  # as the daemons and the floor read
    wire_role = _node_roles()[role]
    wire = _Wire(transport, addr, wire_role)
    level = spec["level"]
    if level == "struct":
        node: Any = _StructNode(cfg, role, transport, addr, spec["trials"])
    elif level == "lean":
        node = {"ris": _LeanRis, "ctl": _LeanCtl, "ue": _LeanUe}[role](cfg, wire, _Fused(cfg, role, transport, addr))
    elif level == "txn":
        node, on_datagram = _txn_node(role, cfg, transport, addr, wire_role)
    elif role == "ris":
        node = _RisNode(cfg, level, wire)
    elif role == "ctl":
        node = _CtlNode(cfg, level, wire)
    else:
        node = _UeNode(cfg, level, wire, spec["trials"])
    proto.on_datagram = on_datagram if level == "txn" else node.on_datagram
    if role == "ctl" and level != "struct":
        node.start()  # the core's first configuration is on the RIS before the UE measures
        await asyncio.wait_for(node.configured, spec["timeout_s"])
    print("ready", flush=True)
    if role != "ue":
        await stop.wait()
        transport.close()
        return 0
    cpu0 = time.process_time()
    node.start()
    await asyncio.wait_for(node.done, spec["timeout_s"])
    cpu = time.process_time() - cpu0
    transport.close()
    print(json.dumps({"latency_ns": node.times.latency_ns, "span_ns": node.times.span_ns, "cpu_s": cpu,
                      "memory_kb": proc_memory_kb()}), flush=True)
    return 0


def bound_node_main(argv: list[str]) -> int:
    """Entry of one bound process: ``ROLE SPEC_JSON`` (role ue, ctl or ris)."""
    from .bench import run_node

    return run_node(argv, _bound_node)


def bench_bound(level: str, points: tuple[int, int], max_trials: int, trials: int, *,
                use_uvloop: bool = False, timeout_s: float = 120.0) -> dict:
    """One bound (a level of :data:`LEVELS`); latency stats as the floor's.

    ``trials`` is the struct and codec bounds' count; the cores, lean and txn bounds run the
    loop's scan (``points`` x ``max_trials``), whose trials the UE core decides."""
    from .bench import _latency_stats, run_three_nodes

    if level not in LEVELS:
        raise ValueError(f"bound level {level!r}: one of {', '.join(LEVELS)}")
    spec = {"level": level, "points": list(points), "max_trials": max_trials, "trials": trials,
            "uvloop": use_uvloop, "timeout_s": timeout_s}
    doc, cpu = run_three_nodes(_BOOT, spec, timeout_s=timeout_s + 30.0)
    res = _latency_stats(np.asarray(doc["latency_ns"], dtype=np.int64), doc["span_ns"])
    n = max(res["trials"], 1)
    res["cpu_us_per_trial"] = {"emulator": round(cpu["ris"] * 1e6 / n, 1),
                               "controller": round(cpu["ctl"] * 1e6 / n, 1),
                               "ue_agent": round(doc["cpu_s"] * 1e6 / n, 1)}
    res["level"] = level
    return res
