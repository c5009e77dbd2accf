"""What a resumed ue-agent builds on, checked before anything in the run directory is written.

A resume goes on after the last position ``results.csv`` records, from the configuration
``kept.json`` says the controller kept after it. Both are records, and records are checked, not
trusted: row i of results.csv must be position i of the scan, of this run's strategy and
threshold, with finite numbers and a whole number of trials; trace.csv holds this run's trials,
in scan order, as many per recorded position as results.csv says (plus, after a crash between the
two appends, those of the next position, which the resume drops); kept.csv names recorded
positions only, its row of the last one agreeing with kept.json (a row a crash took between
results.csv and kept.csv is written again); kept.json is this run's, has one state per element and names the last recorded
position. Anything else raises :class:`MalformedRecord`: one line naming the file (and the line),
exit 2, and nothing rewritten, ``run.json`` included (:meth:`RunDir.decide` writes nothing).

A torn last line (a crash mid-write) is no record and is dropped, as before. Per position the
agent writes trace.csv, then kept.json, then results.csv (then kept.csv), and kept.json carries
the configuration the position was measured from too (``kept_before``): a crash between kept.json
and the results row leaves kept.json one position ahead, and the resume goes on from exactly the
configuration the interrupted position started from.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ris_core.model.mobility import is_continuous
from ris_core.records.results import KEPT_COLUMNS, RESULT_COLUMNS, TRACE_COLUMNS, MalformedRecord, read_records, write_atomic
from ris_core.records.rundir import RunDir, RunDirError, run_id
from ris_core.model.signal_model import layout_from_config
from ris_core.net.telemetry import encode_states

from .groups import GROUP_MAX_POSITIONS

__all__ = ["Resume", "begin_run", "check_resume", "recorded_positions", "prune_trace", "kept_after", "kept_record"]

_FIX = "fix or remove the line, or start a new run (--fresh)"
_NEW_RUN = "start a new run (--fresh)"
# cells hold 6 decimals (ris_core.records.results.fmt): the scan's value to within half the last digit
_TOL = 1e-6


@dataclass(frozen=True)
class Resume:
    """Where a checked resume goes on: position ``start``, from ``states`` (None: the run's seeded
    initial configuration, as a new run)."""

    start: int
    states: np.ndarray | None
    unrecorded_trials: int = 0  # trace.csv rows of position ``start`` (for prune_trace to drop)
    kept_row: str | None = None  # kept.csv's lines a crash took (the last group's), written again


def _ours(row: dict, strategy: str, threshold: float) -> bool:
    cell = row["threshold_dbm"]
    return row["strategy"] == strategy and cell != "" and math.isclose(float(cell), threshold, abs_tol=_TOL)


def _foreign(where: str, row: dict, strategy: str, threshold: float) -> MalformedRecord:
    return MalformedRecord(f"{where}a row of {row['strategy'] or '<no strategy>'} at "
                           f"{row['threshold_dbm'] or '<no threshold>'}, not of this run ({strategy} at "
                           f"{threshold:g} dBm); {_FIX}")


def _xyz(row: dict) -> tuple[float, float, float] | None:
    try:
        return float(row["x_m"]), float(row["y_m"]), float(row["z_m"])
    except ValueError:  # an empty cell (read_records refuses anything else that is not a number)
        return None


def _at(xyz, position_m) -> bool:
    return xyz is not None and all(abs(a - float(b)) <= _TOL for a, b in zip(xyz, position_m))


def result_rows(path: Path, strategy: str, threshold: float, positions_m) -> list[dict]:
    """The rows of results.csv, each checked to be position i of the scan of this run."""
    rows = read_records(path, RESULT_COLUMNS, numeric=("x_m", "y_m", "z_m", "threshold_dbm", "power_dbm",
                                                       "measured_dbm"), integer=("trials",))
    for i, row in enumerate(rows):
        where = f"{path}: line {i + 2}: "  # read_records refuses every line it does not return
        if not _ours(row, strategy, threshold):
            raise _foreign(where, row, strategy, threshold)
        if i >= len(positions_m):
            raise MalformedRecord(f"{where}one row more than the scan's {len(positions_m)} positions; {_FIX}")
        xyz = _xyz(row)
        if not _at(xyz, positions_m[i]):
            want = ", ".join(f"{float(v):g}" for v in positions_m[i])
            if i and _at(xyz, positions_m[i - 1]):
                what = f"position {i - 1} again (a duplicated row), where position {i} ({want}) belongs"
            else:
                got = "no position" if xyz is None else "(" + ", ".join(f"{v:g}" for v in xyz) + ")"
                what = f"{got}, not position {i} of the scan ({want})"
            raise MalformedRecord(f"{where}{what}; {_FIX}")
    return rows


def recorded_positions(path: Path, strategy: str, threshold: float, positions_m) -> int:
    """How many positions of this run ``results.csv`` holds: row i is position i of the scan
    (``positions_m``, N x 3), of this strategy and threshold, with finite numbers, else
    ``MalformedRecord`` naming the file and line. A torn last line is dropped (not counted)."""
    return len(result_rows(path, strategy, threshold, positions_m))


def check_trace(path: Path, strategy: str, threshold: float, trials: list[int]) -> int:
    """trace.csv holds this run's trials in scan order, ``trials[i]`` of recorded position i,
    and at most those of the next group of positions (ris_core/records/groups.py: written before their
    results rows, then the crash): how many of those there are."""
    rows = read_records(path, TRACE_COLUMNS, numeric=("threshold_dbm", "x_m", "y_m", "z_m", "measured_dbm",
                                                      "reference_dbm", "power_dbm"),
                        integer=("position_index", "trial"))
    start = len(trials)
    counts = [0] * (start + GROUP_MAX_POSITIONS)
    last = 0
    for number, row in enumerate(rows, start=2):
        where = f"{path}: line {number}: "
        if not _ours(row, strategy, threshold):
            raise _foreign(where, row, strategy, threshold)
        i = int(row["position_index"])
        if i < last:
            raise MalformedRecord(f"{where}a trial of position {i} after one of position {last}; {_FIX}")
        if i >= start + GROUP_MAX_POSITIONS:  # more than the one group a crash can leave unrecorded
            raise MalformedRecord(f"{where}a trial of position {i}, but results.csv records positions 0-{start - 1} "
                                  f"only; {_FIX}" if start else f"{where}a trial of position {i}, but results.csv "
                                  f"records no position; {_FIX}")
        counts[i] += 1
        last = i
    for i, want in enumerate(trials):
        if counts[i] != want:
            raise MalformedRecord(f"{path}: {counts[i]} trial rows of position {i}, where results.csv line {i + 2} "
                                  f"records {want} trials; {_NEW_RUN}")
    return sum(counts[start:])


def check_kept_log(path: Path, start: int, num_elements: int, num_states: int) -> list[tuple[int, dict]]:
    """kept.csv (written after the results rows) names recorded positions, in order, each with
    one state per element: its rows (line number, row)."""
    rows = read_records(path, KEPT_COLUMNS, integer=("position_index",))
    last = -1
    for number, row in enumerate(rows, start=2):
        where = f"{path}: line {number}: "
        i = int(row["position_index"])
        if i >= start or i <= last:
            raise MalformedRecord(f"{where}position {i}, " + (f"after position {last}" if i <= last else
                                  f"but results.csv records {start} positions") + f"; {_FIX}")
        if not _states_text_ok(row["kept"], num_elements, num_states):
            raise MalformedRecord(f"{where}not {num_elements} element states (one hex digit each, below "
                                  f"{num_states}); {_FIX}")
        last = i
    return list(enumerate(rows, start=2))


def _states_text_ok(text: str, num_elements: int, num_states: int) -> bool:
    try:
        return len(text) == num_elements and all(int(c, 16) < num_states for c in text)
    except ValueError:
        return False


def _states(path: Path, key: str, value, num_elements: int, num_states: int) -> np.ndarray:
    if (not isinstance(value, list) or len(value) != num_elements
            or not all(type(v) is int and 0 <= v < num_states for v in value)):
        n = len(value) if isinstance(value, list) else None
        what = f"{n} values" if n is not None and n != num_elements else "not a list of element states"
        raise MalformedRecord(f"{path}: {key}: {what}, the board has {num_elements} elements of "
                              f"{num_states} states; restore the file or {_NEW_RUN}")
    return np.asarray(value, dtype=np.uint8)


def kept_after(path: Path, run_id: int, start: int, num_elements: int, num_states: int) -> np.ndarray | None:
    """:func:`kept_record`'s configuration only."""
    return kept_record(path, run_id, start, num_elements, num_states)[0]


