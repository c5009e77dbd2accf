"""ris-testbed campaign: Dask points equal simulate bit for bit, a separate scheduler gives the same
summary.csv, a killed campaign resumes with only the missing points, bad grids are one line."""

import contextlib
import copy
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import yaml

from ris_core.config import load_config
from ris_core.errors import ConfigError
from ris_testbed.campaign.aggregate import t_interval
from ris_testbed.campaign.grid import expand, load_grid
from ris_testbed.campaign.point import METRICS, PointFile, point_summary
from ris_testbed.cli import main
from ris_testbed.simulate import run_simulation

from daemon_harness import run_main

BASE = {
    "scan": {"points": [3, 4]},
    "experiment": {"algorithms": ["algorithm1", "random_max"], "thresholds_dbm": [-62.0, -55.0],
                   "mc_iterations": 10},
    # at most 20 trials an adaptation (100 by default): a point a third of the work, and still
    # adapting (what the campaign records and aggregates is checked, not how long the loop searches)
    "controller": {"max_trials": 20},
    "network": {"require_auth": False},
}
# the default search, for the tests that act on a campaign while its points run: time to act
SLOW_BASE = {k: v for k, v in BASE.items() if k != "controller"}
GRID = {"experiment.seed": [1, 2, 3], "scenario.impairments.phase_std_deg": [0, 25]}

# Dask's own configuration (its documented DASK_* variables) for every Dask process a test starts:
# no statistical profiler sampling each worker's stack every 10 ms, and the event-loop tick and the
# system monitor once a second or so instead of every 20 and 500 ms. They feed the dashboard only,
# which these runs do not serve; idle, they kept each process busy at a few per cent of a core for
# the minutes this module's clusters live (half the module's CPU on a loaded machine).
QUIET_DASK = {"DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED": "False", "DASK_DISTRIBUTED__ADMIN__TICK__INTERVAL": "1s",
              "DASK_DISTRIBUTED__ADMIN__SYSTEM_MONITOR__INTERVAL": "5s"}
ENV = {**os.environ, **QUIET_DASK}


def _write(tmp: Path, base=BASE, grid=GRID) -> tuple[Path, Path]:
    b, g = tmp / "base.yaml", tmp / "grid.yaml"
    b.write_text(yaml.safe_dump(base))
    g.write_text(yaml.safe_dump(grid))
    return b, g


def _cli(*args: str, timeout: float = 240.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ris_testbed.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=ENV)


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    """The grid on a LocalCluster of 2 worker processes, from the command line: in a process of
    its own, since Dask's client leaves threads behind in the process that ran it."""
    tmp = tmp_path_factory.mktemp("campaign")
    base, grid = _write(tmp)
    res = _cli("campaign", "--config", str(base), "--grid", str(grid), "--out", str(tmp / "out"), "--workers", "2",
               "--dashboard", "none")
    assert res.returncode == 0, res.stderr
    assert "2 workers" in res.stdout
    return tmp, base, grid, json.loads((tmp / "out" / "campaign.json").read_text())


def test_every_point_equals_simulate_bit_for_bit(local_run, tmp_path):
    tmp, base, grid, manifest = local_run
    assert len(manifest["points"]) == 6 and manifest["computed"] == 6 and manifest["failed"] == 0
    points = expand(load_config(base), load_grid(grid), str(grid))
    assert len({p.hash for p in points}) == 6
    for i, p in enumerate(points):
        table = pq.read_table(PointFile(tmp / "out", p.hash).path)
        got = point_summary(table)
        expected = run_simulation(copy.deepcopy(p.cfg), tmp_path / f"sim{i}", plots=False)
        for key in ("wall_time_s", "workers"):  # how it ran, not what it measured
            expected.pop(key)
        assert got == expected
        # the rows carry the same numbers as the summary (baselines, then algorithm x threshold)
        rows = table.to_pylist()
        assert [x["strategy"] for x in rows] == [*expected["baselines"],
                                                 *(a for a, per in expected["algorithms"].items() for _ in per)]
        for x in rows:
            e = (expected["baselines"][x["strategy"]] if x["kind"] == "baseline"
                 else expected["algorithms"][x["strategy"]][f"{x['threshold_dbm']:g}"])
            for m in METRICS:
                assert x[m] == e.get(m)
            assert x["experiment.seed"] == p.values["experiment.seed"]
    # some adaptation happened, so the comparison covered the closed loop, not only baselines
    assert any(x["trials_per_position"] for x in pq.read_table(tmp / "out" / "campaign.parquet").to_pylist()
               if x["kind"] == "algorithm")


