"""``ris-testbed campaign``: parameter sweeps of ``simulate`` on Dask, resumable, with confidence intervals.

The points (the product of the grid's values, see ``grid``) run on Dask distributed: a
``LocalCluster`` of ``--workers`` processes here (one thread each), or the scheduler at
``--scheduler``. Each point is one in-process, serial ``simulate`` (``point.run_point``), retried
once by Dask if it raises, then recorded as failed with its error; it never stops the others. This
process writes each point's Parquet file as its result arrives (atomically, named by the point's
hash), so the workers need no shared file system, a killed campaign loses only the points in
flight, and a rerun computes only the points without a result. At the end ``campaign.parquet``
and ``summary.csv`` (``aggregate``) are written; ``ris-testbed campaign plot`` draws a metric
against a grid key with confidence bands.
"""

from __future__ import annotations

import argparse
import logging
import os
import time
from collections.abc import Callable, Mapping
from pathlib import Path

from ris_core.config import load_config, source_of
from ris_core.errors import ConfigError, RisTestbedError
from ris_core.extras import require_extra
from ris_core.log import get_logger
from ris_core.shell.progress import ProgressReporter, is_interactive
from ris_core.records.results import write_json_atomic
from ris_core.records.rundir import RunDir

from .grid import DEFAULT_MAX_POINTS, Point, expand, load_grid

__all__ = ["run_campaign", "register", "CampaignInterrupted", "MANIFEST"]

MANIFEST = "campaign.json"
DEFAULT_REPLICATE = "experiment.seed"


class CampaignInterrupted(RisTestbedError):
    exit_status = 130


class SchedulerError(RisTestbedError):
    exit_status = 1


def _usable_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def _load(out: Path, p: Point):
    """The point's table, if its file holds this point (a file copied or renamed from another
    point's is not its result)."""
    from .point import PointFile, point_of, read_point

    table = read_point(PointFile(out, p.hash).path)
    return table if table is not None and point_of(table) == p.hash else None


def _recorded(out: Path, points: list[Point], echo: Callable[[str], None]) -> set[str]:
    """The hashes of the points with a result. A readable point file whose content is another
    point's (or none's) is moved to ``<name>.rejected``: kept, not overwritten, and the point
    computed again."""
    from .point import PointFile, point_of, read_point

    done = set()
    for p in points:
        path = PointFile(out, p.hash).path
        table = read_point(path)
        if table is not None and (inside := point_of(table)) != p.hash:
            aside = path.with_name(path.name + ".rejected")
            os.replace(path, aside)
            echo(f"campaign: {path} holds {'point ' + inside if inside else 'no point hash'}, not its "
                 f"name's; moved to {aside.name}, the point is computed again")
        elif _is_result(table):
            done.add(p.hash)
    return done


def _is_result(table) -> bool:
    return table is not None and table.num_rows > 0 and table.column("status")[0].as_py() == "ok"


def _work(summary: Mapping) -> tuple[int, int]:
    """Trials and adaptations of a point's scans (for the progress line)."""
    n = summary.get("positions", 0)
    trials = adaptations = 0
    for per in summary.get("algorithms", {}).values():
        for e in per.values():
            trials += round((e.get("trials_per_position") or 0) * n)
            adaptations += round((e.get("triggered_share") or 0) * n)
    return trials, adaptations


def _loopback(dashboard: str | None) -> str | None:
    """The dashboard's address on loopback: Dask serves ``:PORT`` on every interface."""
    if dashboard is None or not dashboard.startswith(":"):
        return dashboard
    return f"127.0.0.1{dashboard}"


