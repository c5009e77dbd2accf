"""The ue-agent's records written in groups (ris_core/records/groups.py): a crash at any step of a group's
write, a torn line included, leaves files that the resume checks (ris_core/records/resume.py) accept, it
loses only that group, and the resumed run's files are those of a run that never crashed. Then the
real processes: positions the agent counted are on disk within the window, a kill -9 loses nothing
older, and the resumed scan ends with the rows of an undisturbed one."""

from __future__ import annotations

import json
import time
from types import SimpleNamespace

import numpy as np
import pytest

from ris_core.config import load_config
from ris_core.records.rundir import run_id
from ris_core.records.results import KEPT_COLUMNS, RESULT_COLUMNS, TRACE_COLUMNS, CsvAppender, ScanLines
from ris_core.model.scan import scan_positions
from ris_core.records import groups as records_module
from ris_core.records.groups import GROUP_WINDOW_S, PositionRecords
from ris_core.records.resume import check_resume, prune_trace
from test_reliability_support import (
    DaemonSet, fast_config, reference_rows, rows, run_config, same_rows, start_three, status, wait_for, wait_positions,
)

THRESHOLD = -50.0
RUN_ID = 0x0123456789ABCDEF
GROUP = 4  # positions per group here (the agent's is GROUP_MAX_POSITIONS)


class Crash(Exception):
    """The process dies here."""


def _scan(cfg):
    """Made-up but well-formed records of every position: trials, rows and kept configurations."""
    positions = scan_positions(cfg)
    lines = ScanLines(cfg["controller"]["algorithm"], THRESHOLD, positions)
    rng = np.random.default_rng(3)
    kept = np.zeros(127, dtype=np.uint8)
    out = []
    for i in range(len(positions)):
        before = kept.copy()
        n = int(rng.integers(0, 3))
        trials = [SimpleNamespace(label=f"G1_{t}", worse=bool(t % 2), position_index=i, measured_dbm=-60.0 - t,
                                  reference_dbm=-61.0, truth_dbm=-59.5, trial=t + 1) for t in range(n)]
        if n:
            kept = kept.copy()
            kept[rng.integers(0, 127, 5)] ^= 1
        row = SimpleNamespace(position_index=i, truth_dbm=-55.0 - i / 10, measured_dbm=-55.5, trials=n)
        out.append((i, "".join(map(lines.trial_line, trials)), lines.position_line(row), kept, before))
    return out


def _open(out, append):
    return (CsvAppender(out / "trace.csv", TRACE_COLUMNS, append=append),
            CsvAppender(out / "results.csv", RESULT_COLUMNS, append=append),
            CsvAppender(out / "kept.csv", KEPT_COLUMNS, append=append))


