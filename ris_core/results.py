"""Result files shared by ``simulate`` and the ue-agent: never lost, never half-written.

Rows are appended and flushed with fsync as each position completes, so an interrupted run leaves a
readable file that ends at the last complete position. Metadata (summary.json, the config used) is
written to a temporary file and renamed into place.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

RESULT_COLUMNS = ("x_m", "y_m", "z_m", "strategy", "threshold_dbm", "power_dbm", "measured_dbm", "trials")
TRACE_COLUMNS = (
    "strategy", "threshold_dbm", "position_index", "x_m", "y_m", "z_m", "trial", "candidate", "worse",
    "measured_dbm", "reference_dbm", "kept", "power_dbm",
)

__all__ = [
    "RESULT_COLUMNS", "TRACE_COLUMNS", "CsvAppender", "write_atomic", "write_json_atomic",
    "fmt", "fmt_float", "csv_cell", "xyz_cells", "ScanLines",
]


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
    """A CSV file that is appended to in whole rows, each batch flushed and fsynced."""

    def __init__(self, path: str | Path, columns: Sequence[str], *, append: bool = False) -> None:
        self.path = Path(path)
        self.columns = tuple(columns)
        exists = self.path.exists() and self.path.stat().st_size > 0
        if append and exists:
            with self.path.open(newline="") as f:
                header = next(csv.reader(f), None)
            if tuple(header or ()) != self.columns:
                raise ValueError(f"{self.path}: existing file has other columns; refusing to append")
            self._truncate_partial_line()
        self._file = self.path.open("a" if append else "w", newline="")
        if not (append and exists):
            self._write([self.columns])

    def _truncate_partial_line(self) -> None:
        # A crash mid-write can leave a last line without its newline: drop it, keep whole rows.
        data = self.path.read_bytes()
        if data and not data.endswith(b"\n"):
            cut = data.rfind(b"\n") + 1
            with self.path.open("r+b") as f:
                f.truncate(cut)

    def _write(self, rows: Iterable[Sequence]) -> None:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        for row in rows:
            w.writerow([fmt(v) for v in row])
        self._file.write(buf.getvalue())
        self._file.flush()
        os.fsync(self._file.fileno())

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
            self._file.write(text)
            self._file.flush()
            os.fsync(self._file.fileno())

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_atomic(path: str | Path, text: str) -> None:
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json_atomic(path: str | Path, obj) -> None:
    write_atomic(path, json.dumps(obj, indent=2, sort_keys=False, allow_nan=False) + "\n")


def read_rows(path: str | Path) -> list[dict]:
    with Path(path).open(newline="") as f:
        return list(csv.DictReader(f))
