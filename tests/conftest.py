import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

import asyncio
import atexit
import os
import shutil
import tempfile

import pytest

# The default key file is ~/.config/ris-testbed/testbed.key: the suite must never read or write the
# user's key, so home is a fresh directory (a test that needs a key makes one, mode 0600).
_home = tempfile.mkdtemp(prefix="ris-testbed-home-")
os.environ["HOME"] = _home
atexit.register(shutil.rmtree, _home, ignore_errors=True)

# The codebook algorithm caches on disk; the suite must never write to the user's ~/.cache.
if "RIS_TESTBED_CACHE" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="ris-testbed-cache-")
    os.environ["RIS_TESTBED_CACHE"] = _cache
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)

# One warm bytecode cache for the processes the suite starts, where PYTHONDONTWRITEBYTECODE is set
# (tests/bytecode_cache.py says why): before the workers are spawned, so they inherit it.
if hasattr(os, "getuid"):
    import bytecode_cache

    bytecode_cache.share()

# Each test worker (pytest-xdist's gw0, gw1, ...) hands out daemon ports from a range of its own,
# below the kernel's ephemeral ports: a port a test released for its daemons (or one a killed
# daemon held, about to be restarted) cannot be taken by another worker in between. The range is
# claimed with a lock file held for the process's life, so two suites on one machine (two
# checkouts, two CI jobs) never share one either: with fixed ranges per worker name, both suites'
# gw0 drew from the same ports, and a port one chose could be bound by the other before its
# daemon or status query bound it ("Address already in use", a failure by chance).
_worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
_index = int(_worker[2:]) if _worker[2:].isdigit() else 0
_PORT_SLOTS_LO, _PORT_SLOT_WIDTH, _PORT_SLOTS = 15_000, 1_000, 17  # 15000-31999, below 32768
_port_slot_lock = []  # the open, locked file: released by the kernel when this process ends


def _claim_port_range() -> str:
    try:
        import fcntl
    except ImportError:  # no flock (Windows): a fixed range per worker, as before
        lo = _PORT_SLOTS_LO + _PORT_SLOT_WIDTH * (_index % _PORT_SLOTS)
        return f"{lo}-{lo + _PORT_SLOT_WIDTH}"
    for k in range(_PORT_SLOTS):
        lo = _PORT_SLOTS_LO + _PORT_SLOT_WIDTH * ((_index + k) % _PORT_SLOTS)
        f = open(os.path.join(tempfile.gettempdir(), f"ris-testbed-ports-{lo}.lock"), "a")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.close()
            continue
        _port_slot_lock.append(f)
        return f"{lo}-{lo + _PORT_SLOT_WIDTH}"
    raise RuntimeError(f"every test port range in {_PORT_SLOTS_LO}-{lo + _PORT_SLOT_WIDTH} is taken by other "
                       "test runs: set RIS_TESTBED_PORT_RANGE=LO-HI")


# A range the user set is kept. One this file set in the process that started the workers (the
# xdist controller imports it too) is inherited by every worker: each claims its own instead
# (before, with setdefault, all the workers of a run silently shared the controller's range).
_OURS = "RIS_TESTBED_PORT_RANGE_FROM_CONFTEST"
if "RIS_TESTBED_PORT_RANGE" not in os.environ or os.environ.get(_OURS) == "1":
    os.environ["RIS_TESTBED_PORT_RANGE"] = _claim_port_range()
    os.environ[_OURS] = "1"


# Driver tests in memory run on a virtual clock (ris_testbed.fakes.memory.VirtualClockLoop), so the
# drivers' timeouts and sleeps cost no wall time: mark them (or a module, with pytestmark)
# `virtual_clock`; a test marked `real_io` (a real socket or pty) runs on the ordinary loop.
def pytest_configure(config):
    config.addinivalue_line("markers", "slow: starts processes (daemons, a browser, Dask) or runs whole "
                                       "simulations; `make test-fast` leaves these out")
    config.addinivalue_line("markers", "virtual_clock: run on a loop whose clock jumps to the next timer")
    config.addinivalue_line("markers", "real_io: real sockets or ptys: the ordinary event loop, even in a "
                                       "virtual_clock module")
    # Per-test CPU (this process's and its children's) and Python processes started: tests/cpu_profile.py.
    if os.environ.get("RIS_TESTBED_CPU_LOG"):
        from cpu_profile import CpuLog

        config.pluginmanager.register(CpuLog(os.environ["RIS_TESTBED_CPU_LOG"]), "ris-testbed-cpu-log")
        site = str(Path(__file__).parent / "cpu_site")  # each Python process below counts itself
        if site not in os.environ.get("PYTHONPATH", "").split(os.pathsep):
            os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [os.environ.get("PYTHONPATH"), site]))


# `-n auto` (make test, CI) starts two workers per usable core, not one: about a third of the
# suite's wall time is process tests waiting on other processes (daemons, Chromium, Dask), and a
# second worker per core fills those waits (2 cores, quiet: 253 s with 2 workers, 227 s with 4).
# PYTEST_XDIST_AUTO_NUM_WORKERS still decides when set, as xdist documents.
def pytest_xdist_auto_num_workers(config):
    if os.environ.get("PYTEST_XDIST_AUTO_NUM_WORKERS"):
        return None  # xdist's own provider reads it
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return 2 * cores


def pytest_asyncio_loop_factories(config, item):
    if item.get_closest_marker("virtual_clock") is not None and item.get_closest_marker("real_io") is None:
        from ris_testbed.fakes.memory import VirtualClockLoop

        return {"virtual_clock": VirtualClockLoop}
    return {"asyncio": asyncio.new_event_loop}


# The modules whose tests start OS processes (daemons, demo, Chromium, Dask) or simulate whole
# scans: `make test-fast` (pytest -m "not slow") is the rest, the in-memory suite for the edit-test
# loop. `make test` and CI run everything.
SLOW_MODULES = frozenset({
    "test_algorithms", "test_auth_e2e", "test_bench", "test_bench_optimum", "test_campaign", "test_chaos",
    "test_daemons", "test_fake_device_cli", "test_forkserver", "test_group_records", "test_operator", "test_fake_lab", "test_hardware_loop", "test_hardware_path",
    "test_hostile", "test_kept_figure", "test_light_install", "test_loss_bound", "test_mobility", "test_plots",
    "test_progress", "test_reliability_config", "test_reliability_faults", "test_reliability_silent",
    "test_reliability_udp", "test_replay_after_restart", "test_restarts", "test_resume_records",
    "test_run_figures", "test_run_identity", "test_run_record", "test_runs", "test_secure_defaults",
    "test_simperf", "test_simulate", "test_user_files", "test_watch", "test_watch_browser", "test_watch_hostile", "test_watch_runs",
    "test_multi_ue_daemons", "test_multi_ue_results", "test_watch_multi_ue", "test_multi_ue_vclock",
    "test_bytecode_cache",
})


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.module is not None and item.module.__name__.rpartition(".")[2] in SLOW_MODULES:
            item.add_marker(pytest.mark.slow)


# The daemons DaemonSet starts are forked from a process per worker that has imported them already
# (tests/forkserver.py): about 0.25 s of CPU saved per start, ~235 starts in the suite.
# RIS_TESTBED_FORK_DAEMONS=0 starts each with `python -m` as the product does.
if os.environ.get("RIS_TESTBED_FORK_DAEMONS", "1") != "0" and os.name == "posix":
    import forkserver
    from ris_testbed import procs as _procs

    _procs.spawn_daemon = forkserver.spawn_daemon

    def pytest_sessionfinish(session, exitstatus):
        forkserver.shutdown()
