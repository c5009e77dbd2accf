"""``ris-testbed bench``, in process: the codec's and each sans-IO core's cost per trial.

Split from :mod:`ris_testbed.bench` (which runs them and prints the table) to keep each module
readable; every name is re-exported there.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

LOOP_THRESHOLD_DBM = 100.0  # far above any received power: every position triggers


def _best_of(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """Shortest wall time and shortest CPU time of ``repeats`` calls, in seconds.

    The minimum is the figure least disturbed by other load; the CPU time (this thread's) shows
    how much of the wall time was waiting for a CPU on a busy machine.
    """
    wall = cpu = math.inf
    for _ in range(max(1, repeats)):
        t0, c0 = time.perf_counter(), time.thread_time()
        fn()
        wall = min(wall, time.perf_counter() - t0)
        cpu = min(cpu, time.thread_time() - c0)
    return wall, cpu


def _loop_config(points: tuple[int, int], max_trials: int) -> dict:
    from ris_core.config import load_config

    cfg = load_config(None)
    cfg["scan"]["points"] = list(points)
    cfg["controller"].update(max_trials=max_trials, early_stop=False, algorithm="algorithm1")
    cfg["emulator"].update(switching_time_s=0.0, measurement_time_s=0.0, positioner_speed_m_s=0.0)
    cfg["network"].update(key_file=None, key_env=None, require_auth=False)
    return cfg

# --- in process: codec and cores -------------------------------------------------------------------

# the six datagrams of a trial, and Trigger (the first request of an adaptation)
CODEC_TRIAL_MESSAGES = ("feedback", "apply", "applied", "trial_ready", "measure", "readings")


def bench_codec(number: int = 2000, repeats: int = 5) -> dict:
    """Encode and decode time per message, best of ``repeats`` timings of ``number`` calls, in us.

    The messages are those of one trial on the default layout (127 one-bit elements, 5 readings),
    with the daemons' header values; ``decode_auth_us`` includes the HMAC check (32-byte key).
    ``trial_*_us`` sum the six datagrams of a trial (each is encoded once and decoded once).
    """
    import timeit

    from ris_core.net.protocol import (
        Applied, Apply, Feedback, Measure, Readings, Role, TrialReady, Trigger, decode, encode,
    )

    rng = np.random.default_rng(0)
    states = rng.integers(0, 2, 127, dtype=np.uint8)
    readings = tuple(float(x) for x in rng.uniform(-80.0, -50.0, 5))
    cases = {
        "feedback": (Feedback(1, 3, True, False), Role.UE),
        "apply": (Apply(1, states, 1), Role.CONTROLLER),
        "applied": (Applied(1, states, 1), Role.EMULATOR),
        "trial_ready": (TrialReady(1, 4, "G1_10"), Role.CONTROLLER),
        "measure": (Measure(1, 2, len(readings)), Role.UE),
        "readings": (Readings(1, 2, readings, -61.5), Role.EMULATOR),
        "trigger": (Trigger(1), Role.UE),
    }
    key = bytes(range(32))
    header = {"boot_id": 1734100000000000, "seq": 42, "txn_id": 0x1A2B3C4D}

    def best_us(fn: Callable[[], object]) -> float:
        return round(min(timeit.Timer(fn).repeat(repeat=max(1, repeats), number=number)) / number * 1e6, 3)

    out: dict[str, dict] = {}
    for name, (msg, role) in cases.items():
        plain = encode(msg, role=role, **header)
        tagged = encode(msg, role=role, key=key, **header)
        if decode(plain).message != msg:  # a codec that does not round-trip has no speed
            raise RuntimeError(f"codec: {name} does not round-trip")
        out[name] = {
            "bytes": len(plain),
            "encode_us": best_us(lambda: encode(msg, role=role, **header)),
            "decode_us": best_us(lambda: decode(plain)),
            "encode_auth_us": best_us(lambda: encode(msg, role=role, key=key, **header)),
            "decode_auth_us": best_us(lambda: decode(tagged, key=key, require_auth=True)),
        }
    trial = {f"trial_{k}": round(sum(out[m][k] for m in CODEC_TRIAL_MESSAGES), 2)
             for k in ("encode_us", "decode_us", "encode_auth_us", "decode_auth_us")}
    return {"messages": out, **trial, "number": number, "repeats": repeats}


def _per_trial(run: Callable[[], int], repeats: int) -> dict:
    """``run()`` plays some trials and says how many; the fastest of ``repeats`` runs, per trial."""
    best, trials = math.inf, 0
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        trials = run()
        best = min(best, time.perf_counter() - t0)
    return {"trials": trials, "us_per_trial": round(best * 1e6 / trials, 3), "repeats": repeats}


def _drive_controller(core, trials: int, on_apply: Callable = lambda states: None) -> int:
    """Adaptations of Algorithm 1 until ``trials`` trials: a Trigger, then a Feedback per trial
    (the bits alternate), as the daemon feeds its core; ``on_apply`` gets every configuration."""
    from ris_core.node import loop

    done = adaptation = 0
    while done < trials:
        adaptation += 1
        actions = core.handle(loop.AdaptationRequested(adaptation))
        while True:
            for act in actions:
                if type(act) is loop.ShowConfiguration:
                    on_apply(act.states)
            if done >= trials or type(actions[-1]) is not loop.AnnounceTrial:
                break
            done += 1
            actions = core.handle(loop.BitReceived(adaptation, actions[-1].trial, done % 2 == 0))
    return done


def bench_cores(trials: int = 2000, max_trials: int = 100, repeats: int = 5) -> dict:
    """Each sans-IO core per trial, in this process, fed as its daemon feeds it: the controller
    (a Feedback in, the next configuration out), the UE (a TrialReady and a Readings in, a
    Feedback out, over a scan whose every position triggers), the emulator (Algorithm 1's
    configurations shown on the emulated channel, the sounder's readings drawn for each) and the
    endpoint core. Each position's or adaptation's own events are amortised over its trials."""
    from channel_emulator.core import EmulatorCore
    from ris_controller.core import build_controller
    from ris_core.model.scan import scan_positions
    from ris_core.model.signal_model import SignalModel, layout_from_config
    from ris_core.node import loop
    from ue_agent.core import UeCore

    from .simulate import make_sounder

    cfg = _loop_config((1, 1), max_trials)
    layout = layout_from_config(cfg)
    n = cfg["scan"]["repeats"]
    readings = tuple(-60.0 - 0.1 * i for i in range(n))
    positions = np.tile(scan_positions(cfg), (math.ceil(trials / max_trials), 1))

    def ue_run() -> int:  # the action that waits for an answer is always the last one
        core, done = UeCore(positions, LOOP_THRESHOLD_DBM, n), 0
        act = core.start()[-1]
        while type(act) is not loop.ScanComplete:
            if type(act) is loop.TakeMeasurement:
                event = loop.PowerMeasured(act.position_index, act.measurement_index, readings, -60.0)
            elif type(act) is loop.ReportBit:
                done += 1
                event = (loop.TrialAnnounced(act.adaptation_id, act.trial + 1) if act.trial < max_trials
                         else loop.AdaptationEnded(act.adaptation_id, act.trial))
            elif type(act) is loop.RequestAdaptation:
                event = loop.TrialAnnounced(act.adaptation_id, 1)
            else:  # MoveTo
                event = loop.PositionReached(act.position_index)
            act = core.handle(event)[-1]
        return done

    model = SignalModel.from_config(cfg, layout=layout)
    configs: list[np.ndarray] = []
    _drive_controller(build_controller(cfg, layout), trials, configs.append)
    configs = configs[:trials]
    emulator = EmulatorCore(model, make_sounder(cfg, model))
    emulator.move(0, positions[0], 0.0)
    runs = []  # a fresh position index per run: the sounder draws its noise anew

    def emulator_run() -> int:  # a trial's two requests: the Apply and the Measure
        runs.append(None)
        for i, states in enumerate(configs):
            emulator.apply(i + 1, states, 0.0)
            emulator.measure(len(runs), i, n, 0.0)
        return len(configs)

    return {"controller": _per_trial(lambda: _drive_controller(build_controller(cfg, layout), trials), repeats),
            "ue": _per_trial(ue_run, repeats), "emulator": _per_trial(emulator_run, repeats),
            "endpoint": bench_endpoint_core(trials, repeats),
            "endpoint_auth": bench_endpoint_core(trials, repeats, key=bytes(range(32)))}


def bench_endpoint_core(trials: int = 2000, repeats: int = 5, key: bytes | None = None) -> dict:
    """The loop's endpoint cores on a hand-stepped clock, per trial: a trial's three request/reply
    exchanges (the UE's Feedback to the controller, the controller's Apply to the emulator, the
    UE's Measure to the emulator: six datagrams), each encoded, decoded, matched, served and
    cached, with the trial's real messages and the roles that may send them."""
    from ris_core.net.endpoint import EndpointCore, ReplyReceived, RequestReceived
    from ris_core.net.protocol import Applied, Apply, Feedback, Hello, Measure, Readings, Role, TrialReady

    rng = np.random.default_rng(1)
    states = rng.integers(0, 2, 127, dtype=np.uint8)
    replies = {Feedback: TrialReady(1, 2, "G1_10"), Apply: Applied(1, states, 1),
               Measure: Readings(1, 2, tuple(float(x) for x in rng.uniform(-80.0, -50.0, 5)), -61.5)}
    addr = {Role.UE: ("ue", 1), Role.CONTROLLER: ("controller", 2), Role.EMULATOR: ("emulator", 3)}
    exchanges = ((Role.UE, Role.CONTROLLER, Feedback(1, 1, True)), (Role.CONTROLLER, Role.EMULATOR, Apply(1, states, 1)),
                 (Role.UE, Role.EMULATOR, Measure(1, 2, 5)))

    wire_bytes = [0]  # a trial's bytes on the wire (the tag's 32 per datagram show here)

    def exchange(src, dst, request, now) -> None:
        src.send_request(addr[dst.role], request, now)
        for data, _ in src.datagrams_to_send(now):
            wire_bytes[0] += len(data)
            dst.receive_datagram(data, addr[src.role], now)
        ev = dst.next_event()
        assert type(ev) is RequestReceived
        dst.send_reply(ev, replies[type(request)], now)
        for data, _ in dst.datagrams_to_send(now):
            wire_bytes[0] += len(data)
            src.receive_datagram(data, addr[dst.role], now)
        assert type(src.next_event()) is ReplyReceived

    def run() -> int:
        cores = {role: EndpointCore(role, boot_id=11 + int(role), key=key, require_auth=key is not None,
                                    reply_address={r: a for r, a in addr.items() if r is not role})
                 for role in addr}
        now = 0.0
        for src, dst in ((cores[s], cores[d]) for s, d, _ in exchanges):
            # learn each other's boot first, as a daemon does once (the core answers a Hello itself)
            src.send_request(addr[dst.role], Hello(), now)
            for data, _ in src.datagrams_to_send(now):
                dst.receive_datagram(data, addr[src.role], now)
            for data, _ in dst.datagrams_to_send(now):
                src.receive_datagram(data, addr[dst.role], now)
            while src.next_event() is not None:
                pass
        wire_bytes[0] = 0
        for _ in range(trials):
            for src, dst, request in exchanges:
                now += 1e-4
                exchange(cores[src], cores[dst], request, now)
        return trials

    out = _per_trial(run, repeats)
    out["bytes_per_trial"] = wire_bytes[0] / out["trials"]
    return out


