"""Records are checked, not trusted (issue 25): what a resumed ue-agent builds on.

Before this, a duplicated last row of results.csv, or one with ``trials`` = ``nan``, counted as a
position (exit 0, no warning, the next position never measured); a truncated, garbage, wrong-length,
empty or deleted kept.json was ignored and the run went on from another configuration; a row of
another strategy stayed in results.csv; and a refused resume still rewrote run.json.

Each case here corrupts a copy of one real interrupted run (three daemons, SIGTERM mid-scan) and
resumes it with the real ue-agent, in this process (it stops before it talks to any peer): exit 2,
one line naming the file (and the line), and every file of the run directory byte for byte as it
was. One case goes through the ue-agent's own process, then resumes the repaired run to the end.
"""

from __future__ import annotations

import copy
import json
import shutil
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from ris_core.config import load_config
from ris_core.model.mobility import TIMELINE_COLUMNS
from ris_core.records.results import MalformedRecord
from ris_core.records.rundir import RunDir, RunDirError, run_hash
from ris_core.model.scan import scan_positions
from ris_core.net.telemetry import encode_states
from ue_agent.daemon import main as ue_main
from ris_core.records.groups import GROUP_MAX_POSITIONS
from ris_core.records.resume import begin_run

from test_reliability_support import DaemonSet, fast_config, rows, run_config, start_three, wait_positions

THRESHOLD = -50.0


@dataclass
class Run:
    cfg: dict
    config_path: Path
    out: Path
    n: int  # positions recorded before the SIGTERM


@pytest.fixture(scope="module")
def interrupted(tmp_path_factory) -> Run:
    tmp = tmp_path_factory.mktemp("interrupted")
    cfg = fast_config(points=(3, 4), max_trials=12, emulator={"measurement_time_s": 0.004})
    path = run_config(cfg, tmp / "run.yaml")
    out = tmp / "out"
    with DaemonSet(path, tmp / "logs") as d:
        start_three(d, out, THRESHOLD)
        wait_positions(out, 3)
        d.procs["ue_agent"].send_signal(signal.SIGTERM)
        assert d.wait("ue_agent", 30) == 0, d.tail("ue_agent")
    n = len(rows(out / "results.csv"))
    assert 3 <= n <= 10, n  # room for one more row that is not a position of the scan
    assert json.loads((out / "run.json").read_text())["status"] == "interrupted"
    return Run(load_config(path), path, out, n)


def _copy(run: Run, tmp_path: Path) -> Path:
    out = tmp_path / "out"
    shutil.copytree(run.out, out)
    return out


def _files(out: Path) -> dict[str, bytes]:
    """Every file of the run directory (the lock included) and its bytes."""
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}


def _refused(run: Run, out: Path, tmp_path: Path, capsys) -> str:
    """Resume ``out`` with the real ue-agent (in this process): exit 2, one line, nothing changed.
    Its peers are not running: a resume that is not refused fails after 0.5 s without them."""
    cfg = copy.deepcopy(run.cfg)
    cfg["network"]["peer_timeout_s"] = 0.5  # not part of the run (its hash)
    path = run_config(cfg, tmp_path / "resume.yaml")
    before = _files(out)
    capsys.readouterr()
    code = ue_main(["--config", str(path), "--log-format", "json", "--threshold-dbm", str(THRESHOLD),
                    "--out", str(out), "--progress-s", "60"])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("{")]
    assert code == 2, (code, err[-800:])
    assert "Traceback" not in err and len(lines) == 1, lines
    assert _files(out) == before  # run.json, the lock and a torn line included
    return lines[0]


def _lines(path: Path) -> list[bytes]:
    return path.read_bytes().splitlines(keepends=True)


# --- results.csv ----------------------------------------------------------------------------------

def test_a_duplicated_last_row_is_refused_naming_its_line(interrupted, tmp_path, capsys):
    out = _copy(interrupted, tmp_path)
    res = out / "results.csv"
    res.write_bytes(res.read_bytes() + _lines(res)[-1])
    n = interrupted.n
    line = _refused(interrupted, out, tmp_path, capsys)
    assert f"{res}: line {n + 2}: position {n - 1} again (a duplicated row)" in line and "--fresh" in line


def test_a_row_with_trials_nan_is_refused(interrupted, tmp_path, capsys):
    out = _copy(interrupted, tmp_path)
    res = out / "results.csv"
    lines = _lines(res)
    lines[-1] = lines[-1].rsplit(b",", 1)[0] + b",nan\n"
    res.write_bytes(b"".join(lines))
    line = _refused(interrupted, out, tmp_path, capsys)
    assert f"{res}: line {interrupted.n + 1}: trials is not a whole number ('nan')" in line


