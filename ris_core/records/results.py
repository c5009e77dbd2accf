"""Result files shared by ``simulate`` and the ue-agent: never lost, never half-written.

Rows are appended and flushed with fsync as each position completes, so an interrupted run leaves a
readable file that ends at the last complete position. Metadata (summary.json, the config used) is
written to a temporary file and renamed into place.

A write that fails (a full disk, an I/O error) raises :class:`RecordError` naming the file, after
cutting the file back to the rows it held before, so no torn line is left and nothing recorded is
lost; the shells turn it into one line and exit status 74 (``EX_IOERR``). On resume,
:func:`read_records` drops a torn last line and refuses any other malformed line with its file and
line number, so nothing malformed ever counts as recorded.
"""

from __future__ import annotations

import csv
import errno
import io
import json
import math
import os
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

from ris_core.errors import ConfigError, RisTestbedError

RESULT_COLUMNS = ("x_m", "y_m", "z_m", "strategy", "threshold_dbm", "power_dbm", "measured_dbm", "trials")
# kept.csv (ue-agent): the configuration kept from a position on (one hex digit per element, layout
# order), a row wherever it changed; the configuration at position p is the last row at or before p.
KEPT_COLUMNS = ("position_index", "kept")
# the same in a continuous scan (ue-agent, timeline.csv beside it): from scan time t_s on (the
# last measurement before the controller ended the adaptation), triggered at hold tick `tick`
KEPT_TIMELINE_COLUMNS = ("t_s", "tick", "kept")
TRACE_COLUMNS = (
    "strategy", "threshold_dbm", "position_index", "x_m", "y_m", "z_m", "trial", "candidate", "worse",
    "measured_dbm", "reference_dbm", "kept", "power_dbm",
)

__all__ = [
    "RESULT_COLUMNS", "TRACE_COLUMNS", "KEPT_COLUMNS", "KEPT_TIMELINE_COLUMNS", "CsvAppender", "write_atomic", "write_json_atomic",
    "fmt", "fmt_float", "csv_cell", "xyz_cells", "ScanLines", "RecordError", "EX_IOERR", "read_records",
    "MalformedRecord", "is_io_error",
]

EX_IOERR = 74  # sysexits.h: an error while doing I/O on a file (2 stays for config and usage)
_IO_ERRNOS = {errno.ENOSPC, errno.EIO, errno.EDQUOT, errno.EROFS, errno.EFBIG}


class RecordError(RisTestbedError, OSError):
    """A result file could not be written. ``str()`` is the one line for the user."""

    def __init__(self, path, exc: OSError, detail: str = "") -> None:
        self.path = Path(path)
        self.cause_errno = exc.errno
        reason = exc.strerror or str(exc)
        super().__init__(f"cannot write {self.path}: {reason}{detail}")

    def __str__(self) -> str:
        return self.args[0]


def is_io_error(exc: BaseException) -> bool:
    """A storage fault (full disk, quota, I/O error, read-only): exit 74, not a traceback."""
    return isinstance(exc, RecordError) or (isinstance(exc, OSError) and exc.errno in _IO_ERRNOS)


def fmt(value) -> str:
    """A CSV cell: empty for None/NaN, 6 decimals for floats (stable across runs and platforms)."""
    if value is None:
        return ""
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.6f}"
    return str(value)


def fmt_float(value: float) -> str:
    """``fmt`` of a float, without the type tests (for rows formatted in bulk)."""
    return "" if value != value else f"{value:.6f}"


def csv_cell(value) -> str:
    """``fmt(value)`` as ``csv.writer`` writes it inside a row (quoted where needed), so a row
    joined from such cells with commas is the line ``CsvAppender.append`` writes. Costs a writer
    call: meant for cells formatted once and reused (names, thresholds, labels)."""
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow([fmt(value), ""])
    return buf.getvalue()[:-2]  # without the empty cell's comma and the newline


def xyz_cells(positions_m) -> list[str]:
    """The x, y, z cells of each position (``positions_m``: N x 3), formatted once for all rows."""
    return [",".join(fmt_float(v) for v in p) for p in _as_rows(positions_m)]


