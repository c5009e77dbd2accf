"""The suite's fork server (tests/forkserver.py): a forked child is what `python -m module` would be,
as DaemonSet and the tests see a process: exit status, death by signal, SIGINT as KeyboardInterrupt,
argv, environment, working directory, output in the log, and no zygote left once it is closed."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

import forkserver

CHILD = '''
import json, os, signal, sys, time
what = sys.argv[1]
if what == "report":
    print(json.dumps({"argv": sys.argv, "env": os.environ.get("FS_PROBE"), "blas": os.environ.get("OPENBLAS_NUM_THREADS"),
                      "cwd": os.getcwd(), "path0": sys.path[0], "name": __name__,
                      "sigint": signal.getsignal(signal.SIGINT) is signal.default_int_handler,
                      "sigchld": signal.getsignal(signal.SIGCHLD) == signal.SIG_DFL,
                      "sigterm": signal.getsignal(signal.SIGTERM) == signal.SIG_DFL}), flush=True)
    sys.exit(int(sys.argv[2]))
if what == "busy":
    sum(range(3_000_000))
    sys.exit(0)
print("ready", flush=True)
try:
    while True:
        time.sleep(0.05)
except KeyboardInterrupt:
    if what == "catch":
        print("interrupted", flush=True)
        sys.exit(5)
    raise
'''


def wait_for(cond, timeout_s, what):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture(scope="module")
def server():
    s = forkserver.ForkServer()
    yield s
    s.close()


@pytest.fixture
def child(tmp_path, server):
    (tmp_path / "fs_child.py").write_text(CHILD)
    log_path = tmp_path / "child.log"
    started = []

    def start(*argv, env=None):
        with open(log_path, "ab") as log, open(os.devnull, "rb") as null:
            proc = server.spawn("fs_child", list(argv), stdin=null.fileno(), stdout=log.fileno(),
                                stderr=log.fileno(), env={**os.environ, **(env or {})}, cwd=str(tmp_path))
        started.append(proc)
        return proc

    start.log = lambda: log_path.read_text() if log_path.exists() else ""
    yield start
    for proc in started:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


def test_exit_code_argv_env_cwd_and_log(child, tmp_path):
    proc = child("report", "3", "a b", env={"FS_PROBE": "hello"})
    assert proc.wait(20) == 3
    assert proc.returncode == 3 and proc.poll() == 3
    seen = json.loads(child.log().splitlines()[-1])
    assert seen["argv"] == [str(tmp_path / "fs_child.py"), "report", "3", "a b"]
    # the environment asked for, not the zygote's (which has OPENBLAS_NUM_THREADS=1 of its own)
    assert seen["env"] == "hello" and seen["blas"] == os.environ.get("OPENBLAS_NUM_THREADS")
    assert seen["cwd"] == str(tmp_path) and seen["path0"] == str(tmp_path)
    assert seen["name"] == "__main__"
    assert seen["sigint"] and seen["sigchld"] and seen["sigterm"], seen


def test_death_by_signal_is_a_negative_returncode(child):
    proc = child("loop")
    wait_for(lambda: "ready" in child.log(), 20, "the child to start")
    assert proc.poll() is None
    with pytest.raises(subprocess.TimeoutExpired):
        proc.wait(0.05)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(20) == -signal.SIGTERM
    proc.send_signal(signal.SIGTERM)  # as Popen: nothing once it has exited


def test_sigint_reaches_keyboardinterrupt_handling(child):
    caught = child("catch")
    uncaught = child("loop")
    wait_for(lambda: child.log().count("ready") == 2, 20, "both children to start")
    caught.send_signal(signal.SIGINT)
    uncaught.send_signal(signal.SIGINT)
    assert caught.wait(20) == 5
    assert "interrupted" in child.log()
    assert uncaught.wait(20) == -signal.SIGINT  # as Python ends on an uncaught KeyboardInterrupt
    assert "KeyboardInterrupt" in child.log()  # the uncaught one's traceback, as Python prints it


def test_kill_and_the_cpu_it_reports(child, server):
    cpu0 = server.cpu_s
    assert child("busy").wait(20) == 0
    assert server.cpu_s > cpu0  # the child's rusage, reported with its exit status
    proc = child("loop")
    wait_for(lambda: "ready" in child.log(), 20, "the child to start")
    proc.kill()
    assert proc.wait(20) == -signal.SIGKILL


def test_an_interpreter_setting_that_differs_is_popen(tmp_path, server):
    assert server.compatible(dict(os.environ))
    assert not server.compatible({**os.environ, "PYTHONPATH": str(tmp_path)})
    assert not server.compatible({**os.environ, "PYTHONHASHSEED": "7"})
    assert server.compatible({**os.environ, "RIS_TESTBED_X": "1"})  # read at run time, as any child would


def test_the_zygote_and_its_children_are_gone_after_close(tmp_path):
    (tmp_path / "fs_child.py").write_text(CHILD)
    s = forkserver.ForkServer()
    with open(tmp_path / "log", "ab") as log:
        proc = s.spawn("fs_child", ["loop"], stdin=0, stdout=log.fileno(), stderr=log.fileno(),
                       env=dict(os.environ), cwd=str(tmp_path))
    wait_for(lambda: "ready" in (tmp_path / "log").read_text(), 20, "the child to start")
    zygote = s.pid
    s.close()
    assert s._proc.returncode is not None  # reaped by us: no zygote left
    with pytest.raises(ProcessLookupError):
        os.kill(zygote, 0)
    wait_for(lambda: not os.path.exists(f"/proc/{proc.pid}") or _zombie_or_gone(proc.pid), 20,
             "the zygote's child to be killed with it")


def _zombie_or_gone(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except OSError:
        return True


def test_the_zygote_exits_when_its_worker_dies(tmp_path):
    # a worker killed outright never closes its end: the zygote sees EOF (or its parent change) and ends
    code = ("import sys, forkserver; s = forkserver.ForkServer(); print(s.pid, flush=True); "
            "import os; os.kill(os.getpid(), 9)")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([os.path.dirname(forkserver.__file__),
                                                       os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    zygote = int(out.stdout.split()[0])
    wait_for(lambda: _zombie_or_gone(zygote), 30, "the orphaned zygote to exit")


def test_daemonset_starts_a_daemon_through_the_hook(tmp_path):
    from daemon_harness import small_config
    from ris_testbed import procs

    forked = os.environ.get("RIS_TESTBED_FORK_DAEMONS", "1") != "0"
    assert (procs.spawn_daemon is forkserver.spawn_daemon) == forked  # the escape hatch is plain Popen
    path = procs.run_config(small_config(), tmp_path / "run.yaml")
    with procs.DaemonSet(path, tmp_path / "logs") as d:
        proc = d.start("emulator")
        assert isinstance(proc, forkserver.ForkedProcess if forked else subprocess.Popen)
        assert proc.poll() is None
        codes = d.stop()
    assert codes == {"emulator": 0}  # SIGTERM: a clean stop
    assert "listening on" in (tmp_path / "logs" / "emulator.log").read_text()