def test_a_row_of_another_strategy_is_refused(interrupted, tmp_path, capsys):
    out = _copy(interrupted, tmp_path)
    res = out / "results.csv"
    n = interrupted.n
    x, y, z = scan_positions(interrupted.cfg)[n]
    res.write_bytes(res.read_bytes() + f"{x:.6f},{y:.6f},{z:.6f},random_max,-50.000000,-60.0,-60.1,3\n".encode())
    line = _refused(interrupted, out, tmp_path, capsys)
    assert f"{res}: line {n + 2}: a row of random_max at -50.000000, not of this run (algorithm1 at -50 dBm)" in line


def test_a_row_at_a_foreign_position_is_refused(interrupted, tmp_path, capsys):
    out = _copy(interrupted, tmp_path)
    res = out / "results.csv"
    lines = _lines(res)
    lines[2], lines[3] = lines[3], lines[2]  # positions 1 and 2 swapped: each at the other's place
    res.write_bytes(b"".join(lines))
    want = ", ".join(f"{v:g}" for v in scan_positions(interrupted.cfg)[1])
    line = _refused(interrupted, out, tmp_path, capsys)
    assert f"{res}: line 3: " in line and f"not position 1 of the scan ({want})" in line


def test_a_torn_last_line_is_still_dropped_and_a_checked_resume_goes_on_after_the_last_whole_row(
        interrupted, tmp_path):
    out = _copy(interrupted, tmp_path)
    res = out / "results.csv"
    res.write_bytes(res.read_bytes() + _lines(res)[-1][:15])  # a crash mid-write: no position
    trace = out / "trace.csv"  # ... whose trials were written before it: dropped, not refused
    cells = _lines(trace)[-1].decode().split(",")
    cells[2] = str(interrupted.n)
    trace.write_bytes(trace.read_bytes() + ",".join(cells).encode())
    kept = json.loads((out / "kept.json").read_text())
    rundir = RunDir(out).lock(claim=False)
    try:
        checked = begin_run(rundir, interrupted.cfg, scan_positions(interrupted.cfg), THRESHOLD, fresh=False)
    finally:
        rundir.close()
    assert checked.start == interrupted.n and checked.unrecorded_trials == 1
    assert checked.kept_row is None  # kept.csv already ends with the configuration kept.json names
    np.testing.assert_array_equal(checked.states, kept["kept"])
    manifest = json.loads((out / "run.json").read_text())
    assert manifest["status"] == "running" and len(manifest["resumed"]) == 1  # accepted: written now


# --- kept.json ------------------------------------------------------------------------------------

def _kept(out: Path) -> dict:
    return json.loads((out / "kept.json").read_text())


def _bad_kept(case: str, out: Path, n: int) -> str:
    """Spoil kept.json as ``case`` says; the words the refusal must say."""
    p = out / "kept.json"
    doc = _kept(out)
    if case == "truncated":
        p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
        return "not JSON"
    if case == "garbage":
        p.write_bytes(b"\x00\x13 not json at all")
        return "not JSON"
    if case == "wrong length":
        doc["kept"] = doc["kept"][:-1]
        p.write_text(json.dumps(doc))
        return f"kept: {len(doc['kept'])} values, the board has {len(doc['kept']) + 1} elements"
    if case == "empty":
        p.write_bytes(b"")
        return "empty"
    if case == "deleted":
        p.unlink()
        return f"missing, but results.csv records {n} positions"
    if case == "another run":
        doc["run_id"] = "0123456789abcdef"
        p.write_text(json.dumps(doc))
        return "run_id '0123456789abcdef' is another run's"
    if case in ("later after a torn line", "two later"):
        # a torn results line, and kept.json ahead of the rows: a crash before the row leaves it
        # one position ahead only with the configuration that position began from (kept_before)
        res = out / "results.csv"
        res.write_bytes(res.read_bytes() + _lines(res)[-1][:20])
        doc["after_position"] = n if case == "later after a torn line" else n + 1
        if case == "later after a torn line":
            doc.pop("kept_before", None)
        else:  # a group that begins after a position results.csv does not hold (none is written so)
            doc["first_position"], doc["log"] = n + 1, []
        p.write_text(json.dumps(doc))
        return f"after_position {doc['after_position']}, but the last position results.csv records is {n - 1}"
    raise AssertionError(case)


@pytest.mark.parametrize("case", ["truncated", "garbage", "wrong length", "empty", "deleted", "another run",
                                  "later after a torn line", "two later"])
