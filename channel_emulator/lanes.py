"""Several UEs on one emulated RIS: a lane per UE, and when each lane's sounder may measure.

A lane is an :class:`~channel_emulator.core.EmulatorCore` of its own (the UE's trajectory, its
channel, its sounder and its noise), all showing the one RIS's configuration: an ``Apply`` is
shown on every lane, and the board, one piece of hardware, is done switching at one instant for
all of them. The lanes run on the caller's clock (``Clock.WALL``; in process the net's virtual
clock), the one timeline of every UE and the controller.

A core answers a ``Measure`` at once with what the RIS shows when it is asked, even when the
measurement starts later (a hold tick in the future). With one UE nothing else changes the RIS
in between; with several, another UE's trial may. So a lane's measurement is served at the
instant it starts (:func:`measure_at`), and sees what the RIS shows then.

Time sharing (:class:`SlotWindows`): UE i is served in its slot of each frame (``slot_s`` per UE,
in the order of their instances, from the instant the run's first configuration showed, the
controller's origin too). Its sounder measures only inside its slot, after a guard of twice the
switching time and link latency from the slot's start: the controller's switch to its kept
configuration, and one Apply of the previous UE still in flight at the boundary, are over by then.
A measurement asked for outside is served at the next window's start, so a UE's rows (its
hold measurements, its trials, its measurement after an adaptation) all see its own configuration.
"""

from __future__ import annotations

import math

from .core import Refused

__all__ = ["SlotWindows", "measure_at", "apply_everywhere", "lanes_from_config"]


class SlotWindows:
    """When UE ``instance``'s sounder may measure under ``controller.sharing: time_shared``."""

    def __init__(self, order, slot_s: float, guard_s: float) -> None:
        self.index = {i: n for n, i in enumerate(order)}
        self.slot_s = float(slot_s)
        self.frame_s = self.slot_s * len(self.index)
        self.guard_s = min(float(guard_s), self.slot_s / 2)
        self.origin: float | None = None  # the instant the run's first configuration showed

    def next_open(self, instance: int, t: float) -> float:
        """The first instant at or after ``t`` inside the UE's window (``t`` itself if inside)."""
        if self.origin is None or instance not in self.index or len(self.index) == 1:
            return t  # one UE has every slot: nothing switches, nothing to wait for
        start = self.origin + self.index[instance] * self.slot_s
        rel = (t - start) % self.frame_s
        if rel < self.guard_s:
            return t + (self.guard_s - rel)
        if rel < self.slot_s:
            return t
        return t + (self.frame_s - rel) + self.guard_s


def measure_at(lane, msg, now: float, windows: SlotWindows | None, instance: int) -> float:
    """When lane ``lane`` should serve ``Measure`` ``msg``: when it starts (its hold tick), no
    earlier than ``now``, inside the UE's window under time sharing."""
    at = now
    motion = lane.motion
    if motion is not None and (msg.position_index or msg.measurement_index):
        t0 = lane._scan_t0  # the lane's scan time 0 (its first measurement)
        tick_at = t0 + msg.position_index * motion.hold_period_s
        if tick_at > at and math.isfinite(tick_at):
            at = tick_at
    if windows is None:
        return at
    # where the core will start it: after the hardware is free and, for a trial or the end of an
    # adaptation, after the link (twice at most, ``EmulatorCore._measure_moving``)
    start = max(at, lane.busy_until + (2.0 * lane._link_s if msg.measurement_index else 0.0))
    opened = windows.next_open(instance, start)
    return at if opened == start else opened


def lanes_from_config(cfg, core):
    """The daemon's lanes for a config with ``ues:`` (``(None, None)`` without): instance -> an
    :class:`~channel_emulator.core.EmulatorCore` of that UE (its trajectory, its sounder seed, the
    run's model, timings and clock), and the time-sharing windows (None under ``joint``), as
    ``simulate`` builds them (ris_testbed/in_process.py ``run_multi_ue``)."""
    if not cfg.get("ues"):
        return None, None
    from ris_core.model.ues import shared_clock, ue_specs

    from .core import Clock, EmulatorCore, Motion
    from .sounder import EmulatedSounder

    hold = float(cfg["scan"]["hold_period_s"])
    # the emulated clock of several UEs is the daemons' shared virtual clock: to a lane it is the
    # caller's clock, as simulate's net's is (ris_core/node/vclock.py)
    clock = Clock.WALL if shared_clock(cfg) else Clock(cfg["emulator"]["clock"])
    lanes = {}
    for s in ue_specs(cfg):
        sounder = EmulatedSounder(core.model.noise_mw, cfg["sounder"]["samples"], s["sounder_seed"], cache_blocks=64)
        lanes[s["instance"]] = EmulatorCore(core.model, sounder, core.timings, Motion(s["trajectory"], hold, clock))
    windows = None
    if cfg["controller"]["sharing"] == "time_shared":
        t = core.timings
        windows = SlotWindows(sorted(lanes), float(cfg["controller"]["slot_s"]),
                              2.0 * (t.switching_time_s + t.link_latency_s))
    return lanes, windows


def apply_everywhere(lanes, msg, now: float):
    """Show ``Apply`` ``msg`` on every lane: ``(refusal or None, done_at)``. The latest lane's
    switch (a lane whose UE's bit just crossed the link starts it latest) is everyone's."""
    done = now
    for lane in lanes.values():
        out = lane.apply(msg.config_id, msg.states, now)
        if type(out) is Refused:  # the same for every lane: the states are checked first
            return out, now
        done = max(done, out.done_at)
    for lane in lanes.values():
        lane.busy_until = done
    return None, done