def test_summary_csv_statistics_across_seeds(local_run):
    tmp, _, _, _ = local_run
    text = (tmp / "out" / "summary.csv").read_text()
    assert text.startswith("# mean, median and 95 % confidence interval of the mean (Student t")
    table = pq.read_table(tmp / "out" / "campaign.parquet").to_pylist()
    import csv

    rows = list(csv.DictReader(line for line in text.splitlines() if not line.startswith("#")))
    assert "experiment.seed" not in rows[0]  # the replicate axis is what the statistics go across
    row = next(r for r in rows if r["strategy"] == "mc" and r["metric"] == "median_dbm"
               and float(r["scenario.impairments.phase_std_deg"]) == 25.0)
    values = [x["median_dbm"] for x in table if x["strategy"] == "mc" and x["scenario.impairments.phase_std_deg"] == 25.0]
    assert len(values) == int(row["n"]) == 3
    assert float(row["mean"]) == pytest.approx(sum(values) / 3)
    lo, hi = float(row["ci95_low"]), float(row["ci95_high"])
    assert lo < float(row["mean"]) < hi or lo == hi  # distinct seeds give distinct mc draws
    assert len(set(values)) > 1 and lo < hi


def test_t_interval_is_students():
    # n = 3, mean 2, s = 1: t(0.975, 2) = 4.302652729911275 (tables), half width t s / sqrt(3)
    lo, hi = t_interval([1.0, 2.0, 3.0])
    assert lo == pytest.approx(2 - 4.302652729911275 / math.sqrt(3))
    assert hi == pytest.approx(2 + 4.302652729911275 / math.sqrt(3))
    assert all(math.isnan(v) for v in t_interval([5.0]))


FLAKY = '''
import os
from pathlib import Path

from ris_controller.algorithms.algorithm1 import Algorithm1

WHERE = Path(os.environ["RIS_FLAKY_DIR"])


class FailsOnce(Algorithm1):
    def __init__(self, context, options):
        marker = WHERE / "failed-once"
        if not marker.exists():
            marker.write_text("1")
            raise RuntimeError("the first attempt fails")
        super().__init__(context, options)


class AlwaysFails(Algorithm1):
    def __init__(self, context, options):
        with (WHERE / "attempts").open("a") as f:
            f.write("attempt\\n")
        raise RuntimeError("this point always fails")
'''


_USER_CLUSTER = """
import sys
from distributed import LocalCluster

# the scheduler and its one worker (one thread) in this process, plain tcp on loopback
with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tcp://", host="127.0.0.1",
                  scheduler_port=0, dashboard_address=None) as cluster:
    print(cluster.scheduler_address, flush=True)
    sys.stdin.read()  # until the test stops it (SIGTERM) or goes away
"""