def test_a_bad_kept_json_is_refused_and_nothing_is_rewritten(interrupted, tmp_path, capsys, case):
    out = _copy(interrupted, tmp_path)
    said = _bad_kept(case, out, interrupted.n)
    line = _refused(interrupted, out, tmp_path, capsys)
    assert f"{out / 'kept.json'}: " in line and said in line and "--fresh" in line, line


def test_kept_json_one_ahead_with_its_starting_configuration_resumes_from_that_one(interrupted, tmp_path):
    """The crash window between kept.json and the results row: the position is measured again,
    from exactly the configuration it began from."""
    out = _copy(interrupted, tmp_path)
    doc = _kept(out)
    assert doc["after_position"] == interrupted.n - 1 and len(doc["kept_before"]) == len(doc["kept"])
    began = [(s + 1) % len(interrupted.cfg["scenario"]["ris"]["alphabet"]) for s in doc["kept"]]  # not `kept`
    # (the group the crash took begins at the first unrecorded position: ris_core/records/groups.py)
    doc.update(after_position=interrupted.n, first_position=interrupted.n, kept=[0] * len(began), kept_before=began,
               log=[])
    (out / "kept.json").write_text(json.dumps(doc))
    log = out / "kept.csv"  # without rows that would contradict `began`
    log.write_bytes(_lines(log)[0])
    rundir = RunDir(out).lock(claim=False)
    try:
        checked = begin_run(rundir, interrupted.cfg, scan_positions(interrupted.cfg), THRESHOLD, fresh=False)
    finally:
        rundir.close()
    assert checked.start == interrupted.n
    np.testing.assert_array_equal(checked.states, began)
    assert checked.kept_row == f"{interrupted.n - 1},{encode_states(began)}\n"


# --- trace.csv and kept.csv -----------------------------------------------------------------------

@pytest.mark.parametrize("case", ["foreign", "beyond", "missing trial"])
def test_trace_rows_that_do_not_match_results_are_refused(interrupted, tmp_path, capsys, case):
    out = _copy(interrupted, tmp_path)
    trace = out / "trace.csv"
    lines = _lines(trace)
    n = interrupted.n
    if case == "foreign":
        trace.write_bytes(trace.read_bytes() + lines[-1].replace(b"algorithm1,", b"random_max,", 1))
        said = f"line {len(lines) + 1}: a row of random_max"
    elif case == "beyond":
        # beyond the one group of unrecorded positions a crash can leave (ris_core/records/groups.py)
        cells = lines[-1].decode().split(",")
        cells[2] = str(n + GROUP_MAX_POSITIONS)
        trace.write_bytes(trace.read_bytes() + ",".join(cells).encode())
        said = (f"line {len(lines) + 1}: a trial of position {n + GROUP_MAX_POSITIONS}, but results.csv records "
                f"positions 0-{n - 1}")
    else:
        per = [int(r["trials"]) for r in rows(out / "results.csv")]
        i = next(k for k, t in enumerate(per) if t)  # a position that adapted
        first = next(k for k, ln in enumerate(lines[1:], start=1) if ln.split(b",")[2] == str(i).encode())
        trace.write_bytes(b"".join(lines[:first] + lines[first + 1:]))
        said = f"{per[i] - 1} trial rows of position {i}, where results.csv line {i + 2} records {per[i]} trials"
    line = _refused(interrupted, out, tmp_path, capsys)
    assert f"{trace}: " in line and said in line, line


def test_a_kept_csv_row_naming_an_unrecorded_position_is_refused(interrupted, tmp_path, capsys):
    out = _copy(interrupted, tmp_path)
    log = out / "kept.csv"
    last = _lines(log)[-1].decode()
    log.write_bytes(log.read_bytes() + f"{interrupted.n + 3},{last.split(',')[1]}".encode())
    line = _refused(interrupted, out, tmp_path, capsys)
    assert f"{log}: line {len(_lines(log))}: position {interrupted.n + 3}, but results.csv records " in line


def _other_states(run: Run, out: Path) -> str:
    kept = np.asarray(_kept(out)["kept"])
    return encode_states((kept + 1) % len(run.cfg["scenario"]["ris"]["alphabet"]))  # not the kept one


