"""``ris-testbed bench``: the quick run produces every figure with sane values; its pieces."""

import asyncio
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from ris_testbed import bench
from ris_testbed.cli import main


def _children() -> list[int]:
    """Live child processes of this test process (zombies excluded)."""
    me = os.getpid()
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()
        if int(fields[1]) == me and fields[0] != "Z":
            out.append(int(entry.name))
    return out


def _positive(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0


def _check_latency_block(block: dict, trials: int) -> None:
    assert block["trials"] == trials
    for key in ("trials_per_s", "latency_p50_ms", "latency_p99_ms", "latency_mean_ms"):
        assert _positive(block[key]), (key, block[key])
    assert block["latency_p50_ms"] <= block["latency_p99_ms"]
    # one trial at a time: the throughput cannot beat the mean latency
    assert block["trials_per_s"] <= 1.05 * 1e3 / block["latency_mean_ms"]


@pytest.fixture(scope="module")
def quick_result(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "bench.json"
    before = set(_children())
    code = main(["bench", "--quick", "--uvloop", "off", "--out", str(out)])
    assert code == 0
    assert set(_children()) <= before, "bench left processes behind"
    return json.loads(out.read_text())


def test_quick_loop_and_floor(quick_result):
    r = quick_result
    plan = bench.BenchPlan.quick_plan()
    loop = r["loop"]
    # every position of the quick scan triggers and runs the full budget of trials
    assert loop["positions"] == plan.loop_points[0] * plan.loop_points[1]
    assert loop["expected_trials"] == plan.loop_trials
    _check_latency_block(loop, plan.loop_trials)
    assert _positive(loop["scan_s"]) and loop["scan_s"] < loop["ue_process_wall_s"]
    assert set(loop["cpu_us_per_trial"]) == {"emulator", "controller", "ue_agent"}
    assert all(v >= 0 and math.isfinite(v) for v in loop["cpu_us_per_trial"].values())
    floor = r["floor"]
    _check_latency_block(floor, plan.loop_trials)
    assert floor["hops_per_trial"] == 6
    ratio = r["ratio"]
    for key in ("latency_p50", "latency_p99", "throughput"):
        assert _positive(ratio[key])
    assert ratio["latency_p50"] == pytest.approx(loop["latency_p50_ms"] / floor["latency_p50_ms"], rel=1e-2)
    assert "uvloop" not in r


def test_quick_bounds_run_the_loops_trials_between_floor_and_loop(quick_result):
    plan = bench.BenchPlan.quick_plan()
    floor = quick_result["floor"]
    bounds = quick_result["bounds"]
    assert set(bounds) == {"struct", "codec", "cores", "lean", "txn"}
    for level, b in bounds.items():
        assert b["level"] == level
        # the cores bound ran the UE core's scan: every position triggered and used the budget
        _check_latency_block(b, plan.loop_trials)
        assert set(b["cpu_us_per_trial"]) == {"emulator", "controller", "ue_agent"}
        assert b["ratio"]["latency_p50"] == pytest.approx(b["latency_p50_ms"] / floor["latency_p50_ms"], rel=1e-2)
    assert "codec_bound_p50_ms" in quick_result["rounds"][0]


def test_quick_memory(quick_result):
    mem = quick_result["memory"]
    assert set(mem) == {"emulator", "controller", "ue_agent"}
    for name, m in mem.items():
        # a Python process with numpy loaded is tens of MB; anything < 5 MB means a wrong field
        assert 5 < m["vm_hwm_mb"] < 10_000, name
        assert m["vm_rss_mb"] <= m["vm_hwm_mb"] + 0.1


def test_quick_simulator_and_optimum(quick_result):
    s = quick_result["simulator"]
    assert s["positions"] == 6 * 8
    assert _positive(s["algorithm1_s"]) and _positive(s["all_algorithms_s"])
    assert s["algorithm1_list"] == ["algorithm1"]
    assert "algorithm1" in s["all_algorithms_list"] and len(s["all_algorithms_list"]) > 1
    assert s["in_process_trials"] == bench.BenchPlan.quick_plan().loop_trials
    assert _positive(s["in_process_trials_per_s"])
    o = quick_result["optimum"]
    assert [e["m"] for e in o["single"]] == [127, 1024, 4096, 16384]
    for e in o["single"]:
        assert _positive(e["time_ms"]) and _positive(e["ns_per_m_log2_m"])
        assert e["ns_per_m_log2_m"] == pytest.approx(e["time_ms"] * 1e6 / (e["m"] * math.log2(e["m"])), rel=1e-2)
    assert o["scan"]["positions"] == 30 * 46 and o["scan"]["m"] == 127
    assert _positive(o["scan"]["time_ms"])
    m = quick_result["machine"]
    assert m["nproc"] >= 1 and m["python"].count(".") == 2 and m["numpy"] == np.__version__


def test_table_names_every_section(quick_result):
    text = bench.format_table(quick_result)
    for word in ("loop", "floor", "memory", "simulator", "optimum", "M = 16384", "1380 positions",
                 "real codec only", "real codec and cores", "struct codec and real cores"):
        assert word in text


def test_trial_latencies_from_request_timings():
    # (request, start ns, end ns, reply): a position that triggers, two trials, then the end
    requests = [
        ("Move", 0, 5, "Arrived"),
        ("Measure", 6, 9, "Readings"),
        ("Trigger", 10, 14, "TrialReady"),  # trial 1 starts at 10 ...
        ("Measure", 15, 20, "Readings"),  # ... and ends at 20
        ("Feedback", 30, 36, "TrialReady"),  # trial 2: 30 .. 45
        ("Measure", 37, 45, "Readings"),
        ("Feedback", 50, 52, "Finished"),  # no trial: the final measurement of the kept one
        ("Measure", 60, 70, "Readings"),
    ]
    lat, span = bench.trial_latencies(requests)
    assert lat.tolist() == [10, 15]
    assert span == 70


def test_datagram_sizes_follow_the_wire_format():
    sizes = bench.datagram_sizes()
    header = 24
    assert sizes["feedback"] == header + 7  # adaptation u32, trial u16, flags u8
    assert sizes["measure"] == header + 10  # position u32, measurement u32, n u16
    assert sizes["apply"] == sizes["applied"] == header + 7 + 16  # 127 one-bit states in 16 bytes
    assert sizes["readings"] == header + 18 + 5 * 8  # head + 5 float64 readings (scan.repeats)
    assert sizes["trial_ready"] == header + 7 + len("G1_10")


NODE_ADDR = {"ue": ("127.0.0.1", 1), "ctl": ("127.0.0.1", 2), "ris": ("127.0.0.1", 3)}


class DecodingTransport:
    """A transport that keeps what a bound node sends, decoded by the real codec."""

    def __init__(self):
        self.sent = []

    def sendto(self, data, addr):
        from ris_core.protocol import decode

        self.sent.append((decode(data), addr))


def test_floor_alone_cleans_up():
    before = set(_children())
    r = bench.bench_floor(30, warmup=5)
    assert set(_children()) <= before
    _check_latency_block(r, 30)
    assert r["retransmissions"] == 0
    assert set(r["cpu_us_per_trial"]) == {"emulator", "controller", "ue_agent"}


def test_profile_writes_a_report_per_daemon_or_says_what_is_missing(tmp_path, capsys):
    import importlib.util

    out = tmp_path / "profile"
    code = main(["bench", "--quick", "--profile", str(out)])
    printed = capsys.readouterr()
    if importlib.util.find_spec("pyinstrument") is None:
        assert code == 2 and "--profile needs pyinstrument" in printed.err
        return
    assert code == 0
    for name in ("channel_emulator", "ris_controller", "ue_agent"):
        report = (out / f"{name}.txt").read_text()
        assert "UdpEndpoint._on_datagram" in report  # the daemon's own code was sampled
        assert (out / f"{name}.html").stat().st_size > 0
        assert f"wrote {out / (name + '.txt')}" in printed.out
    assert _children() == []


def test_bound_alone_cleans_up_and_names_a_bad_level():
    from ris_testbed import benchbounds

    before = set(_children())
    r = benchbounds.bench_bound("cores", (1, 2), 5, 0)
    assert set(_children()) <= before
    _check_latency_block(r, 2 * 5)  # two positions, five trials each, whatever ``trials`` says
    r = benchbounds.bench_bound("codec", (1, 2), 5, 7)
    _check_latency_block(r, 7)
    with pytest.raises(ValueError, match="one of struct, codec, cores, lean, txn"):
        benchbounds.bench_bound("endpoint", (1, 2), 5, 7)


def test_each_round_keeps_its_bounds_against_its_own_floor(monkeypatch, tmp_path):
    from ris_testbed import benchbounds

    floors = iter([1.0, 2.0])

    def fake_loop(workdir, points, max_trials, *, use_uvloop=False):
        return {"loop": {"latency_p50_ms": 4.0, "latency_p99_ms": 8.0, "trials_per_s": 0.25, "trials": 10},
                "memory": {"emulator": {"vm_hwm_mb": 10.0, "vm_rss_mb": 1.0}}}

    def fake_floor(trials, *, warmup=200, use_uvloop=False):
        f = next(floors)
        return {"latency_p50_ms": f, "latency_p99_ms": 2 * f, "trials_per_s": 1 / f}

    def fake_bound(level, points, max_trials, trials, *, use_uvloop=False):
        assert trials == 10  # the loop's count
        p50 = {"struct": 1.0, "codec": 2.0, "cores": 3.0, "lean": 1.5, "txn": 1.8}[level]
        return {"level": level, "latency_p50_ms": p50, "latency_p99_ms": 2 * p50, "trials_per_s": 1 / p50}

    monkeypatch.setattr(bench, "bench_loop", fake_loop)
    monkeypatch.setattr(bench, "bench_floor", fake_floor)
    monkeypatch.setattr(benchbounds, "bench_bound", fake_bound)
    out = bench._loop_rounds(bench.BenchPlan(rounds=2), tmp_path, use_uvloop=False)
    # the reported round is the one with the worse loop/floor (4/1), and its bounds are its own
    assert out["floor"]["latency_p50_ms"] == 1.0
    assert out["bounds"]["codec"]["ratio"]["latency_p50"] == 2.0
    assert out["bounds"]["cores"]["ratio"]["latency_p50"] == 3.0
    assert [r["cores_bound_p50_ms"] for r in out["rounds"]] == [3.0, 3.0]


def test_loop_rounds_report_the_median_round_and_keep_every_round(monkeypatch, tmp_path):
    ratios = iter([1.5, 1.1, 1.3, 1.2])  # four rounds: the worse of the middle two (1.3) is reported

    def fake_loop(workdir, points, max_trials, *, use_uvloop=False):
        r = next(ratios)
        return {"loop": {"latency_p50_ms": r, "latency_p99_ms": 2 * r, "trials_per_s": 1 / r, "trials": 10},
                "memory": {"emulator": {"vm_hwm_mb": 10 * r, "vm_rss_mb": 1.0}}}

    def fake_floor(trials, *, warmup=200, use_uvloop=False):
        return {"latency_p50_ms": 1.0, "latency_p99_ms": 2.0, "trials_per_s": 1.0}

    monkeypatch.setattr(bench, "bench_loop", fake_loop)
    monkeypatch.setattr(bench, "bench_floor", fake_floor)
    out = bench._loop_rounds(bench.BenchPlan(rounds=4, bounds=False), tmp_path, use_uvloop=False)
    assert out["ratio"]["latency_p50"] == 1.3 and out["loop"]["latency_p50_ms"] == 1.3
    assert [r["ratio_p50"] for r in out["rounds"]] == [1.5, 1.1, 1.3, 1.2]
    assert out["memory"]["emulator"]["vm_hwm_mb"] == 15.0  # the ceiling over all rounds


async def test_a_bound_ue_that_is_refused_fails_instead_of_waiting():
    from ris_core.config import load_config
    from ris_core.protocol import Nack, NackCode, Role, Trigger, encode
    from ris_testbed import benchbounds

    t = DecodingTransport()
    wire = benchbounds._Wire(t, NODE_ADDR, Role.UE)
    ue = benchbounds._UeNode(load_config(None), "codec", wire, trials=3)
    ue.start()
    assert [(type(dg.message), addr) for dg, addr in t.sent] == [(Trigger, NODE_ADDR["ctl"])]
    ue.on_datagram(encode(Nack(NackCode.BUSY, "no"), role=Role.CONTROLLER, boot_id=1, seq=1, txn_id=1), None)
    with pytest.raises(RuntimeError, match="unexpected Nack"):
        await ue.done


async def test_the_struct_bound_speaks_the_real_wire_format():
    """Every datagram the struct level packs decodes with the real codec as the message it stands for."""
    from ris_core.config import load_config
    from ris_core.protocol import Applied, Apply, Feedback, Measure, Readings, Role, TrialReady, decode, encode
    from ris_core.signal_model import layout_from_config
    from ris_testbed import benchbounds

    cfg = load_config(None)
    m, n = layout_from_config(cfg).num_elements, cfg["scan"]["repeats"]

    addr = NODE_ADDR

    def node(role, trials=2):
        t = DecodingTransport()
        return benchbounds._StructNode(cfg, role, t, addr, trials), t

    def wire(msg, role, txn=5):
        return encode(msg, role=role, boot_id=9, seq=1, txn_id=txn)

    ctl, t = node("ctl")
    ctl.on_datagram(wire(Feedback(7, 3, True), Role.UE, txn=11), None)
    dg, to = t.sent[-1]
    assert to == addr["ris"] and type(dg.message) is Apply and dg.message.n_elements == m
    assert dg.sender_role is Role.CONTROLLER
    ctl.on_datagram(wire(Applied.echo(dg.message), Role.EMULATOR, txn=dg.txn_id), None)
    dg, to = t.sent[-1]
    assert to == addr["ue"] and dg.txn_id == 11  # the reply to the UE's Feedback
    assert type(dg.message) is TrialReady and dg.message.trial == 4

    ris, t = node("ris")
    apply = Apply(42, np.zeros(m, dtype=np.uint8), 1)
    ris.on_datagram(wire(apply, Role.CONTROLLER, txn=8), None)
    dg, to = t.sent[-1]
    assert to == addr["ctl"] and dg.txn_id == 8 and type(dg.message) is Applied
    assert dg.message.config_id == 42 and dg.message.packed_states == apply.packed_states
    ris.on_datagram(wire(Measure(3, 4, n), Role.UE), None)
    dg, to = t.sent[-1]
    assert to == addr["ue"] and type(dg.message) is Readings
    assert (dg.message.position_index, dg.message.measurement_index, len(dg.message.readings_dbm)) == (3, 4, n)

    ue, t = node("ue", trials=1)
    ue.start()
    dg, to = t.sent[-1]
    assert to == addr["ctl"] and type(dg.message) is Feedback
    ue.on_datagram(wire(TrialReady(7, 2, "G1_10"), Role.CONTROLLER), None)
    dg, to = t.sent[-1]
    assert to == addr["ris"] and type(dg.message) is Measure and dg.message.n_readings == n
    ue.on_datagram(wire(Readings(7, 2, (-60.0,) * n, -60.0), Role.EMULATOR), None)
    assert len(ue.times.latency_ns) == 1 and ue.done.done()


async def test_the_lean_controller_drives_the_core_in_the_real_wire_format():
    """The lean bound's controller: the core's actions as datagrams the real codec decodes, and the
    UE's Feedback (also as the real codec encodes it) fed to the core."""
    from ris_core.config import load_config
    from ris_core.protocol import Applied, Apply, Feedback, Role, TrialReady, Trigger, decode, encode
    from ris_core.signal_model import layout_from_config
    from ris_testbed import benchbounds
    from ris_testbed.bench import _loop_config

    cfg = _loop_config((1, 1), 3)
    m = layout_from_config(cfg).num_elements

    addr = NODE_ADDR
    t = DecodingTransport()
    ctl = benchbounds._LeanCtl(cfg, benchbounds._Wire(t, addr, Role.CONTROLLER),
                               benchbounds._Fused(cfg, "ctl", t, addr))

    def echo():
        dg, to = t.sent[-1]
        assert to == addr["ris"] and type(dg.message) is Apply and dg.message.n_elements == m
        ctl.on_datagram(encode(Applied.echo(dg.message), role=Role.EMULATOR, boot_id=3, seq=1, txn_id=dg.txn_id),
                        None)
        return dg.message

    ctl.start()
    echo()
    assert ctl.configured.done()
    ctl.on_datagram(encode(Trigger(8), role=Role.UE, boot_id=5, seq=1, txn_id=40), None)
    first = echo()
    dg, to = t.sent[-1]
    assert to == addr["ue"] and dg.txn_id == 40 and dg.message == TrialReady(8, 1, dg.message.label)
    ctl.on_datagram(encode(Feedback(8, 1, True), role=Role.UE, boot_id=5, seq=2, txn_id=41), None)
    second = echo()
    assert not np.array_equal(first.states, second.states)  # the next subgroup flipped
    dg, _ = t.sent[-1]
    assert dg.txn_id == 41 and type(dg.message) is TrialReady and dg.message.trial == 2


class RawTransport:
    """A transport that keeps what a node sends, as bytes."""

    def __init__(self):
        self.sent = []

    def sendto(self, data, addr):
        self.sent.append((data, addr))


async def test_the_txn_bound_retransmits_matches_replies_and_answers_duplicates_from_its_cache(monkeypatch):
    """The txn bound's controller: its Apply is a transaction (retransmitted, a reply with another
    txn id ignored), and a retransmitted Trigger is answered with the same bytes, not served again."""
    from ris_core.protocol import Applied, Apply, Role, TrialReady, Trigger, decode, encode
    from ris_testbed import benchbounds
    from ris_testbed.bench import _loop_config

    monkeypatch.setattr(benchbounds._Txns, "RTO_S", 0.005)
    cfg = _loop_config((1, 1), 3)
    t = RawTransport()
    ctl, on_datagram = benchbounds._txn_node("ctl", cfg, t, NODE_ADDR, Role.CONTROLLER)

    def last():
        data, to = t.sent[-1]
        return decode(data), to

    ctl.start()
    apply, to = last()
    assert to == NODE_ADDR["ris"] and type(apply.message) is Apply
    echo = Applied.echo(apply.message)
    on_datagram(encode(echo, role=Role.EMULATOR, boot_id=3, seq=1, txn_id=apply.txn_id ^ 1), None)
    assert not ctl.configured.done() and len(t.sent) == 1  # matched nothing: not a reply to us
    await asyncio.sleep(0.05)
    again, _ = last()  # retransmitted: same transaction, a fresh seq
    assert again.txn_id == apply.txn_id and again.seq > apply.seq and again.message == apply.message
    on_datagram(encode(echo, role=Role.EMULATOR, boot_id=3, seq=2, txn_id=apply.txn_id), None)
    assert ctl.configured.done()

    trigger = encode(Trigger(8), role=Role.UE, boot_id=5, seq=1, txn_id=40)
    on_datagram(trigger, None)
    second, _ = last()
    assert type(second.message) is Apply and second.txn_id != apply.txn_id
    on_datagram(encode(Applied.echo(second.message), role=Role.EMULATOR, boot_id=3, seq=3, txn_id=second.txn_id),
                None)
    reply, to = t.sent[-1]
    assert to == NODE_ADDR["ue"] and decode(reply).txn_id == 40 and type(decode(reply).message) is TrialReady
    sent = len(t.sent)
    on_datagram(trigger, None)  # the UE did not hear the reply and asks again
    assert t.sent[sent:] == [(reply, NODE_ADDR["ue"])]  # the cached bytes; no second Apply
