"""``ris-testbed bench``: the quick run, for real, produces every figure with sane values.

No timing is asserted here: the speed targets are the bench's to report (docs/benchmarks.md).
"""

import json
import math
import os
import statistics
import sys
from pathlib import Path

import pytest
import yaml

from ris_core.errors import RisTestbedError
from ris_testbed import bench
from ris_testbed.cli import main

PLAN = bench.BenchPlan.quick_plan()


def _children() -> set[int]:
    """Live child processes of this test process (zombies excluded)."""
    out = set()
    for entry in Path("/proc").iterdir():
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split() if entry.name.isdigit() else None
        except OSError:
            continue
        if fields and int(fields[1]) == os.getpid() and fields[0] != "Z":
            out.add(int(entry.name))
    if "forkserver" in sys.modules:  # daemons forked by the suite's zygote are its children, not ours
        zygotes, forked = sys.modules["forkserver"].children_in_place()
        out = (out - zygotes) | forked
    return out


def _positive(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    """One quick bench through the command line: its JSON, and the work directory it kept."""
    tmp = tmp_path_factory.mktemp("bench")
    out, work = tmp / "bench.json", tmp / "work"
    before = _children()
    assert main(["bench", "--quick", "--no-uvloop", "--json", str(out), "--workdir", str(work)]) == 0
    assert _children() <= before, "bench left processes behind"
    return json.loads(out.read_text()), work


def test_every_section_is_there(quick):
    r, _ = quick
    assert set(r) == {"machine", "quick", "targets", "goals", "codec", "cores", "loop", "monitor", "memory",
                      "simulator", "optimum", "point_memory"}
    assert r["quick"] is True and r["targets"] == bench.TARGETS and r["goals"] == bench.GOALS
    assert r["targets"]["loop_floor_ratio_max"] == 1.8 and "loop_trials_per_s_min" not in r["targets"]
    assert set(bench.CODEC_TRIAL_MESSAGES) <= set(r["codec"]["messages"])
    assert r["machine"]["nproc"] >= 1 and r["machine"]["python"].count(".") == 2


def test_cores_per_trial(quick):
    cores = quick[0]["cores"]
    assert set(cores) == {"controller", "ue", "emulator", "endpoint", "endpoint_auth"}
    for name in cores:
        assert cores[name]["trials"] == PLAN.core_trials, name
        assert _positive(cores[name]["us_per_trial"]), name
    # with the key every one of a trial's six datagrams carries its tag (what the auth row's extra
    # time pays for: one HMAC per datagram on each side); compared as bytes, as two timings on a
    # loaded machine can come out either way
    from ris_core.net.protocol import TAG_SIZE

    assert cores["endpoint_auth"]["bytes_per_trial"] == cores["endpoint"]["bytes_per_trial"] + 6 * TAG_SIZE

def test_loop_floor_and_ratio(quick):
    r, _ = quick
    assert list(r["loop"]) == ["asyncio"]  # --no-uvloop
    b = r["loop"]["asyncio"]
    assert len(b["rounds"]) == PLAN.rounds
    for rd in b["rounds"]:
        for part in ("floor", "floor_endpoint", "loop", "loop_auth"):
            assert rd[part]["trials"] == PLAN.loop_trials, part  # every position triggered, the full budget
            assert _positive(rd[part]["trials_per_s"]) and _positive(rd[part]["ms_per_trial"])
            assert rd[part]["trials_per_s"] == pytest.approx(1e3 / rd[part]["ms_per_trial"], rel=1e-2)
        assert (rd["loop"]["auth"], rd["loop_auth"]["auth"]) == (False, True)
        assert rd["floor"]["retransmissions"] == 0
        assert rd["ratio"] == pytest.approx(rd["floor"]["trials_per_s"] / rd["loop"]["trials_per_s"], rel=1e-2)
        assert rd["ratio_auth"] == pytest.approx(rd["floor"]["trials_per_s"] / rd["loop_auth"]["trials_per_s"],
                                                 rel=1e-2)
        assert rd["ratio_endpoint"] == pytest.approx(
            rd["floor"]["trials_per_s"] / rd["floor_endpoint"]["trials_per_s"], rel=1e-2)
    for key in ("ratio", "ratio_auth", "ratio_endpoint"):
        assert _positive(b[key])
        assert b[key] == pytest.approx(statistics.median(rd[key] for rd in b["rounds"]), abs=1e-3)
    assert _positive(b["floor_trials_per_s"]) and _positive(b["loop_auth_ms_per_trial"])


def test_the_loops_run_the_daemons_without_and_with_authentication(quick):
    _, work = quick
    plain = yaml.safe_load((work / "asyncio-1-loop" / "run-config.yaml").read_text())["network"]
    tagged = yaml.safe_load((work / "asyncio-1-loop_auth" / "run-config.yaml").read_text())["network"]
    assert plain["require_auth"] is False and plain["key_file"] is None
    assert tagged["require_auth"] is True and Path(tagged["key_file"]).stat().st_size > 0
    for name in ("loop", "loop_auth"):  # the figures came from the ue-agent's own report
        report = bench._scan_report(work / f"asyncio-1-{name}" / "logs" / "ue_agent.log")
        assert report["trials"] == PLAN.loop_trials and report["scan_s"] > 0


def test_memory_of_each_daemon(quick):
    mem = quick[0]["memory"]
    assert set(mem) == {"emulator", "controller", "ue_agent"}
    for name, m in mem.items():
        # a Python process with numpy loaded is tens of MB; anything < 5 MB means a wrong field
        assert 5 < m["vm_hwm_mb"] < 10_000, name


def test_memory_of_a_campaign_point(quick):
    (e,) = quick[0]["point_memory"]
    assert e["m"] == 1024 and e["positions"] == 6 * 8
    # a process with numpy and the controller loaded is tens of MB; a wrong field reads < 5 or GBs
    assert 20 < e["max_rss_mb"] < 1000 and _positive(e["wall_s"])
    assert "campaign point, M = 1024" in bench.format_table(quick[0])


def test_monitor_overhead_is_measured_in_interleaved_rounds_with_the_view_seeing_every_trial(quick):
    m = quick[0]["monitor"]
    assert len(m["rounds"]) == PLAN.monitor_rounds
    for rd in m["rounds"]:
        assert _positive(rd["with"]) and _positive(rd["without"])
        # the attached monitor really took the loop's telemetry: every trial, every position
        assert rd["monitor"]["trials"] == PLAN.loop_trials and rd["monitor"]["telemetry_batches"] > 0
        assert rd["monitor"]["positions_recorded"] == PLAN.loop_points[0] * PLAN.loop_points[1]
    # --quick's run without the view is its asyncio round's authenticated loop, not run twice
    assert m["without_from_rounds"] == 1 == PLAN.monitor_rounds and PLAN.monitor_without_from_rounds
    assert m["rounds"][0]["without"] == quick[0]["loop"]["asyncio"]["rounds"][0]["loop_auth"]["trials_per_s"]
    assert m["with_trials_per_s"] == statistics.median(rd["with"] for rd in m["rounds"])
    assert m["overhead_pct"] == pytest.approx(100 * (1 - m["with_trials_per_s"] / m["without_trials_per_s"]), abs=0.01)
    ratios = sorted(rd["with"] / rd["without"] for rd in m["rounds"])
    assert m["overhead_paired_pct"] == pytest.approx(100 * (1 - statistics.median(ratios)), abs=0.05)
    assert 5 < m["watch_vm_hwm_mb"] < 10_000
    assert "overhead of the live view" in bench.format_table(quick[0])


def test_simulator_and_optimum(quick):
    s = quick[0]["simulator"]
    assert s["positions"] == 6 * 8 and s["algorithm1_list"] == ["algorithm1"]
    assert _positive(s["algorithm1_s"]) and _positive(s["all_algorithms_s"])
    assert s["in_process_trials"] == PLAN.loop_trials and _positive(s["in_process_trials_per_s"])
    o = quick[0]["optimum"]
    assert [e["m"] for e in o["single"]] == [127, 1024, 4096, 16384]
    assert all(_positive(e["time_ms"]) for e in o["single"]) and _positive(o["scan"]["time_ms"])


def test_table_names_every_section_and_skips_a_core_a_result_lacks(quick):
    r, _ = quick
    text = bench.format_table(r)
    for word in ("codec", "controller core per trial", "ue core per trial", "emulator core per trial",
                 "endpoint core per trial", "endpoint (auth) core per trial", "floor: bare UDP", "floor through the endpoint cores",
                 "loop with authentication", "loop/floor", "ue_agent VmHWM", "simulator", "M = 16384"):
        assert word in text, word
    # a result from before the endpoint core existed, and from before the floor through it
    loops = {name: {k: v for k, v in b.items() if "endpoint" not in k} for name, b in r["loop"].items()}
    older = {**r, "cores": {**r["cores"], "endpoint": None, "endpoint_auth": None}, "loop": loops}
    assert "endpoint" not in bench.format_table(older)


def test_scan_report_is_read_from_a_json_log_among_other_lines(tmp_path):
    log = tmp_path / "ue_agent.log"
    log.write_text('ue-agent listening on 127.0.0.1:1\n{"event": "started"}\nnot json {\n'
                   '{"event": "scan_complete", "trials": 7, "scan_s": 0.5}\n')
    assert bench._scan_report(log)["trials"] == 7
    log.write_text('{"event": "started"}\n')
    with pytest.raises(RisTestbedError, match="no scan_complete"):
        bench._scan_report(log)


def test_rounds_below_one_is_a_usage_error(capsys):
    assert main(["bench", "--rounds", "0"]) == 2
    assert "--rounds must be >= 1" in capsys.readouterr().err


@pytest.mark.parametrize("use_uvloop,endpoint", [(False, False), (True, False), (False, True)])
def test_floor_alone_runs_every_trial_and_cleans_up(quick, use_uvloop, endpoint):
    if use_uvloop:  # a floor of its own: --quick runs none under uvloop
        pytest.importorskip("uvloop")
        before = _children()
        r = bench.bench_floor(50, warmup=5, use_uvloop=use_uvloop, endpoint=endpoint)
        assert _children() <= before
        trials = 50
    else:  # the quick bench's own asyncio floors, bench_floor as run_bench calls it; the quick
        # fixture saw every process it started stopped
        r = quick[0]["loop"]["asyncio"]["rounds"][0]["floor_endpoint" if endpoint else "floor"]
        trials = PLAN.loop_trials
    assert r["trials"] == trials and r["retransmissions"] == 0 and _positive(r["trials_per_s"])
    assert r["event_loop"] == ("uvloop" if use_uvloop else "asyncio")
    assert r["datagram_bytes"]["readings"] > r["datagram_bytes"]["measure"]  # the real sizes, not one size