def test_a_kept_csv_row_a_crash_took_is_written_again_and_a_contradicting_one_is_refused(
        interrupted, tmp_path, capsys):
    out = _copy(interrupted, tmp_path)
    n = interrupted.n
    log = out / "kept.csv"
    header = _lines(log)[0]
    whole = log.read_bytes()

    def checked_resume():
        rundir = RunDir(out).lock(claim=False)
        try:
            return begin_run(rundir, interrupted.cfg, scan_positions(interrupted.cfg), THRESHOLD, fresh=False)
        finally:
            rundir.close()

    # written in groups: the last group's rows lost between results.csv and kept.csv are the ones
    # kept.json holds, and written again they make kept.csv what it was
    doc = _kept(out)
    # the last group as one that begins at kept.csv's last row (the group's first change)
    last_row = _lines(log)[-1].decode().strip().split(",")
    first = int(last_row[0])
    assert last_row[1] == encode_states(doc["kept"])
    doc.update(first_position=first, log=[[first, last_row[1]]])
    (out / "kept.json").write_text(json.dumps(doc))
    log.write_bytes(header + b"".join(ln for ln in _lines(log)[1:] if int(ln.split(b",")[0]) < first))
    checked = checked_resume()
    assert checked.kept_row and log.read_bytes() + checked.kept_row.encode() == whole
    # a kept.json of one position at a time (no group log): the row of position n - 1 lost, the
    # last one older
    (out / "kept.json").write_text(json.dumps({k: v for k, v in doc.items() if k not in ("log", "first_position")}))
    log.write_bytes(header + f"0,{_other_states(interrupted, out)}\n".encode())
    assert checked_resume().kept_row == f"{n - 1},{encode_states(_kept(out)['kept'])}\n"
    # a row of the last recorded position that kept.json contradicts
    log.write_bytes(header + f"{n - 1},{_other_states(interrupted, out)}\n".encode())
    line = _refused(interrupted, out, tmp_path, capsys)
    assert f"{log}: line 2: position {n - 1} keeps another configuration than {out / 'kept.json'}" in line


# --- a continuous scan is never resumed: refused, nothing rewritten --------------------------------

def test_a_refused_continuous_resume_leaves_run_json_as_it_was(tmp_path):
    cfg = fast_config(scan={"mode": "continuous"})
    out = tmp_path / "moving"
    with RunDir(out) as rd:
        assert rd.begin(cfg, THRESHOLD, "algorithm1", fresh=False) is False
    (out / "timeline.csv").write_text(",".join(TIMELINE_COLUMNS) + "\n")
    before = _files(out)
    rundir = RunDir(out).lock(claim=False)
    try:
        with pytest.raises(RunDirError, match="continuous scan already, which cannot be resumed"):
            begin_run(rundir, cfg, scan_positions(cfg), THRESHOLD, fresh=False)
    finally:
        rundir.close()
    assert _files(out) == before
    assert json.loads((out / "run.json").read_text())["run_hash"] == run_hash(cfg, THRESHOLD, "algorithm1")


# --- end to end: the ue-agent's own process; the repaired run then resumes to the end ---------------

def test_the_ue_agent_refuses_a_duplicated_row_then_resumes_the_repaired_run_to_the_end(interrupted, tmp_path):
    out = _copy(interrupted, tmp_path)
    res = out / "results.csv"
    clean = res.read_bytes()
    res.write_bytes(clean + _lines(res)[-1])
    before = _files(out)
    run = subprocess.run([sys.executable, "-m", "ue_agent.daemon", "--config", str(interrupted.config_path),
                          "--log-format", "json", "--threshold-dbm", str(THRESHOLD), "--out", str(out)],
                         capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL)
    lines = [ln for ln in run.stderr.splitlines() if ln.strip() and not ln.startswith("{")]
    assert run.returncode == 2 and "Traceback" not in run.stderr and len(lines) == 1, run.stderr[-800:]
    assert f"{res}: line {interrupted.n + 2}: position {interrupted.n - 1} again" in lines[0]
    assert _files(out) == before  # every file, run.json and the lock included
    res.write_bytes(clean)  # repaired: the same run resumes after its last position
    with DaemonSet(interrupted.config_path, tmp_path / "logs") as d:
        start_three(d, out, THRESHOLD)
        assert d.wait("ue_agent", 120) == 0, d.tail("ue_agent")
    got = rows(res)
    assert res.read_bytes().startswith(clean) and len(got) == 12
    xyz = np.array([[float(r[k]) for k in ("x_m", "y_m", "z_m")] for r in got])
    assert np.allclose(xyz, scan_positions(interrupted.cfg), atol=1e-6)  # each position once, in order
    trace = rows(out / "trace.csv")
    assert [sum(1 for t in trace if int(t["position_index"]) == i) for i in range(12)] == [
        int(r["trials"]) for r in got]
    assert json.loads((out / "run.json").read_text())["status"] == "complete"
