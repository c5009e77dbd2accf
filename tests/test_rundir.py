"""A run directory is a record (ris_core/records/rundir.py) and result files survive faults
(ris_core/records/results.py): the unit-level half; tests/test_run_record.py runs the daemons."""

from __future__ import annotations

import copy
import csv
import errno
import json
import os

import pytest

from daemon_harness import small_config
from ris_core.errors import ConfigError
from ris_core.records.results import (
    RESULT_COLUMNS, TRACE_COLUMNS, CsvAppender, MalformedRecord, RecordError, read_records, write_json_atomic,
)
from ris_core.records.rundir import MANIFEST, RunDir, RunDirError, run_hash
from ris_core.records.resume import prune_trace, recorded_positions

ROW = "0.340000,0.000000,0.000000,algorithm1,-60.000000,-55.000000,-55.100000,12\n"
HEADER = ",".join(RESULT_COLUMNS) + "\n"
SCAN = [[0.34, 0.0, 0.0], [0.34, 0.06, 0.0], [0.34, 0.12, 0.0]]  # ROW is position 0 of this scan


# --- the hash -------------------------------------------------------------------------------------

def test_run_hash_ignores_addresses_ports_timeouts_and_paths_but_not_what_is_measured():
    cfg = small_config()
    base = run_hash(cfg, -60.0, "algorithm1")
    moved = copy.deepcopy(cfg)
    moved["network"]["controller"] = {"host": "10.0.0.2", "port": 1234}
    moved["network"].update(rto_s=0.3, key_file="/elsewhere.key", peer_timeout_s=5.0)
    moved["controller"].update(state_file="/var/x.json", ue_timeout_s=99.0)
    moved["controller"]["codebook"]["cache_dir"] = "/tmp/c"
    moved["emulator"]["measurement_time_s"] = 0.5
    moved["_source"] = "/some/other.yaml"
    assert run_hash(moved, -60.0, "algorithm1") == base
    assert run_hash(cfg, -65.0, "algorithm1") != base
    assert run_hash(cfg, -60.0, "random_max") != base
    for section, key, value in (("scan", "step_m", 0.03), ("controller", "seed", 7), ("sounder", "seed", 9)):
        other = copy.deepcopy(cfg)
        other[section][key] = value
        assert run_hash(other, -60.0, "algorithm1") != base, key


# --- resume only the same run ---------------------------------------------------------------------

def _begin(out, cfg, threshold, fresh=False):
    with RunDir(out) as rd:
        return rd.begin(cfg, threshold, "algorithm1", fresh=fresh), rd.moved_to


def test_another_threshold_is_refused_in_one_line_and_fresh_moves_the_run_aside(tmp_path):
    cfg, out = small_config(), tmp_path / "run2"
    assert _begin(out, cfg, -60.0) == (False, None)
    (out / "results.csv").write_text(HEADER + ROW)
    manifest = json.loads((out / MANIFEST).read_text())
    assert manifest["status"] == "running" and manifest["threshold_dbm"] == -60.0
    assert manifest["run_hash"] == run_hash(cfg, -60.0, "algorithm1") and manifest["host"] and manifest["started"]
    assert set(manifest["seeds"]) == {"impairments", "controller", "sounder", "experiment"}
    assert _begin(out, cfg, -60.0) == (True, None)  # the same run resumes
    with pytest.raises(RunDirError) as err:
        _begin(out, cfg, -65.0)
    text = str(err.value)
    assert "\n" not in text and "threshold_dbm -60.0 -> -65.0" in text and "--fresh" in text
    assert (out / "results.csv").read_text() == HEADER + ROW  # untouched
    (out / "logs").mkdir()  # what other processes keep beside the run (a demo's logs) stays
    (out / "logs" / "ue_agent.log").write_text("x\n")
    resumed, moved = _begin(out, cfg, -65.0, fresh=True)
    assert not resumed and moved is not None and moved.parent == out.parent
    assert (moved / "results.csv").read_text() == HEADER + ROW  # moved, never deleted
    assert sorted(p.name for p in moved.iterdir()) == ["results.csv", "run.json"]
    assert not (out / "results.csv").exists() and (out / "logs" / "ue_agent.log").read_text() == "x\n"
    assert json.loads((out / MANIFEST).read_text())["threshold_dbm"] == -65.0


def test_a_directory_from_before_run_json_is_refused_like_another_run(tmp_path):
    out = tmp_path / "old"
    out.mkdir()
    (out / "results.csv").write_text(HEADER + ROW)
    with pytest.raises(RunDirError, match="without a run.json.*--fresh"):
        _begin(out, small_config(), -60.0)
    resumed, moved = _begin(out, small_config(), -60.0, fresh=True)
    assert (moved / "results.csv").read_text() == HEADER + ROW