def _as_rows(positions_m) -> list:
    return positions_m.tolist() if hasattr(positions_m, "tolist") else [list(p) for p in positions_m]


class ScanLines:
    """The results.csv and trace.csv lines of one scan (one strategy at one threshold), exactly
    as :meth:`CsvAppender.append` writes the same rows, without its per-cell type tests.

    ``trial_line`` takes what the UE core's ``RecordTrial`` carries, ``position_line`` its
    ``RecordPosition``; both the in-process simulator and the ue-agent write through this, so
    their files agree byte for byte. ``xyz`` may pass precomputed :func:`xyz_cells`.
    """

    def __init__(self, strategy: str, threshold_dbm: float, positions_m, *, xyz: list[str] | None = None) -> None:
        self.head = f"{csv_cell(strategy)},{csv_cell(threshold_dbm)},"
        self.xyz = xyz_cells(positions_m) if xyz is None else xyz
        self._labels: dict[str, str] = {}

    def trial_line(self, rec) -> str:
        label = self._labels.get(rec.label)
        if label is None:
            label = self._labels[rec.label] = csv_cell(rec.label)
        worse, kept = ("1", "0") if rec.worse else ("0", "1")
        i = rec.position_index
        m, r, t = rec.measured_dbm, rec.reference_dbm, rec.truth_dbm
        if m == m and r == r and t == t:  # no NaN (always, with the emulator): plain formats
            return f"{self.head}{i},{self.xyz[i]},{rec.trial},{label},{worse},{m:.6f},{r:.6f},{kept},{t:.6f}\n"
        return (f"{self.head}{i},{self.xyz[i]},{rec.trial},{label},{worse},{fmt_float(m)},"
                f"{fmt_float(r)},{kept},{fmt_float(t)}\n")

    def position_line(self, rec) -> str:
        return (f"{self.xyz[rec.position_index]},{self.head}{fmt_float(rec.truth_dbm)},"
                f"{fmt_float(rec.measured_dbm)},{rec.trials}\n")


class CsvAppender:
    """A CSV file that is appended to in whole rows, each batch written, then fsynced.

    Written with ``os.write`` on a file descriptor opened for appending (no buffer that a failed
    write would leave half-flushed): a batch is on disk entirely or, after a failure, not at all."""

    def __init__(self, path: str | Path, columns: Sequence[str], *, append: bool = False) -> None:
        self.path = Path(path)
        self.columns = tuple(columns)
        exists = self.path.exists() and self.path.stat().st_size > 0
        if append and exists:
            with self.path.open(newline="", errors="replace") as f:
                header = next(csv.reader(f), None)
            if tuple(header or ()) != self.columns:
                raise ValueError(f"{self.path}: existing file has other columns; refusing to append")
        try:
            if append and exists:
                self._truncate_partial_line()
            flags = os.O_WRONLY | os.O_CREAT | os.O_APPEND | (0 if append else os.O_TRUNC)
            self._fd: int | None = os.open(self.path, flags, 0o644)
            self._size = os.fstat(self._fd).st_size
        except OSError as exc:
            raise RecordError(self.path, exc) from None
        if not (append and exists):
            self._write([self.columns])

    def _truncate_partial_line(self) -> None:
        # A crash mid-write can leave a last line without its newline: drop it, keep whole rows.
        data = self.path.read_bytes()
        if data and not data.endswith(b"\n"):
            cut = data.rfind(b"\n") + 1
            with self.path.open("r+b") as f:
                f.truncate(cut)

    def _write_bytes(self, data: bytes) -> None:
        if self._fd is None:
            raise ValueError(f"{self.path}: closed")
        before = self._size
        try:
            view = memoryview(data)
            while view:
                n = os.write(self._fd, view)
                view = view[n:]
            os.fsync(self._fd)
        except OSError as exc:
            # Cut back to the last whole batch: a torn line must never look like a record.
            try:
                os.ftruncate(self._fd, before)
            except OSError:
                pass
            raise RecordError(self.path, exc, "; the rows recorded before are intact") from None
        self._size = before + len(data)

    def _write(self, rows: Iterable[Sequence]) -> None:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        for row in rows:
            w.writerow([fmt(v) for v in row])
        self._write_bytes(buf.getvalue().encode())

    def append(self, rows: Iterable[Sequence | Mapping]) -> None:
        rows = [[r.get(c) for c in self.columns] if isinstance(r, Mapping) else r for r in rows]
        if rows:
            self._write(rows)

    def append_text(self, text: str) -> None:
        """Append whole lines already formatted (``csv_cell`` cells joined by commas, each line
        ending in a newline): large batches skip the per-cell formatting of ``append``."""
        if text:
            if not text.endswith("\n"):
                raise ValueError("append_text takes whole lines")
            self._write_bytes(text.encode())

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_atomic(path: str | Path, text: str) -> None:
    path = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as exc:
        raise RecordError(path, exc) from None
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(exc, OSError) and not isinstance(exc, RecordError):
            raise RecordError(path, exc) from None
        raise


