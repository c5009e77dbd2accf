"""One campaign point: the ``simulate`` evaluation of one effective config, in this process, and
its record, a Parquet file of per-strategy summary rows named by the point's hash.

The point runs through ``run_simulation`` itself (workers=1: serially, no process pool inside a
Dask worker), so its summary is the one ``ris-testbed simulate`` writes for the same config, bit
for bit apart from the wall time and worker count. The table has one row per strategy: each
baseline (threshold empty) and each (algorithm, threshold), with the entries of
``ris_core.records.summary``'s schema as columns; the whole summary and the effective config ride along
in the file's metadata. A point of several UEs (a ``ues:`` list) adds a ``ues`` row per
(algorithm, threshold) with the across-UE figures and the bounds (``MULTI_UE_METRICS``) and a
``ue`` row per UE (strategy ``algorithm@ue_id``, its oracle ``oracle@ue_id``); its grid can sweep
``experiment.ues_counts`` (one N a point: ``[[1], [2], [4], [8]]``) and ``controller.sharing``.

``python -m ris_testbed.campaign.point CONFIG.yaml`` runs one point and prints its summary as
JSON (``ris-testbed bench`` measures a point's peak memory this way, in a process of its own).
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

__all__ = ["run_point", "summary_rows", "MULTI_UE_METRICS", "write_point", "read_point", "failed_table", "point_table",
           "point_of", "METRICS", "POINT_COLUMNS", "PointFile"]

MULTI_UE_METRICS = ("weakest_ue_outage", "jain_fairness", "any_ue_outage", "switching_share",
                    "oracle_weakest_ue_outage", "bound_any_ue_outage", "search_weakest_ue_outage", "search_jain_fairness")
# Numeric entries of ris_core.records.summary's schema, in its order (those a strategy lacks stay null).
METRICS = ("median_dbm", "p10_dbm", "p90_dbm", "median_gap_to_optimum_db", "below_threshold_share",
           "below_threshold_share_measured", "trials_per_position", "triggered_share", "median_gap_adapted_db",
           "max_excess_over_optimum_db", "median_gain_over_off_db", "max_gain_over_off_db",
           "max_gain_over_off_row_db",
           # a continuous scan's (summary.json's mobility block, one row per strategy, P_TS and speed)
           "outage", "outage_measured", "adaptations", "trials", "drops", "unrecovered_drops", "median_recover_s",
           # several UEs (summary.json's ues block): the across-UE figures and the bounds beside them
           *MULTI_UE_METRICS)
POINT_COLUMNS = ("point", "status", "error", "strategy", "kind", "threshold_dbm", "speed_m_s", "power_column",
                 *METRICS, "point_wall_time_s")
_NOT_RESULTS = ("wall_time_s", "workers")  # how the point ran, not what it measured


def run_point(cfg: dict) -> dict:
    """The point's summary (ris_core.records.summary's schema) and its wall time, ``wall_time_s``."""
    from ris_testbed.simulate import run_simulation

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="ris-campaign-point-") as tmp:
        summary = run_simulation(cfg, Path(tmp), plots=False, log=lambda *a, **k: None, workers=1, progress=False)
    summary["wall_time_s"] = round(time.perf_counter() - t0, 3)
    return summary


def summary_rows(summary: Mapping) -> list[dict]:
    """One row per strategy of a summary: baselines first, then (algorithm, threshold); a
    continuous scan's mobility block adds one row per (strategy, threshold, speed) after them."""
    rows = []
    for name, e in summary["baselines"].items():
        rows.append({"strategy": name, "kind": "baseline", "threshold_dbm": None, "speed_m_s": None,
                     "power_column": "power_dbm", **{m: e.get(m) for m in METRICS}})
    for alg, per in summary["algorithms"].items():
        for e in per.values():
            rows.append({"strategy": alg, "kind": "algorithm", "threshold_dbm": float(e["threshold_dbm"]),
                         "speed_m_s": None, "power_column": e.get("power_column"), **{m: e.get(m) for m in METRICS}})
    mobility = summary.get("mobility") or {}
    for kind, group in (("baseline", "baselines"), ("algorithm", "algorithms")):
        for name, per in mobility.get(group, {}).items():
            for by_speed in per.values():
                for e in by_speed.values():
                    rows.append({"strategy": name, "kind": kind, "threshold_dbm": float(e["threshold_dbm"]),
                                 "speed_m_s": float(e["speed_m_s"]), "power_column": e.get("power_column"),
                                 **{m: _number(e.get(m)) for m in METRICS}})
    rows.extend(_ue_rows(summary.get("ues") or {}))
    return rows