def _write(out, scan, *, crash_at=None, torn=False, start=0, began=None, kept_row=None, monkeypatch=None):
    """Record ``scan[start:]`` in groups; with ``crash_at``, die at that write (after half its
    bytes when ``torn``). Returns how many writes there were."""
    files = _open(out, append=start > 0)
    if kept_row:
        files[2].append_text(kept_row)
    writes = [0]

    def step(real, name):
        def wrapped(*args):
            if writes[0] == crash_at:
                if torn and name != "json":
                    files[{"trace": 0, "results": 1, "kept": 2}[name]]._write_bytes(args[0][: len(args[0]) // 2].encode())
                raise Crash(name)
            writes[0] += 1
            return real(*args)
        return wrapped

    trace, results, kept_log = files
    for f, name in zip(files, ("trace", "results", "kept")):
        f.append_text = step(f.append_text, name)
    monkeypatch.setattr(records_module, "write_json_atomic", step(records_module.write_json_atomic, "json"))
    rec = PositionRecords(trace, results, kept_log, out / "kept.json", RUN_ID, window_s=3600.0, max_positions=GROUP)
    try:
        for k, (i, trace_text, line, kept, before) in enumerate(scan[start:]):
            rec.add(i, trace_text, line, kept, began if k == 0 and began is not None else before)
        rec.flush()
    finally:
        rec.close()
        for f in files:
            f.close()
        monkeypatch.undo()
    return writes[0]


def _configuration_at(path, n):
    """The configuration kept at each position, from kept.csv (the last row at or before it)."""
    at, current = [], None
    table = {int(r["position_index"]): r["kept"] for r in rows(path)}
    for p in range(n):
        current = table.get(p, current)
        at.append(current)
    return at


@pytest.mark.parametrize("torn", [False, True], ids=["between writes", "torn write"])
def test_a_crash_at_any_write_of_a_group_loses_that_group_only_and_resumes_to_the_same_files(
        tmp_path, monkeypatch, torn):
    cfg = fast_config(points=(3, 4))
    positions = scan_positions(cfg)
    scan = _scan(cfg)
    ref = tmp_path / "ref"
    ref.mkdir()
    total = _write(ref, scan, monkeypatch=monkeypatch)
    assert total >= 3 * (len(scan) // GROUP)  # trace, kept.json, results (and kept.csv) per group
    for crash_at in range(total):
        out = tmp_path / f"crash{crash_at}"
        out.mkdir()
        with pytest.raises(Crash):
            _write(out, scan, crash_at=crash_at, torn=torn, monkeypatch=monkeypatch)
        data = (out / "results.csv").read_bytes() if (out / "results.csv").exists() else b""
        recorded = max(0, data.count(b"\n") - 1)  # whole rows (a torn last line is none)
        checked = check_resume(out, cfg, positions, THRESHOLD, RUN_ID)  # refuses nothing a crash leaves
        assert checked.start == recorded
        # at most the group being written is lost: every whole group before it is on disk
        assert recorded >= (crash_at // 4) * GROUP - GROUP, (crash_at, recorded)
        if recorded:
            np.testing.assert_array_equal(checked.states, scan[recorded - 1][3])  # kept after the last
        prune_trace(out / "trace.csv", cfg["controller"]["algorithm"], THRESHOLD, recorded)
        _write(out, scan, start=recorded, began=checked.states, kept_row=checked.kept_row, monkeypatch=monkeypatch)
        for name in ("results.csv", "trace.csv"):
            assert (out / name).read_bytes() == (ref / name).read_bytes(), (crash_at, name)
        assert _configuration_at(out / "kept.csv", len(scan)) == _configuration_at(ref / "kept.csv", len(scan))


def test_recorded_positions_are_on_disk_within_the_window_and_a_kill9_loses_nothing_older(tmp_path):
    """The agent's own count of recorded positions (its status) reaches results.csv within the
    window; a kill -9 then loses no position counted a window before it, the files pass the
    resume checks, and the resumed scan ends with the rows of an undisturbed run."""
    cfg = fast_config(points=(6, 8), max_trials=12, emulator={"measurement_time_s": 0.002})
    path = run_config(cfg, tmp_path / "run.yaml")
    out = tmp_path / "out"
    with DaemonSet(path, tmp_path / "logs") as d:
        start_three(d, out, THRESHOLD)
        wait_positions(out, 2)
        seen = []  # (when the agent said it, positions it counted)
        while len(seen) < 20 and d.procs["ue_agent"].poll() is None:
            st = status(path, ("ue_agent",))["ue_agent"]
            if st is not None:
                seen.append((time.monotonic(), st["positions"]))
        counted = seen[-1][1]
        # on disk within the window (here with the machine's load as slack)
        wait_for(lambda: len(rows(out / "results.csv")) >= counted, 5.0, f"{counted} rows on disk")
        before_kill = max((n for t, n in seen if t <= time.monotonic() - 10 * GROUP_WINDOW_S), default=0)
        d.kill("ue_agent")
        on_disk = len(rows(out / "results.csv"))
        assert on_disk >= max(counted, before_kill), (on_disk, counted)
        total = len(scan_positions(cfg))
        if on_disk < total:
            manifest = json.loads((out / "run.json").read_text())
            checked = check_resume(out, load_config(path), scan_positions(cfg), THRESHOLD, run_id(manifest["run_hash"]))
            assert checked.start == on_disk
            d.start("ue_agent", "--threshold-dbm", str(THRESHOLD), "--out", str(out))
            assert d.wait("ue_agent", 120) == 0, d.tail("ue_agent")
    want, _ = reference_rows(path, tmp_path / "reference")
    assert same_rows(rows(out / "results.csv"), want)
