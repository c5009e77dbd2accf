"""The one translation between the cores' events and actions (:mod:`ris_core.node.loop`) and wire messages.

Used by the daemons and by ``ris-testbed simulate`` and ``bench`` alike, so that the offline loop
runs the very conversions the daemons run: the simulator only leaves out the network.

UE side: :func:`ue_request` (an action -> the request to send) and :func:`ue_event` (a reply ->
the event for the UE core). Controller side: :func:`controller_event` (a request -> the event for
the controller core) and :func:`controller_reply` (an action -> the reply to send).
"""

from __future__ import annotations

import math
from collections.abc import Hashable

from ris_core.node import loop
from ris_core.net.protocol import (
    Arrived, Feedback, Finished, Measure, Message, Move, Readings, TrialReady, Trigger, MAX_LABEL_BYTES,
)

__all__ = ["bits_per_element", "ue_request", "ue_event", "controller_event", "controller_reply", "wire_label"]


def bits_per_element(num_states: int) -> int:
    """Bits a configuration needs per element on the wire for an alphabet of ``num_states``."""
    return max(1, math.ceil(math.log2(num_states)))


def ue_request(action: object) -> Message:
    """The request a UE action sends (to the controller, the sounder or the positioner)."""
    kind = type(action)
    if kind is loop.TakeMeasurement:
        return Measure(action.position_index, action.measurement_index, action.n)
    if kind is loop.ReportBit:
        return Feedback(action.adaptation_id, action.trial, bool(action.worse), bool(action.above_threshold))
    if kind is loop.MoveTo:
        return Move(action.position_index, action.position_m)
    if kind is loop.RequestAdaptation:
        return Trigger(action.adaptation_id)
    raise TypeError(f"{kind.__name__} is not a UE request")


def ue_event(reply: Message) -> object:
    """The UE core's event for a reply (a Nack is the caller's to interpret)."""
    kind = type(reply)
    if kind is Readings:
        return loop.PowerMeasured(reply.position_index, reply.measurement_index, reply.readings_dbm,
                                  reply.truth_dbm, reply.time_s)
    if kind is TrialReady:
        return loop.TrialAnnounced(reply.adaptation_id, reply.trial, reply.label)
    if kind is Finished:
        return loop.AdaptationEnded(reply.adaptation_id, reply.trials, reply.reason, reply.states)
    if kind is Arrived:
        return loop.PositionReached(reply.position_index)
    raise TypeError(f"{kind.__name__} is no reply the UE core takes")


def controller_event(request: Message, ue_boot_id: int) -> object:
    """The controller core's event for a UE request. The adaptation key pairs the UE's boot with
    its adaptation id, so a restarted UE never continues its predecessor's adaptation."""
    kind = type(request)
    key: Hashable = (ue_boot_id, request.adaptation_id)
    if kind is Feedback:
        return loop.BitReceived(key, request.trial, request.worse, request.above_threshold)
    if kind is Trigger:
        return loop.AdaptationRequested(key)
    raise TypeError(f"{kind.__name__} is no request the controller core takes")


def wire_label(label: str) -> str:
    """An algorithm's name for a trial as the wire carries it: printable ASCII (anything else
    becomes "?"), at most 32 bytes. It is for logs and traces, never for a decision."""
    if label.isascii() and label.isprintable() and len(label) <= MAX_LABEL_BYTES:
        return label
    return "".join(c if " " <= c <= "~" else "?" for c in label[:MAX_LABEL_BYTES])


def controller_reply(action: object, num_states: int) -> Message:
    """The reply to the UE for a controller action (a trial to measure, or the end)."""
    kind = type(action)
    if kind is loop.AnnounceTrial:
        return TrialReady(action.adaptation[1], action.trial, wire_label(action.label))
    if kind is loop.EndAdaptation:
        return Finished(action.adaptation[1], action.trials, action.reason, action.config_id, action.kept,
                        bits_per_element(num_states))
    raise TypeError(f"{kind.__name__} is no reply to the UE")