def _ue_rows(block: Mapping) -> list[dict]:
    """A several-UE summary's rows (ris_testbed/simulate_multi.py): per (algorithm, P_TS) one
    ``ues`` row (strategy the algorithm) with the across-UE figures and the bounds, then per UE a
    ``ue`` row of the algorithm and one of its oracle, the strategy naming the UE as
    ``algorithm@ue_id`` and ``oracle@ue_id`` (the table's columns stay those of one UE)."""
    rows = []
    for alg, per in block.get("algorithms", {}).items():
        for thr, e in per.items():
            a, b = e["across"], e["bounds"]
            found = b.get("search", {})
            figures = {**a, "oracle_weakest_ue_outage": b["oracle"]["weakest_ue_outage"],
                       "bound_any_ue_outage": b["bound"]["any_ue_outage"],
                       "search_weakest_ue_outage": found.get("weakest_ue_outage"),
                       "search_jain_fairness": found.get("jain_fairness")}
            rows.append({"strategy": alg, "kind": "ues", "threshold_dbm": float(thr), "speed_m_s": None,
                         "power_column": "power_dbm", **{m: _number(figures.get(m)) for m in METRICS}})
            for ue, u in e["per_ue"].items():
                for name, entry in ((alg, u), ("oracle", u["oracle"])):
                    rows.append({"strategy": f"{name}@{ue}", "kind": "ue", "threshold_dbm": float(u["threshold_dbm"]),
                                 "speed_m_s": float(u["speed_m_s"]), "power_column": "power_dbm",
                                 **{m: _number(entry.get(m)) for m in METRICS}})
    return rows


def _number(v: Any) -> float | None:
    return None if v is None else float(v)


def _schema(grid_types: Mapping[str, Any]):
    import pyarrow as pa

    fields = [pa.field("point", pa.string()), pa.field("status", pa.string()), pa.field("error", pa.string())]
    fields += [pa.field(k, t) for k, t in grid_types.items()]
    fields += [pa.field("strategy", pa.string()), pa.field("kind", pa.string()),
               pa.field("threshold_dbm", pa.float64()), pa.field("speed_m_s", pa.float64()),
               pa.field("power_column", pa.string())]
    fields += [pa.field(m, pa.float64()) for m in METRICS]
    fields.append(pa.field("point_wall_time_s", pa.float64()))
    return pa.schema(fields)


def grid_type(value: Any):
    """The Parquet type of a grid key's column: numbers as float64 (or int64), strings and
    booleans as such, lists as their JSON text."""
    import pyarrow as pa

    if isinstance(value, bool):
        return pa.bool_()
    if isinstance(value, int):
        return pa.int64()
    if isinstance(value, float):
        return pa.float64()
    return pa.string()


def grid_cell(value: Any) -> Any:
    return value if isinstance(value, (bool, int, float, str)) else json.dumps(value)


def point_table(point_hash: str, values: Mapping[str, Any], summary: Mapping, cfg: Mapping):
    import pyarrow as pa

    rows = summary_rows(summary)
    grid = {k: grid_cell(v) for k, v in values.items()}
    schema = _schema({k: grid_type(v) for k, v in values.items()})
    records = [{"point": point_hash, "status": "ok", "error": None, **grid, **r,
                "point_wall_time_s": summary.get("wall_time_s")} for r in rows]
    kept = {k: v for k, v in summary.items() if k not in _NOT_RESULTS}
    meta = {"ris_testbed_point": point_hash, "ris_testbed_summary": json.dumps(kept, sort_keys=True),
            "ris_testbed_config": json.dumps({k: v for k, v in cfg.items() if not str(k).startswith("_")},
                                             sort_keys=True),
            "ris_testbed_grid": json.dumps(dict(values), sort_keys=True)}
    return pa.Table.from_pylist(records, schema=schema).replace_schema_metadata(meta)


def failed_table(point_hash: str, values: Mapping[str, Any], error: str, cfg: Mapping):
    import pyarrow as pa

    schema = _schema({k: grid_type(v) for k, v in values.items()})
    grid = {k: grid_cell(v) for k, v in values.items()}
    meta = {"ris_testbed_point": point_hash, "ris_testbed_error": error,
            "ris_testbed_grid": json.dumps(dict(values), sort_keys=True)}
    return pa.Table.from_pylist([{"point": point_hash, "status": "failed", "error": error, **grid}],
                                schema=schema).replace_schema_metadata(meta)


class PointFile:
    """Where a point's record lives: ``<out>/points/<hash>.parquet``."""

    def __init__(self, out: Path, point_hash: str) -> None:
        self.path = Path(out) / "points" / f"{point_hash}.parquet"


def write_point(path: Path, table) -> None:
    """Atomically: a temporary file in the same directory, fsync'd, then renamed over the name, so
    a point file is always whole (a campaign killed mid-write leaves at most a temporary)."""
    import pyarrow.parquet as pq

    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            pq.write_table(table, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_point(path: Path):
    """The table of a point file, or None when it is missing or unreadable (then recomputed)."""
    import pyarrow.parquet as pq

    try:
        return pq.read_table(path)
    except FileNotFoundError:
        return None
    except Exception:  # noqa: BLE001 - a damaged file is not a result: the point runs again
        return None


def point_of(table) -> str | None:
    """The hash a point file says it holds (its metadata and every row agree), else None."""
    meta = (table.schema.metadata or {}).get(b"ris_testbed_point")
    if meta is None or "point" not in table.column_names:
        return None
    inside = meta.decode(errors="replace")
    return inside if set(table.column("point").to_pylist()) == {inside} else None


def point_summary(table) -> dict | None:
    """The full summary a point file carries in its metadata (None for a failed point)."""
    meta = table.schema.metadata or {}
    raw = meta.get(b"ris_testbed_summary")
    return json.loads(raw) if raw else None


def main(argv: list[str] | None = None) -> int:
    from ris_core.config import load_config
    from ris_core.errors import ConfigError

    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m ris_testbed.campaign.point CONFIG.yaml", file=sys.stderr)
        return 2
    try:
        cfg = load_config(argv[0])
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(run_point(cfg), sort_keys=True))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