def kept_record(path: Path, run_id: int, start: int, num_elements: int,
                num_states: int) -> tuple[np.ndarray | None, list[tuple[int, str]] | None]:
    """The configuration a resume at position ``start`` goes on from, as kept.json records it
    (None at position 0: the run's initial one), and the kept.csv rows of recorded positions in
    the group it describes (None: a kept.json of one position at a time, which has none).

    kept.json describes the last group written (ris_core/records/groups.py): positions ``first_position``
    to ``after_position``, the configuration kept after the last (``kept``), the one the group
    began from (``kept_before``) and each change in between (``log``). It must parse, be this
    run's, hold one state per element, and its group must end at ``start - 1`` or hold ``start``
    (a crash before the group's results rows, or a power cut amid them): then the configuration
    after ``start - 1`` is the group's last change before ``start``, else the one it began from.
    A kept.json of one position at a time has no ``first_position`` (its group is that position)
    and no ``log``. Anything else is ``MalformedRecord``."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        if start == 0:
            return None, None
        raise MalformedRecord(f"{path}: missing, but results.csv records {start} positions: the configuration "
                              f"kept after position {start - 1} is unknown; restore the file or {_NEW_RUN}") from None
    except OSError as exc:
        raise MalformedRecord(f"{path}: unreadable ({exc.strerror}); {_NEW_RUN}") from None
    try:
        doc = json.loads(data.decode("utf-8"))
    except UnicodeDecodeError:
        raise MalformedRecord(f"{path}: not UTF-8 text; restore the file or {_NEW_RUN}") from None
    except json.JSONDecodeError as exc:
        what = "empty" if not data.strip() else f"line {exc.lineno}: not JSON ({exc.msg})"
        raise MalformedRecord(f"{path}: {what}; restore the file or {_NEW_RUN}") from None
    if not isinstance(doc, dict) or not {"run_id", "after_position", "kept"} <= set(doc):
        raise MalformedRecord(f"{path}: not the kept configuration this project writes (run_id, after_position, "
                              f"kept); restore the file or {_NEW_RUN}")
    if doc["run_id"] != f"{run_id:016x}":
        raise MalformedRecord(f"{path}: run_id {str(doc['run_id'])[:20]!r} is another run's (this run is "
                              f"{run_id:016x}); restore the file or {_NEW_RUN}")
    after = doc["after_position"]
    first = doc.get("first_position", after)
    log = doc.get("log")
    # the group this kept.json closed (first-after) holds `start` (a crash before, or, a power
    # cut tearing the group's results append, amid its results rows) or ends just before it
    known = after == start - 1 or ("kept_before" in doc and (start == first or log is not None))
    if (type(after) is not int or type(first) is not int or not first <= start <= after + 1 or not known
            or after - first >= GROUP_MAX_POSITIONS):
        last = f"the last position results.csv records is {start - 1}" if start else "results.csv records no position"
        raise MalformedRecord(f"{path}: after_position {str(after)[:20]}, but {last}; restore the file or {_NEW_RUN}")
    kept = _states(path, "kept", doc["kept"], num_elements, num_states)
    group = _group_log(path, log, first, after, num_elements, num_states)
    if start == 0:
        return None, None
    if after == start - 1:
        return kept, group
    # the configuration kept after position start - 1: its group's last change at or before it,
    # else the one the group began from
    recorded = [r for r in group or [] if r[0] < start]
    if recorded:
        return _states(path, "log", [int(c, 16) for c in recorded[-1][1]], num_elements, num_states), recorded
    return _states(path, "kept_before", doc["kept_before"], num_elements, num_states), recorded


def _group_log(path: Path, log, first, after: int, num_elements: int, num_states: int) -> list[tuple[int, str]] | None:
    """kept.json's ``log``: the kept.csv rows of its group, positions ``first``-``after`` in order."""
    if log is None:
        return None
    ok = isinstance(log, list) and type(first) is int and all(
        isinstance(r, list) and len(r) == 2 and type(r[0]) is int and isinstance(r[1], str) for r in log)
    positions = [r[0] for r in log] if ok else []
    if not ok or positions != sorted(set(positions)) or any(not first <= p <= after for p in positions) or not all(
            _states_text_ok(r[1], num_elements, num_states) for r in log):
        raise MalformedRecord(f"{path}: log: not the kept.csv rows of positions {first}-{after}; restore the file "
                              f"or {_NEW_RUN}")
    return [(p, text) for p, text in log]


