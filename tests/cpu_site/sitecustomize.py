"""Counts every Python process a profiled test run starts (tests/cpu_profile.py puts this directory on
the children's PYTHONPATH): one line per process in $RIS_TESTBED_CPU_LOG/procs.log, grandchildren
(a demo's daemons, Dask's workers) included. Only ever on the path of a run profiled on purpose."""
import os
import sys

_dir = os.environ.get("RIS_TESTBED_CPU_LOG")
if _dir:
    try:
        with open(os.path.join(_dir, "procs.log"), "a") as _f:
            # one line each, whatever the arguments hold (a `-c` script spans several)
            _f.write(f"{os.getpid()}\t{os.getppid()}\t{' '.join(sys.orig_argv[1:4])!r}\n")
    except OSError:
        pass
