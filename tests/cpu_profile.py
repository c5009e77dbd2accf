"""Where the suite's CPU goes: `RIS_TESTBED_CPU_LOG=DIR pytest ...` writes one line per test.

Wall time on a shared 2-core machine says little (other work inflates it); CPU does not: each test's
line has the CPU of the test process (resource.RUSAGE_SELF) and of the processes it started and
waited for (RUSAGE_CHILDREN: daemons, `ris-testbed` runs, Chromium), as deltas over the test, and
how many Python processes it started (subprocess.Popen with a Python interpreter or one of the
project's console scripts, which are Python, and the daemons forked by tests/forkserver.py, whose
CPU the fork server reports as each exits, its own CPU with it). Each xdist worker writes its own file in DIR;
`python tests/cpu_profile.py DIR` sums them per file.

Off unless the variable is set: nothing is patched and nothing is written.
"""
import os
import resource
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import pytest

_PY_NAMES = ("python", "ris-testbed", "channel-emulator", "ris-controller", "ue-agent")
_spawned = [0]


def _is_python(args) -> bool:
    argv0 = args if isinstance(args, (str, bytes, os.PathLike)) else (args[0] if args else "")
    name = os.path.basename(os.fsdecode(argv0)).split()[0] if argv0 else ""
    return any(n in name for n in _PY_NAMES)


def _forked():
    return sys.modules.get("forkserver")  # tests/forkserver.py, when the suite forks its daemons


def _cpu() -> float:
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    # a forked daemon is the zygote's child, not ours: its CPU (and the zygote's) as the zygote reports it
    forked = _forked().forked_cpu_s() if _forked() else 0.0
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime + forked


def _started() -> int:
    return _spawned[0] + (_forked().forked_count() if _forked() else 0)


class CpuLog:
    def __init__(self, out_dir: str):
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
        self._file = open(Path(out_dir) / f"cpu-{worker}-{os.getpid()}.tsv", "a", buffering=1)
        init = subprocess.Popen.__init__

        def counting_init(popen, args, *a, **kw):
            if _is_python(args):
                _spawned[0] += 1
            init(popen, args, *a, **kw)

        subprocess.Popen.__init__ = counting_init

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(self, item, nextitem):
        cpu0, n0 = _cpu(), _started()
        yield
        self._file.write(f"{item.nodeid}\t{_cpu() - cpu0:.3f}\t{_started() - n0}\n")


def summarise(out_dir: str, top: int = 25) -> None:
    per_file, per_test = defaultdict(lambda: [0.0, 0, 0]), []
    for path in Path(out_dir).glob("cpu-*.tsv"):
        for line in path.read_text().splitlines():
            nodeid, cpu, spawned = line.split("\t")
            entry = per_file[nodeid.split("::")[0]]
            entry[0] += float(cpu)
            entry[1] += int(spawned)
            entry[2] += 1
            per_test.append((float(cpu), int(spawned), nodeid))
    total = sum(e[0] for e in per_file.values())
    print(f"total CPU {total:.1f} s over {sum(e[2] for e in per_file.values())} tests, "
          f"{sum(e[1] for e in per_file.values())} Python processes started")
    procs = Path(out_dir) / "procs.log"
    if procs.exists():  # tests/cpu_site: every Python process, grandchildren and xdist workers included
        print(f"{len(procs.read_text().splitlines())} Python processes in all (procs.log)")
    print(f"{'CPU s':>8} {'procs':>6} {'tests':>6}  file")
    for name, (cpu, spawned, n) in sorted(per_file.items(), key=lambda kv: -kv[1][0])[:top]:
        print(f"{cpu:8.1f} {spawned:6d} {n:6d}  {name}")
    print(f"\n{'CPU s':>8} {'procs':>6}  test")
    for cpu, spawned, nodeid in sorted(per_test, reverse=True)[:top]:
        print(f"{cpu:8.1f} {spawned:6d}  {nodeid}")


if __name__ == "__main__":
    summarise(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 25)