def _connect(scheduler: str | None, workers: int, dashboard: str | None):
    """A Dask client: of a new LocalCluster, or of the scheduler at ``scheduler``."""
    from dask.distributed import Client, LocalCluster

    if scheduler:
        from distributed.comm.addressing import parse_address

        try:
            scheme = parse_address(scheduler)[0]
        except ValueError:
            scheme = None
        if scheme not in ("tls", "wss"):
            # Dask's messages are pickles: whoever reaches such a cluster's ports runs code on it
            get_logger("ris-testbed campaign").warning(
                "scheduler_without_tls", scheduler=scheduler,
                advice="anyone who reaches this cluster's ports can run code on it; see docs/campaigns.md, "
                       "section 'Security (TLS)'")
        try:  # a tls:// address takes its credentials from the user's Dask configuration
            return Client(scheduler, timeout="20s"), None
        except (OSError, TimeoutError) as exc:
            raise SchedulerError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
    # processes, one thread each: a point is pure Python and numpy; threads would share one GIL
    # Dask's own log lines off (a task cancelled on Ctrl-C, a point's "Compute Failed" with its
    # traceback): the campaign says each in one line (point_failed, interrupted)
    # security=True: TLS with a CA and certificates made for this run, held only in this process
    # and handed to its workers, so no other user of the machine can connect (and run pickles)
    cluster = LocalCluster(n_workers=workers, processes=True, threads_per_worker=1, security=True,
                           dashboard_address=_loopback(dashboard), host="127.0.0.1",
                           silence_logs=logging.CRITICAL)
    return Client(cluster, security=cluster.security), cluster


def _dashboard(client) -> str:
    """The dashboard's address, as served: a scheduler started with --no-dashboard still answers
    HTTP there (metrics, health) but not the dashboard, so the page itself is asked for."""
    import urllib.error
    import urllib.request

    try:
        link = client.dashboard_link
        if "dashboard" not in client.scheduler_info().get("services", {}):
            return "off"
        with urllib.request.urlopen(link, timeout=3):
            return link
    except urllib.error.HTTPError:
        return "off"
    except Exception:  # noqa: BLE001 - only for the line printed
        return f"{link} (not reachable from here)" if "link" in locals() else "unknown"


def run_campaign(cfg: dict, grid: Mapping[str, list], grid_source: str, out: Path, *, scheduler: str | None = None,
                 workers: int | None = None, replicate: str | None = DEFAULT_REPLICATE,
                 dashboard: str | None = ":8787", progress: bool | None = None,
                 echo: Callable[[str], None] = print, max_points: int | None = DEFAULT_MAX_POINTS) -> dict:
    """Run the points of ``grid`` over ``cfg`` that ``out`` has no result for, then write the tables.

    ``max_points``: the largest grid run (None: any). Returns counts: ``points``, ``recorded``
    (results already there), ``computed`` (this run), ``failed``, and the tables' sizes."""
    from .aggregate import write_tables
    from .point import PointFile, failed_table, point_table, run_point, write_point

    # every point valid (its size bounded first, then `config --check` of each) before anything runs
    points = expand(cfg, grid, grid_source, max_points=max_points)
    out = Path(out)
    with RunDir(out) as rd:  # one campaign process per directory (flock, dropped if it dies)
        del rd
        (out / "points").mkdir(parents=True, exist_ok=True)
        for stale in (out / "points").glob(".*.tmp"):  # a write cut short by a kill; never a result
            stale.unlink(missing_ok=True)
        done = _recorded(out, points, echo)
        todo = [p for p in points if p.hash not in done]
        manifest = {"base_config": source_of(cfg), "grid_file": grid_source, "grid": dict(grid),
                    "replicate": replicate, "points": [{"hash": p.hash, "values": p.values} for p in points],
                    "recorded_before": len(done), "to_compute": len(todo), "scheduler": scheduler,
                    "workers": workers}
        write_json_atomic(out / MANIFEST, manifest)
        echo(f"campaign: {len(points)} points, {len(done)} already recorded, {len(todo)} to compute")
        failed = 0
        if todo:
            failed = _compute(todo, out, scheduler, workers or _usable_cpus(), dashboard, progress, echo,
                              start=len(done), total=len(points), run_point=run_point, point_table=point_table,
                              failed_table=failed_table, write_point=write_point, point_file=PointFile)
        tables = [t for p in points if (t := _load(out, p)) is not None]
        stats = write_tables(out, tables, list(grid), replicate)
        manifest.update(computed=len(todo), failed=failed, finished=time.strftime("%Y-%m-%dT%H:%M:%S%z"))
        write_json_atomic(out / MANIFEST, manifest)
    return {"points": len(points), "recorded": len(done), "computed": len(todo), "failed": failed, **stats}


