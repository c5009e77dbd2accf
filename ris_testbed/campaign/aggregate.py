"""A campaign's tables: ``campaign.parquet`` (every point's per-strategy rows) and ``summary.csv``
(statistics across the replicate axis).

summary.csv has one row per (remaining grid values, strategy, threshold, speed, metric) (speed:
a continuous scan's, empty for stop-and-go): ``n`` replicates
with a finite value, ``failed`` replicates that failed, mean, sample standard deviation, median
and the 95 % confidence interval of the mean by Student's t with n - 1 degrees of freedom,
mean +- t(0.975, n - 1) s / sqrt(n) (empty for n < 2). The first line, starting with ``#``, says
so and names the replicate key.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from ris_core.records.results import write_atomic

from .point import METRICS
from .student_t import t_ppf

__all__ = ["combine", "statistics", "write_tables", "CSV_COLUMNS", "t_interval"]

CSV_COLUMNS = ("strategy", "kind", "threshold_dbm", "speed_m_s", "metric", "n", "failed", "mean", "std", "median",
               "ci95_low", "ci95_high")


def t_interval(values: np.ndarray, level: float = 0.95) -> tuple[float, float]:
    """Student t confidence interval of the mean of ``values`` (NaN, NaN for fewer than two)."""
    n = len(values)
    if n < 2:
        return math.nan, math.nan
    mean = float(np.mean(values))
    half = t_ppf(0.5 + level / 2, n - 1) * float(np.std(values, ddof=1)) / math.sqrt(n)
    return mean - half, mean + half


def combine(tables: Sequence):
    """One table of every point's rows (the points' schemas are the same for one grid)."""
    import pyarrow as pa

    return pa.concat_tables([t.replace_schema_metadata(None) for t in tables])


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return "" if not math.isfinite(v) else repr(v)
    return str(v)


def statistics(rows: Sequence[Mapping], grid_keys: Sequence[str], replicate: str | None) -> list[dict]:
    """Rows of summary.csv from the combined rows (``Table.to_pylist()``), in grid order."""
    keys = [k for k in grid_keys if k != replicate]
    groups: dict[tuple, dict] = {}
    failed: dict[tuple, set] = {}
    for r in rows:
        where = tuple(r[k] for k in keys)
        if r["status"] != "ok":
            failed.setdefault(where, set()).add(r["point"])
            continue
        g = groups.setdefault((where, r["strategy"], r["kind"], r["threshold_dbm"], r.get("speed_m_s")),
                              {m: [] for m in METRICS})
        for m in METRICS:
            v = r[m]
            if v is not None and math.isfinite(v):
                g[m].append(v)
    out = []
    for (where, strategy, kind, thr, speed), per in groups.items():
        for m in METRICS:
            v = np.asarray(per[m], dtype=float)
            if v.size == 0:
                continue  # this strategy has no such entry (e.g. a baseline's trials)
            lo, hi = t_interval(v)
            out.append({**dict(zip(keys, where)), "strategy": strategy, "kind": kind, "threshold_dbm": thr,
                        "speed_m_s": speed, "metric": m, "n": int(v.size), "failed": len(failed.get(where, ())),
                        "mean": float(np.mean(v)), "std": float(np.std(v, ddof=1)) if v.size > 1 else math.nan,
                        "median": float(np.median(v)), "ci95_low": lo, "ci95_high": hi})
    return out


def write_tables(out: Path, tables: Sequence, grid_keys: Sequence[str], replicate: str | None) -> dict:
    """``campaign.parquet`` and ``summary.csv`` in ``out``, each written atomically."""
    from .point import write_point

    table = combine(tables)
    write_point(out / "campaign.parquet", table)
    stats = statistics(table.to_pylist(), grid_keys, replicate)
    keys = [k for k in grid_keys if k != replicate]
    buf = io.StringIO()
    across = (f"across {replicate}" if replicate else "with no replicate axis (n = 1)")
    buf.write(f"# mean, median and 95 % confidence interval of the mean (Student t, n - 1 degrees of freedom) "
              f"{across}; n = replicates with a value, failed = replicates that failed\n")
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([*keys, *CSV_COLUMNS])
    for s in stats:
        w.writerow([_cell(s[c]) for c in (*keys, *CSV_COLUMNS)])
    write_atomic(out / "summary.csv", buf.getvalue())
    return {"rows": table.num_rows, "groups": len(stats), "keys": keys}


def read_summary_csv(path: Path) -> tuple[list[str], list[dict]]:
    """summary.csv as (grid keys, rows) for ``campaign plot``."""
    with path.open(newline="") as f:
        lines = [ln for ln in f if not ln.startswith("#")]
    reader = csv.DictReader(lines)
    rows = list(reader)
    header = reader.fieldnames or []
    keys = [h for h in header if h not in CSV_COLUMNS]
    return keys, rows