def check_resume(out: Path, cfg, positions_m, threshold: float, run_id: int) -> Resume:
    """Every record of ``out`` a resume of this run (``cfg`` at ``threshold``, scanning
    ``positions_m``, ``run_id`` on the wire) builds on, checked; nothing is written.
    ``MalformedRecord`` (one line) for the first that does not hold."""
    strategy = cfg["controller"]["algorithm"]
    num_elements = layout_from_config(cfg).num_elements
    num_states = len(cfg["scenario"]["ris"]["alphabet"])
    rows = result_rows(out / "results.csv", strategy, threshold, positions_m)
    unrecorded = check_trace(out / "trace.csv", strategy, threshold, [int(r["trials"]) for r in rows])
    states, group = kept_record(out / "kept.json", run_id, len(rows), num_elements, num_states)
    logged = check_kept_log(out / "kept.csv", len(rows), num_elements, num_states)
    kept_row = None
    if states is not None:
        kept_row = _missing_kept_rows(out, logged, group, len(rows) - 1, encode_states(states))
    return Resume(len(rows), states, unrecorded, kept_row)


def _missing_kept_rows(out: Path, logged: list[tuple[int, dict]], group: list[tuple[int, str]] | None,
                       last: int, text: str) -> str | None:
    """The kept.csv lines a crash took, to be written again (None: none).

    kept.csv has a row wherever the configuration changed, written after the results rows of
    its group: a crash between the two takes that group's rows, which kept.json (``log``) still
    holds; kept.csv then has a prefix of them. Without ``log`` (one position at a time) only the
    last recorded position's row can be missing. Any row that contradicts kept.json is refused."""
    csv_path, json_path = out / "kept.csv", out / "kept.json"
    missing: list[tuple[int, str]] = []
    if group:
        first = group[0][0]
        have = [(number, row) for number, row in logged if int(row["position_index"]) >= first]
        for k, (number, row) in enumerate(have):
            if k >= len(group) or (int(row["position_index"]), row["kept"]) != group[k]:
                raise MalformedRecord(f"{csv_path}: line {number}: position {row['position_index']} keeps another "
                                      f"configuration than {json_path} says; {_NEW_RUN}")
        missing = group[len(have):]
    final = missing[-1][1] if missing else (logged[-1][1]["kept"] if logged else None)
    if final != text:
        if not missing and logged and int(logged[-1][1]["position_index"]) == last:
            raise MalformedRecord(f"{csv_path}: line {logged[-1][0]}: position {last} keeps another "
                                  f"configuration than {json_path} says; {_NEW_RUN}")
        missing.append((last, text))
    return "".join(f"{p},{t}\n" for p, t in missing) or None