def write_json_atomic(path: str | Path, obj) -> None:
    write_atomic(path, json.dumps(obj, indent=2, sort_keys=False, allow_nan=False) + "\n")


def read_rows(path: str | Path) -> list[dict]:
    with Path(path).open(newline="") as f:
        return list(csv.DictReader(f))


class MalformedRecord(ConfigError):
    """A line of a result file that is not a row this project wrote (named by file and line).

    The run directory cannot be resumed as it is: like a usage error, one line and exit 2."""


def read_records(path: str | Path, columns: Sequence[str], *, numeric: Sequence[str] = (),
                 integer: Sequence[str] = ()) -> list[dict]:
    """The rows of a result file for a resume: whole, well-formed rows only.

    A last line without its newline is a write a crash cut short: dropped (the appender cuts it
    off before appending). Any other line that does not decode, has the wrong number of cells, or
    holds a cell of ``numeric`` (empty allowed) / ``integer`` that does not parse raises
    :class:`MalformedRecord` naming the file and line: it must never count as recorded."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return []
    except OSError as exc:  # not a port to bind (the shells' reading of EACCES): the file, named
        raise MalformedRecord(f"{path}: unreadable ({exc.strerror}); fix its permissions, or start a new "
                              "run (--fresh)") from None
    if data and not data.endswith(b"\n"):
        data = data[: data.rfind(b"\n") + 1]
    lines = data.split(b"\n")[:-1] if data else []
    if not lines:
        return []
    out = []
    header = None
    # the rows this project writes quote nothing: split on commas, as csv would (a resume reads
    # every trial row of a long run); a file with quotes or carriage returns is parsed as CSV
    plain = b'"' not in data and b"\r" not in data
    for number, raw in enumerate(lines, start=1):
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError:
            raise MalformedRecord(f"{path}: line {number}: not UTF-8 text; fix or remove the line, "
                                  "or start a new run (--fresh)") from None
        try:
            cells = (text.split(",") if text else []) if plain else next(csv.reader([text]), [])
        except csv.Error as exc:
            raise MalformedRecord(f"{path}: line {number}: not CSV ({exc})") from None
        if header is None:
            header = cells
            if tuple(header) != tuple(columns):
                raise MalformedRecord(f"{path}: line 1: not the header this project writes "
                                      f"({','.join(columns)})")
            continue
        if len(cells) != len(header):
            raise MalformedRecord(f"{path}: line {number}: {len(cells)} cells, expected {len(header)}; fix or "
                                  "remove the line, or start a new run (--fresh)")
        row = dict(zip(header, cells))
        for name in numeric:
            cell = row[name]
            if cell != "":
                try:
                    value = float(cell)
                except ValueError:
                    value = math.nan
                if not math.isfinite(value):
                    raise MalformedRecord(f"{path}: line {number}: {name} is not a number ({cell[:20]!r})")
        for name in integer:
            if not row[name].isdigit():
                raise MalformedRecord(f"{path}: line {number}: {name} is not a whole number "
                                      f"({row[name][:20]!r})")
        out.append(row)
    return out