def _compute(todo, out, scheduler, workers, dashboard, progress, echo, *, start, total, run_point, point_table,
             failed_table, write_point, point_file) -> int:
    from dask.distributed import as_completed

    client, cluster = _connect(scheduler, workers, dashboard)
    reporter = None
    futures = {}
    done = start  # points with a file: those recorded before and those written since
    try:
        if scheduler:
            try:  # a cluster whose workers are still starting: wait a little, then go on anyway
                client.wait_for_workers(1, timeout=30)
            except TimeoutError:
                echo("campaign: no worker has joined the scheduler yet; the points wait for one")
        n_workers = len(client.scheduler_info().get("workers", {}))
        echo(f"campaign: Dask scheduler {client.scheduler.address}, {n_workers} workers, dashboard {_dashboard(client)}")
        futures = {client.submit(run_point, p.cfg, key=f"ris-point-{p.hash}", retries=1, pure=False): p
                   for p in todo}
        reporter = None if progress is False else ProgressReporter(
            "campaign", total, unit="point", start=start,
            interactive=is_interactive() if progress is None else progress, log=get_logger("ris-testbed campaign"))
        failed, trials, adaptations = 0, 0, 0
        t0 = time.monotonic()
        if reporter is not None:
            reporter.update(done, 0, 0, failures=0, points_per_min=0.0)
        for future in as_completed(futures):
            p = futures.pop(future)
            if future.status == "finished":
                summary = future.result()
                write_point(point_file(out, p.hash).path, point_table(p.hash, p.values, summary, p.cfg))
                done += 1
                t, a = _work(summary)
                trials, adaptations = trials + t, adaptations + a
            else:
                try:
                    exc = future.exception()
                except Exception as lost:  # noqa: BLE001 - cancelled by the scheduler (lost workers)
                    exc = lost
                error = f"{type(exc).__name__}: {exc}".strip()
                write_point(point_file(out, p.hash).path, failed_table(p.hash, p.values, error, p.cfg))
                done += 1
                failed += 1
                get_logger("ris-testbed campaign").warning("point_failed", point=p.label(), error=error)
            future.release()
            if reporter is not None:
                minutes = (time.monotonic() - t0) / 60
                reporter.update(done, trials, adaptations, failures=failed,
                                points_per_min=round((done - start) / minutes, 1) if minutes > 0 else 0.0)
        return failed
    except KeyboardInterrupt:
        raise CampaignInterrupted(f"interrupted: {done} of {total} points recorded in {out}; "
                                  "the same command computes the rest") from None
    finally:
        if reporter is not None:
            reporter.close()
        for f in list(futures):
            f.cancel()
        client.close()
        if cluster is not None:
            cluster.close()


# --- the command -------------------------------------------------------------------------------------