def _free_scheduler(tmp: Path, plugins: Path | None = None):
    """A Dask scheduler and one worker on 127.0.0.1 (an ephemeral port, no dashboard), both in one
    process of their own, as a user's script with a ``LocalCluster`` would run them: one Python
    with Dask imported, not one for the scheduler and one for the worker (``dask scheduler`` and
    ``dask worker``, whose nanny would be a third)."""
    env = ENV if plugins is None else {  # the user's plugin module on the worker's path
        **ENV, "RIS_FLAKY_DIR": str(plugins), "PYTHONPATH": os.pathsep.join([str(plugins), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, "-c", _USER_CLUSTER], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True, env=env, cwd=tmp)
    address = proc.stdout.readline().strip()
    if not address:
        _stop([proc])
    assert address.startswith("tcp://127.0.0.1:"), "the user's cluster wrote no address"
    return address, [proc]


def _stop(procs):
    for p in reversed(procs):
        if p.poll() is None:
            p.terminate()
    for p in reversed(procs):
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


@pytest.fixture(scope="module")
def plugins(tmp_path_factory) -> Path:
    """A user's plugin module (FLAKY's algorithms), there before the user's cluster starts, on its
    worker's path; the directory its markers go to (RIS_FLAKY_DIR)."""
    where = tmp_path_factory.mktemp("plugins")
    (where / "flaky_alg.py").write_text(FLAKY)
    return where


@pytest.fixture(scope="module")
def user_cluster(tmp_path_factory, plugins):
    """The user's own Dask cluster (a scheduler and one worker, plain tcp on loopback), shared by
    the tests that run `campaign --scheduler` in this process: each such run would otherwise pay a
    Python start-up, Dask's import and a LocalCluster's worker processes before its first point.
    The product never starts a scheduler of its own for --scheduler; the tests start this one as
    a user would. The tests about the campaign process itself (a kill, Ctrl-C, the local cluster's
    TLS, --workers) still run it as a command of its own."""
    address, procs = _free_scheduler(tmp_path_factory.mktemp("cluster"), plugins)
    try:
        yield address
    finally:
        _stop(procs)


def _campaign(capsys, address, *args: str):
    """`ris-testbed campaign ARGS --scheduler ADDRESS` in this process, as the command line runs it."""
    return run_main(main, ["campaign", *args, "--scheduler", address], capsys)


def test_external_scheduler_gives_the_same_summary_csv(local_run, user_cluster, capsys):
    tmp, base, grid, _ = local_run
    address = user_cluster
    assert address.startswith("tcp://127.0.0.1:")  # a cluster without TLS, as the warning below says
    res = _campaign(capsys, address, "--config", str(base), "--grid", str(grid), "--out", str(tmp / "remote"))
    assert res.returncode == 0, res.stderr
    assert f"Dask scheduler {address}" in res.stdout and "dashboard off" in res.stdout
    assert (tmp / "remote" / "summary.csv").read_bytes() == (tmp / "out" / "summary.csv").read_bytes()
    # a cluster without TLS works, with one warning naming the section that says how to secure it
    (warning,) = [line for line in res.stderr.splitlines() if "scheduler_without_tls" in line]
    assert "docs/campaigns.md, section 'Security (TLS)'" in warning and address in warning


def test_killed_campaign_resumes_with_only_the_missing_points(tmp_path, user_cluster, capsys):
    # 8 points: killed once 3 are recorded, the other 5 computed by the rerun (each point takes
    # far longer than the 20 ms between looks, so the kill never comes after the last)
    total = 8
    base, grid = _write(tmp_path, SLOW_BASE, {"experiment.seed": list(range(1, total // 2 + 1)),
                                              "scenario.impairments.phase_std_deg": [0, 25]})
    out = tmp_path / "out"
    args = [sys.executable, "-m", "ris_testbed.cli", "campaign", "--config", str(base), "--grid", str(grid),
            "--out", str(out), "--workers", "1", "--dashboard", "none"]
    # its own session, so the kill reaches the cluster's worker processes too
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True, env=ENV)
    try:
        deadline = time.monotonic() + 120
        while len(list((out / "points").glob("*.parquet"))) < 3 and time.monotonic() < deadline:
            assert proc.poll() is None, "the campaign ended before it could be killed"
            time.sleep(0.02)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    before = {p.name: p.stat().st_mtime_ns for p in (out / "points").glob("*.parquet")}
    assert 3 <= len(before) < total and not (out / "summary.csv").exists()
    # the reruns: on the user's cluster, in this process (the kill above is what needs a process)
    res = _campaign(capsys, user_cluster, "--config", str(base), "--grid", str(grid), "--out", str(out))
    assert res.returncode == 0, res.stderr
    manifest = json.loads((out / "campaign.json").read_text())
    assert manifest["recorded_before"] == len(before) and manifest["computed"] == total - len(before)
    assert f"{len(before)} already recorded, {total - len(before)} to compute" in res.stdout
    after = {p.name: p.stat().st_mtime_ns for p in (out / "points").glob("*.parquet")}
    assert len(after) == total and all(after[n] == t for n, t in before.items())  # untouched
    assert pq.read_table(out / "campaign.parquet").num_rows == total * 8  # 4 baselines + 2 x 2 scans
    # a third run has nothing to compute
    res = _campaign(capsys, user_cluster, "--config", str(base), "--grid", str(grid), "--out", str(out))
    assert res.returncode == 0 and f"{total} already recorded, 0 to compute" in res.stdout


def test_a_failing_point_is_recorded_and_the_others_complete(tmp_path, user_cluster, capsys, caplog):
    base = copy.deepcopy(BASE)
    base["experiment"]["algorithms"] = ["codebook"]
    base["experiment"]["thresholds_dbm"] = [-60.0]
    base["controller"] = {"codebook": {"disk_cache": False}}
    # a region behind the RIS validates as a config but the codebook refuses it when built
    b, g = _write(tmp_path, base, {"controller.codebook.region_m": [[], [[-0.5, -0.2], [0.0, 0.5], [0.0, 0.0]]]})
    res = _campaign(capsys, user_cluster, "--config", str(b), "--grid", str(g), "--out", str(tmp_path / "out"))
    assert res.returncode == 1, res.stderr
    assert "computed 2 points (1 failed)" in res.stdout
    assert "point_failed" in res.stderr and "Traceback" not in res.stderr  # one line, not Dask's traceback
    # nor through Dask's client-side logging, which in this process does not write to this stderr
    assert not [r for r in caplog.records if r.exc_info or "Traceback" in r.getMessage()]
    rows = pq.read_table(tmp_path / "out" / "campaign.parquet").to_pylist()
    failed = [r for r in rows if r["status"] == "failed"]
    assert len(failed) == 1 and "in front of the RIS" in failed[0]["error"]
    assert {r["strategy"] for r in rows if r["status"] == "ok"} >= {"optimum", "codebook"}


@pytest.mark.parametrize("grid, needle", [
    ({"experiment.seed": [1, -1]}, "grid.yaml: experiment.seed = -1: experiment.seed: must be >= 0"),
    ({"scenario.impairments.phase_sdt_deg": [1, 2]}, "phase_sdt_deg: unknown key"),
    ({"experiment.algorithms": ["algorithm1", "codebook"]}, "experiment.algorithms: takes a list per point"),
    ({"experiment.algorithms": [["algorithm1"], ["nope"]]}, "experiment.algorithms = [\"nope\"]"),
    ({"experiment.seed": []}, "experiment.seed: must be a non-empty list"),
    # the start checks of `config --check`, per point: the memory bound and the layout files
    ({"scan.points": [[3, 4], [10**9, 10**9]]},
     "grid.yaml: point scan.points = [1000000000, 1000000000]: scan.points: needs arrays of"),
    ({"scenario.ris.layout": ["hexagonal-127", "../elsewhere/layout.yaml"]},
     'grid.yaml: point scenario.ris.layout = "../elsewhere/layout.yaml": scenario.ris.layout: '),
])
def test_bad_grid_is_one_line_and_exit_2(tmp_path, capsys, grid, needle):
    b, g = _write(tmp_path, grid=grid)
    assert main(["campaign", "--config", str(b), "--grid", str(g), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert needle in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()  # nothing ran


def test_a_grid_of_a_billion_points_is_refused_in_one_line_before_it_is_built(tmp_path):
    """3 keys x 1,000 values: the size is their product, computed and bounded before any point
    is built (the command line, in a process of its own: the refusal must not wait on the points)."""
    b, g = _write(tmp_path, grid={"experiment.seed": list(range(1000)), "scenario.impairments.seed": list(range(1000)),
                                  "experiment.mc_iterations": list(range(1, 1001))})
    res = _cli("campaign", "--config", str(b), "--grid", str(g), "--out", str(tmp_path / "out"), timeout=120)
    assert res.returncode == 2
    assert res.stderr.splitlines() == [f"ris-testbed: error: {g}: 1,000,000,000 points (1000 x 1000 x 1000 values), "
                                       "more than the bound of 100,000; split the grid or raise --max-points"]
    assert res.stdout == "" and not (tmp_path / "out").exists()


def test_the_grid_bound_is_an_option(tmp_path, capsys):
    b, g = _write(tmp_path)  # 3 x 2 = 6 points
    assert main(["campaign", "--config", str(b), "--grid", str(g), "--out", str(tmp_path / "o"),
                 "--max-points", "5"]) == 2
    assert "6 points (3 x 2 values), more than the bound of 5" in capsys.readouterr().err
    assert main(["campaign", "--config", str(b), "--grid", str(g), "--out", str(tmp_path / "o"),
                 "--max-points", "0"]) == 2
    assert "--max-points must be >= 1" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    assert len(expand(load_config(b), load_grid(g), str(g), max_points=6)) == 6


def test_the_start_checks_take_each_point_whole(tmp_path):
    """A scan too large for the base's layout is no error when every point sets a small layout."""
    base = {**BASE, "scenario": {"ris": {"layout": "rectangular-200x200"}},
            "limits": {"max_array_bytes": 64 * 2**20}}
    b, g = _write(tmp_path, base, {"scenario.ris.layout": ["hexagonal-127", "hexagonal-37"],
                                   "scan.points": [[3, 4], [100, 100]]})
    assert len(expand(load_config(b), load_grid(g), str(g))) == 4  # 100 x 100 x 127 x 16 B = 19 MiB
    b, g = _write(tmp_path, base, {"scan.points": [[3, 4], [100, 100]]})  # 100 x 100 x 40,000 x 16 B
    with pytest.raises(ConfigError, match=r"point scan.points = \[100, 100\]: scan.points: needs arrays"):
        expand(load_config(b), load_grid(g), str(g))


def test_a_point_needs_no_network_key(tmp_path, monkeypatch):
    """A point runs simulate, which sends no datagram: `config --check`'s key check is left out,
    so a base config with authentication on and no key file still expands."""
    monkeypatch.setenv("HOME", str(tmp_path / "home"))  # no ~/.config/ris-testbed/testbed.key
    base = {k: v for k, v in BASE.items() if k != "network"}
    b, g = _write(tmp_path, base)
    assert len(expand(load_config(b), load_grid(g), str(g))) == 6


def test_a_point_file_holding_another_points_result_is_recomputed(local_run, user_cluster, tmp_path, capsys):
    """A file named by one point's hash but holding another's (copied by hand) is no result: it
    is set aside, not overwritten, and the point is computed again (else seed 3 twice, no seed 1)."""
    import shutil

    tmp, base, grid, _ = local_run
    out = tmp_path / "out"
    shutil.copytree(tmp / "out", out)
    points = expand(load_config(base), load_grid(grid), str(grid))
    seed = {(p.values["experiment.seed"], p.values["scenario.impairments.phase_std_deg"]): p.hash for p in points}
    victim, other = PointFile(out, seed[(1, 0.0)]).path, PointFile(out, seed[(3, 0.0)]).path
    shutil.copyfile(other, victim)
    res = _campaign(capsys, user_cluster, "--config", str(base), "--grid", str(grid), "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert "5 already recorded, 1 to compute" in res.stdout
    assert f"{victim} holds point {seed[(3, 0.0)]}, not its name's" in res.stdout
    assert (victim.parent / (victim.name + ".rejected")).read_bytes() == other.read_bytes()  # kept
    rows = [r for r in pq.read_table(out / "campaign.parquet").to_pylist() if r["strategy"] == "mc"]
    assert sorted((r["experiment.seed"], r["scenario.impairments.phase_std_deg"]) for r in rows) == sorted(seed)
    assert (out / "summary.csv").read_bytes() == (tmp / "out" / "summary.csv").read_bytes()


PROBE = """
import json, socket, sys
from distributed import Client
from distributed.security import Security

address = sys.stdin.readline().strip()  # armed before the campaign starts: imports done
host, port = address.removeprefix("tls://").rsplit(":", 1)
result = {}
def listening():
    try:
        with socket.create_connection((host, int(port)), timeout=5):
            return True
    except OSError:
        return False
result["listening_before"] = listening()
for name, addr, kw in (("plain", f"tcp://{host}:{port}", {}),
                       ("other_credentials", address, {"security": Security.temporary()})):
    try:
        Client(addr, timeout="10s", **kw).close()
        result[name] = "connected"
    except Exception as exc:
        result[name] = type(exc).__name__
result["listening_after"] = listening()
print(json.dumps(result), flush=True)
"""


def _descendants(pid: int) -> list[int]:
    """The live processes below ``pid`` (its cluster's worker processes, Python's resource tracker)."""
    parents = {}
    for entry in Path("/proc").iterdir():
        with contextlib.suppress(OSError, ValueError, IndexError):
            if entry.name.isdigit():
                parents[int(entry.name)] = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
    found, frontier = [], [pid]
    while frontier:
        frontier = [child for child, parent in parents.items() if parent in frontier]
        found += frontier
    return found


@contextlib.contextmanager
def _held(pids: list[int]):
    """The processes stopped (SIGSTOP) inside the block, continued after it, whatever happens."""
    for p in pids:
        with contextlib.suppress(ProcessLookupError):
            os.kill(p, signal.SIGSTOP)
    try:
        yield
    finally:
        for p in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p, signal.SIGCONT)


def test_the_local_cluster_refuses_a_client_without_the_campaigns_credentials(local_run, tmp_path):
    """While a campaign runs, a plain Client to its scheduler's port (and one with TLS credentials
    of its own) cannot connect; the campaign's rows are those of local_run's campaign.

    Its worker is held (SIGSTOP) while the probe tries, so no point can finish and the campaign,
    its scheduler with it, is still running whatever the probe's pace: local_run's own 6 points
    suffice, not extra points computed only to take time."""
    tmp, base, grid, _ = local_run
    probe = subprocess.Popen([sys.executable, "-c", PROBE], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                             stderr=subprocess.DEVNULL, text=True, env=ENV)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "ris_testbed.cli", "campaign", "--config", str(base), "--grid",
                             str(grid), "--out", str(out), "--workers", "1", "--dashboard", "none"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                            env={**ENV, "PYTHONUNBUFFERED": "1"})
    try:
        line = next((x for x in proc.stdout if "Dask scheduler " in x), "")
        assert line, "the campaign ended without naming its scheduler"
        address = line.split("Dask scheduler ")[1].split(",")[0]
        assert address.startswith("tls://127.0.0.1:")
        # the line comes once the local cluster's worker has joined: it is there to hold
        with _held(_descendants(proc.pid)):
            verdict, _ = probe.communicate(address + "\n", timeout=120)
            still_running = proc.poll() is None
        rest, _ = proc.communicate(timeout=240)
    finally:
        for p in (probe, proc):
            if p.poll() is None:
                p.kill()
                p.wait()
    result = json.loads(verdict)
    assert still_running and result["listening_before"] and result["listening_after"]  # up throughout
    assert result["plain"] != "connected" and result["other_credentials"] != "connected"
    points = expand(load_config(base), load_grid(grid), "grid.yaml")  # local_run's points
    assert proc.returncode == 0 and f"computed {len(points)} points (0 failed)" in rest
    for p in points:
        mine, theirs = (pq.read_table(PointFile(d, p.hash).path) for d in (out, tmp / "out"))
        assert point_summary(mine) == point_summary(theirs)
        assert mine.drop(["point_wall_time_s"]).equals(theirs.drop(["point_wall_time_s"]))


def test_usage_errors_exit_2(tmp_path, capsys):
    b, g = _write(tmp_path)
    assert main(["campaign", "--config", str(b), "--grid", str(g), "--out", str(tmp_path / "o"),
                 "--scheduler", "tcp://127.0.0.1:1", "--workers", "2"]) == 2
    assert "--workers is for the local cluster" in capsys.readouterr().err
    assert main(["campaign", "--config", str(b), "--grid", str(g), "--out", str(tmp_path / "o"),
                 "--replicate", "scan.step_m"]) == 2
    assert "--replicate scan.step_m: not a key" in capsys.readouterr().err


def test_plot_draws_ci_bands(local_run, tmp_path):
    tmp, _, _, _ = local_run
    out = tmp_path / "fig.png"
    assert main(["campaign", "plot", str(tmp / "out"), "--x", "scenario.impairments.phase_std_deg",
                 "--y", "median_gap_to_optimum_db", "--output", str(out)]) == 0
    assert out.stat().st_size > 10_000
    assert main(["campaign", "plot", str(tmp / "out"), "--x", "nope", "--y", "median_dbm"]) == 2


def test_ctrl_c_is_one_line_and_exit_130_and_the_rerun_completes(tmp_path, user_cluster, capsys):
    base = copy.deepcopy(SLOW_BASE)
    base["scan"]["points"] = [4, 6]
    # Four points: the interrupt comes once two are recorded, while the third runs (the two left
    # are a second of work on one worker, fifty times the 20 ms between looks; no new point is
    # recorded once the signal is there); the rerun then computes the other two.
    points = 4
    b, g = _write(tmp_path, base, {"experiment.seed": list(range(1, points + 1))})
    out = tmp_path / "out"
    args = [sys.executable, "-m", "ris_testbed.cli", "campaign", "--config", str(b), "--grid", str(g),
            "--out", str(out), "--workers", "1", "--dashboard", "none"]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            env=ENV,
                            # a shell may start it with SIGINT ignored; a user's Ctrl-C is not
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 120
        while len(list((out / "points").glob("*.parquet"))) < 2 and time.monotonic() < deadline:
            assert proc.poll() is None, "the campaign ended before it could be interrupted"
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    recorded = len(list((out / "points").glob("*.parquet")))
    if proc.returncode == 0:  # every point finished before the signal arrived: nothing to check
        pytest.skip("the campaign finished before the interrupt")
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1] == (f"ris-testbed campaign: interrupted: {recorded} of {points} points "
                                            f"recorded in {out}; the same command computes the rest")
    assert recorded < points
    # the rerun: on the user's cluster, in this process (the interrupt above is what needs a process)
    res = _campaign(capsys, user_cluster, "--config", str(b), "--grid", str(g), "--out", str(out))
    assert res.returncode == 0 and f"{recorded} already recorded, {points - recorded} to compute" in res.stdout


def test_a_point_is_retried_once_then_recorded_failed(tmp_path, plugins, user_cluster, capsys, monkeypatch):
    """On the user's cluster, whose worker has the user's plugin module (the retries are Dask's,
    the same on any cluster); the campaign in this process checks the points with it too."""
    monkeypatch.syspath_prepend(str(plugins))
    monkeypatch.setenv("RIS_FLAKY_DIR", str(plugins))
    base = copy.deepcopy(BASE)
    base["experiment"]["thresholds_dbm"] = [-60.0]
    b, g = _write(tmp_path, base, {"experiment.algorithms": [["flaky_alg:FailsOnce"], ["flaky_alg:AlwaysFails"]]})
    res = _campaign(capsys, user_cluster, "--config", str(b), "--grid", str(g), "--out", str(tmp_path / "out"))
    assert res.returncode == 1 and "computed 2 points (1 failed)" in res.stdout, res.stderr
    rows = pq.read_table(tmp_path / "out" / "campaign.parquet").to_pylist()
    ok = [r for r in rows if r["strategy"] == "flaky_alg:FailsOnce"]
    assert (plugins / "failed-once").exists() and len(ok) == 1 and ok[0]["status"] == "ok"  # the retry succeeded
    (failed,) = [r for r in rows if r["status"] == "failed"]
    assert "this point always fails" in failed["error"]
    assert (plugins / "attempts").read_text().count("attempt") == 2  # one try and one retry
    # progress (a log event off a terminal): points done of all, failures, rate and ETA
    events = [json.loads(line) for line in res.stderr.splitlines() if line.startswith("{") and '"progress"' in line]
    last = events[-1]
    assert (last["point"], last["points_total"], last["failures"]) == (2, 2, 1)
    assert last["eta_s"] == 0.0 and last["points_per_min"] > 0


def test_a_speed_sweep_of_continuous_scans_gives_outage_per_strategy_and_speed(tmp_path, user_cluster, capsys):
    """scan.speed_m_s in the grid (mobility's one speed key): every point's rows carry its
    summary's mobility block, equal to simulate's, and summary.csv its outage per speed."""
    base = {"scan": {"points": [2, 5], "step_m": 0.05, "origin_m": [0.6, 0.2, 0.0], "mode": "continuous"},
            "experiment": {"algorithms": ["algorithm1"], "thresholds_dbm": [-50.0]},
            "controller": {"max_trials": 10}, "network": {"require_auth": False}}
    grid = {"experiment.seed": [1, 2], "scan.speed_m_s": [0.1, 0.5]}
    b, g = _write(tmp_path, base, grid)
    res = _campaign(capsys, user_cluster, "--config", str(b), "--grid", str(g), "--out", str(tmp_path / "out"))
    assert res.returncode == 0, res.stderr
    points = expand(load_config(b), load_grid(g), str(g))
    for i, p in enumerate(points):
        rows = [x for x in pq.read_table(PointFile(tmp_path / "out", p.hash).path).to_pylist()
                if x["speed_m_s"] is not None]
        expected = run_simulation(copy.deepcopy(p.cfg), tmp_path / f"sim{i}", plots=False)["mobility"]
        want = {(name, e["speed_m_s"]): e for group in ("baselines", "algorithms")
                for name, per in expected[group].items() for by in per.values() for e in by.values()}
        assert {(x["strategy"], x["speed_m_s"]) for x in rows} == set(want)
        assert {"oracle", "algorithm1"} <= {x["strategy"] for x in rows}
        for x in rows:
            e = want[(x["strategy"], x["speed_m_s"])]
            assert x["speed_m_s"] == p.values["scan.speed_m_s"]
            assert (x["outage"], x["trials"], x["adaptations"]) == (e["outage"], e["trials"], e["adaptations"])
    import csv

    text = (tmp_path / "out" / "summary.csv").read_text()
    rows = list(csv.DictReader(line for line in text.splitlines() if not line.startswith("#")))
    outage = {(r["strategy"], float(r["scan.speed_m_s"])): r for r in rows if r["metric"] == "outage"}
    assert set(outage) >= {("algorithm1", 0.1), ("algorithm1", 0.5), ("oracle", 0.1), ("oracle", 0.5)}
    assert all(r["n"] == "2" for r in outage.values())  # across the two seeds
    for v in (0.1, 0.5):  # no algorithm below the upper bound, in the campaign's means too
        assert float(outage[("algorithm1", v)]["mean"]) >= float(outage[("oracle", v)]["mean"])
    fig = tmp_path / "outage.png"
    assert main(["campaign", "plot", str(tmp_path / "out"), "--x", "scan.speed_m_s", "--y", "outage",
                 "--output", str(fig)]) == 0
    assert fig.stat().st_size > 0