def begin_run(rundir: RunDir, cfg, positions_m, threshold: float, *, fresh: bool) -> Resume:
    """Whether and where the run in ``rundir`` (locked, unclaimed) goes on, its records checked
    first; only then is ``run.json`` written and the directory claimed. A refusal (``RunDirError``,
    ``MalformedRecord``: exit 2) leaves every file there byte for byte as it was."""
    resume = rundir.decide(cfg, threshold, cfg["controller"]["algorithm"], fresh=fresh)
    if resume and is_continuous(cfg):
        # the UE's path is a function of time since the scan began: it cannot go on mid-path
        raise RunDirError(f"{rundir.path} holds this continuous scan already, which cannot be resumed; use "
                          "another --out, or --fresh to move it aside and scan again")
    checked = (check_resume(rundir.path, cfg, positions_m, threshold, run_id(rundir.pending["run_hash"]))
               if resume else Resume(0, None))
    rundir.commit()
    return checked


def prune_trace(path: Path, strategy: str, threshold: float, start: int) -> int:
    """Drop this run's trial rows of positions >= ``start`` from ``trace.csv``; returns how many.

    trace.csv is written just before results.csv for each position, so a crash between the two
    leaves the trials of a position that results.csv does not hold; the resumed run measures that
    position again and would record its trials twice. Rewritten atomically, only when needed
    (and only after :func:`check_resume`: a refused resume rewrites nothing).
    Every line is checked first (``MalformedRecord`` naming file and line)."""
    if not path.exists():
        return 0
    read_records(path, TRACE_COLUMNS, numeric=("threshold_dbm",), integer=("position_index",))
    data = path.read_bytes()
    text = data.decode("utf-8", errors="replace")
    if not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]  # a torn last line
    lines = text.splitlines(keepends=True)
    if not lines:
        return 0
    header = next(csv.reader([lines[0]]))
    i_strategy, i_threshold, i_position = (header.index(c) for c in ("strategy", "threshold_dbm", "position_index"))

    def ours_after(line: str) -> bool:
        row = next(csv.reader([line]))
        return (row[i_strategy] == strategy and bool(row[i_threshold])
                and math.isclose(float(row[i_threshold]), threshold) and int(row[i_position]) >= start)

    kept = [lines[0]] + [ln for ln in lines[1:] if not ours_after(ln)]
    dropped = len(lines) - len(kept)
    if dropped or len(text) != len(data):
        write_atomic(path, "".join(kept))
    return dropped