def cmd_campaign(args: argparse.Namespace) -> int:
    if getattr(args, "campaign_command", None) == "plot":
        from .plot import cmd_plot

        require_extra(extra="plots", feature="campaign plot")
        return cmd_plot(args)
    require_extra(extra="campaign", feature="campaign")
    missing = [f"--{n}" for n in ("config", "grid", "out") if not getattr(args, n)]
    if missing:
        raise ConfigError(f"campaign: {', '.join(missing)} required (ris-testbed campaign --config BASE.yaml "
                          "--grid GRID.yaml --out DIR)")
    if args.scheduler and args.workers is not None:
        raise ConfigError("campaign: --workers is for the local cluster; with --scheduler the cluster's "
                          "workers run the points")
    if args.workers is not None and args.workers < 1:
        raise ConfigError(f"campaign: --workers must be >= 1, got {args.workers}")
    if args.max_points < 1:
        raise ConfigError(f"campaign: --max-points must be >= 1, got {args.max_points}")
    # an absolute source: workers elsewhere resolve layout files named in it from there
    cfg = load_config(Path(args.config).resolve() if Path(args.config).exists() else args.config)
    grid = load_grid(args.grid)
    replicate = args.replicate or DEFAULT_REPLICATE
    if replicate not in grid:
        if args.replicate:
            raise ConfigError(f"campaign: --replicate {replicate}: not a key of {args.grid} "
                              f"(its keys: {', '.join(grid)})")
        replicate = None  # no seed axis: every point is its own group (n = 1, no interval)
    dashboard = None if args.dashboard in ("none", "") else args.dashboard
    out = Path(args.out)
    r = run_campaign(cfg, grid, args.grid, out, scheduler=args.scheduler, workers=args.workers, replicate=replicate,
                     dashboard=dashboard, max_points=args.max_points)
    print(f"campaign: computed {r['computed']} points ({r['failed']} failed), {r['recorded']} were recorded; "
          f"wrote {out / 'campaign.parquet'} ({r['rows']} rows) and {out / 'summary.csv'} "
          f"({r['groups']} rows{'' if replicate else ', no replicate axis'})")
    return 0 if r["failed"] == 0 else 1


def register(subparsers) -> None:
    p = subparsers.add_parser("campaign", help="parameter sweeps of simulate on Dask (resumable, with "
                                               "confidence intervals); 'campaign plot DIR' draws one")
    p.add_argument("--config", default=None, help="base YAML config")
    p.add_argument("--grid", default=None, help="YAML mapping dotted config keys to lists of values")
    p.add_argument("--out", default=None, help="campaign directory (points/, campaign.parquet, summary.csv)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="a running Dask scheduler (tcp://host:port); default: a local cluster")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="worker processes of the local cluster (default: one per CPU)")
    p.add_argument("--replicate", default=None, metavar="KEY",
                   help=f"the grid key statistics are taken across (default: {DEFAULT_REPLICATE})")
    p.add_argument("--dashboard", default=":8787", metavar="ADDRESS",
                   help="the local cluster's dashboard address (default :8787 on 127.0.0.1, another port if taken; "
                        "none: off)")
    p.add_argument("--max-points", type=int, default=DEFAULT_MAX_POINTS, metavar="N",
                   help=f"refuse a grid of more points than this, before building any "
                        f"(default {DEFAULT_MAX_POINTS:,})")
    sub = p.add_subparsers(dest="campaign_command", required=False, metavar="plot", parser_class=type(p))
    plot = sub.add_parser("plot", help="a metric of summary.csv against a grid key, with 95 %% CI bands")
    plot.add_argument("dir", help="campaign directory")
    plot.add_argument("--x", required=True, metavar="KEY", help="grid key on the x axis")
    plot.add_argument("--y", required=True, metavar="METRIC", help="metric (e.g. median_gap_to_optimum_db)")
    plot.add_argument("--threshold-dbm", type=float, default=None, help="only this P_TS (algorithms)")
    plot.add_argument("--strategies", default=None, help="comma-separated strategies to draw (default: all)")
    plot.add_argument("--output", default=None, metavar="PNG", help="figure path (default: DIR/<y>_vs_<x>.png)")
    plot.add_argument("--baselines", default=None, metavar="all|a,b",
                      help="baselines to draw (default: all but off and all_on, which flatten the range)")
    plot.add_argument("--format", choices=("png", "pdf", "svg"), default=None, dest="figure_format",
                      help="figure format: png, pdf or svg (default: --output's suffix, else png)")
    p.set_defaults(func=cmd_campaign)