def test_one_owner_per_run_directory(tmp_path):
    first = RunDir(tmp_path / "r").lock()
    try:
        with pytest.raises(RunDirError, match=f"another process \\(pid {os.getpid()}\\)"):
            RunDir(tmp_path / "r").lock()
        assert sorted(p.name for p in (tmp_path / "r").iterdir()) == [".lock"]  # nothing else touched
    finally:
        first.close()
    RunDir(tmp_path / "r").lock().close()  # released


# --- nothing malformed counts as recorded ---------------------------------------------------------

def test_a_torn_last_line_is_dropped_and_not_counted(tmp_path):
    p = tmp_path / "results.csv"
    p.write_text(HEADER + ROW + ROW[:20])
    assert recorded_positions(p, "algorithm1", -60.0, SCAN) == 1


@pytest.mark.parametrize("line, what", [
    ("garbage\n", "1 cells"),
    (ROW.replace("-55.000000", "abc"), "power_dbm is not a number"),
    (ROW.replace("-60.000000", "nan"), "threshold_dbm is not a number"),
])
def test_a_malformed_whole_line_is_one_error_naming_file_and_line(tmp_path, line, what):
    p = tmp_path / "results.csv"
    p.write_text(HEADER + ROW + line + ROW)
    with pytest.raises(MalformedRecord) as err:
        recorded_positions(p, "algorithm1", -60.0, SCAN)
    assert f"{p}: line 3: " in str(err.value) and what in str(err.value) and "\n" not in str(err.value)
    assert isinstance(err.value, ConfigError)  # the shells: one line, exit 2


def test_non_utf8_and_a_bad_position_index_in_trace_csv_are_named(tmp_path):
    p = tmp_path / "results.csv"
    p.write_bytes(HEADER.encode() + b"\xff\xfe,1\n")
    with pytest.raises(MalformedRecord, match="line 2: not UTF-8"):
        recorded_positions(p, "algorithm1", -60.0, SCAN)
    t = tmp_path / "trace.csv"
    good = "algorithm1,-60.000000,0,0.34,0,0,1,g,0,-55,-56,1,-55\n"
    t.write_text(",".join(TRACE_COLUMNS) + "\n" + good + good.replace(",0,0.34", ",x1,0.34"))
    with pytest.raises(MalformedRecord, match="line 3: position_index is not a whole number"):
        prune_trace(t, "algorithm1", -60.0, 0)


def test_an_unreadable_record_is_one_error_naming_it(tmp_path):
    p = tmp_path / "results.csv"
    p.mkdir()  # read_bytes: IsADirectoryError, as a permission error would be (root reads anything)
    with pytest.raises(MalformedRecord, match=f"{p}: unreadable"):
        recorded_positions(p, "algorithm1", -60.0, SCAN)


# --- files that survive faults --------------------------------------------------------------------

def test_a_failed_append_leaves_no_torn_line_and_keeps_every_row(tmp_path, monkeypatch):
    """ENOSPC half-way through a batch: the half written is cut off, the error names the file."""
    p = tmp_path / "results.csv"
    app = CsvAppender(p, RESULT_COLUMNS)
    app.append_text(ROW)
    real_write = os.write

    def half_then_full(fd, data):
        if fd == app._fd:
            real_write(fd, bytes(data)[: len(data) // 2])
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(fd, data)

    monkeypatch.setattr(os, "write", half_then_full)
    with pytest.raises(RecordError) as err:
        app.append_text(ROW * 3)
    monkeypatch.undo()
    assert str(p) in str(err.value) and "No space left" in str(err.value)
    assert p.read_text() == HEADER + ROW
    app.append_text(ROW)  # the appender is still usable once there is space again
    app.close()
    assert list(csv.DictReader(p.open())) and p.read_text() == HEADER + ROW + ROW


def test_an_atomic_write_that_fails_keeps_the_old_file_and_names_the_new(tmp_path, monkeypatch):
    p = tmp_path / "state.json"
    write_json_atomic(p, {"a": 1})

    def fail(*a, **k):
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(os, "fsync", fail)
    with pytest.raises(RecordError, match=f"cannot write {p}: Input/output error"):
        write_json_atomic(p, {"a": 2})
    monkeypatch.undo()
    assert json.loads(p.read_text()) == {"a": 1}
    assert [x.name for x in tmp_path.iterdir()] == ["state.json"]  # no temporary file left


def test_read_records_of_a_file_written_by_the_appender(tmp_path):
    p = tmp_path / "r.csv"
    with CsvAppender(p, RESULT_COLUMNS) as app:
        app.append([[0.34, 0.0, 0.0, "algorithm1", -60.0, -55.0, None, 3]])
    assert read_records(p, RESULT_COLUMNS, numeric=("measured_dbm",))[0]["trials"] == "3"
