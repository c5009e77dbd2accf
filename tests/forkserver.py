"""Start the daemons by forking one process that has already imported them (the suite's CPU, issue 27).

A daemon's start costs about 0.3 s of CPU, almost all of it imports (numpy, the codecs, yaml,
structlog, asyncio), and the suite starts about 235 of them. Here one process per test worker, the
zygote, imports the three daemons' modules once; for each start it forks a child that becomes what
``python -m <module> <argv>`` would be: fds 0/1/2 as asked (the log file, sent with SCM_RIGHTS),
the other fds closed, ``os.environ``, ``sys.argv``, the working directory and ``sys.path[0]`` set,
signal dispositions as a fresh interpreter has them, then the module run as ``__main__`` and the
exit status as Python's own (SystemExit's code; -SIGINT for an uncaught KeyboardInterrupt).

The zygote reaps its children and reports each exit status (as Popen's returncode) and CPU time
(wait4's rusage) to the worker; :class:`ForkedProcess` is the Popen-like handle DaemonSet and the
tests hold (pid, poll, wait, returncode, send_signal, kill, terminate). The zygote imports nothing
that starts a thread or an event loop; OpenBLAS's thread pool is kept to one thread
(OPENBLAS_NUM_THREADS=1 in the zygote) so that no thread exists at fork. It exits when the worker's
end of the socket closes (the worker ended or died) or its parent changes, killing any child left.

What a forked child shares with its siblings and a Popen'd daemon would not: the zygote's hash
seed (PYTHONHASHSEED) and a BLAS limited to one thread. A start whose environment differs from the
zygote's in what the interpreter reads at start-up (PYTHON*, locale, BLAS threads) is a plain Popen.

``RIS_TESTBED_FORK_DAEMONS=0`` turns it off (tests/conftest.py sets the hook otherwise).
"""

from __future__ import annotations

import atexit
import json
import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time

__all__ = ["ForkServer", "ForkedProcess", "spawn_daemon", "shutdown", "forked_cpu_s", "forked_count"]

PRELOAD = (
    "channel_emulator.daemon", "ris_controller.daemon", "ue_agent.daemon",
    # imported by the daemons at run time (run_daemon's checks, the lanes, the loop)
    "ris_core.net.endpoint", "ris_core.net.auth", "ris_core.model.signal_model", "ris_core.model.mobility",
    "ris_core.model.ues", "ris_core.drivers", "ris_core.shell.udp", "uvloop",
)

# What the interpreter reads from the environment at start-up (or numpy at import): a child whose
# environment differs here from the zygote's would not be what `python -m` gives, so it is Popen'd.
_STARTUP_PREFIXES = ("PYTHON", "LC_", "LANG", "OPENBLAS_", "OMP_", "MKL_", "NUMPY_")
_MAX_MSG = 1 << 20


def _startup_env(env) -> dict:
    return {k: v for k, v in env.items() if k.startswith(_STARTUP_PREFIXES)}


# ---------------------------------------------------------------------------------------------
# The zygote (runs as `python tests/forkserver.py FD`)


def _exit_code_of(exc: SystemExit) -> int:
    code = exc.code
    if code is None:
        return 0
    if isinstance(code, int):
        return code & 0xFF
    print(code, file=sys.stderr)  # as the interpreter does with sys.exit("message")
    return 1


def _become(req: dict, fds: list[int], close: list) -> None:
    """In the forked child: become `python -m req["module"] *req["argv"]`. Never returns."""
    code = 1
    interrupted = False
    try:
        signal.set_wakeup_fd(-1)
        for sig in signal.valid_signals():
            if sig in (signal.SIGKILL, signal.SIGSTOP):
                continue
            # a fresh interpreter: SIGINT raises KeyboardInterrupt, SIGPIPE and SIGXFSZ ignored, the rest default
            handler = (signal.default_int_handler if sig == signal.SIGINT
                       else signal.SIG_IGN if sig in (signal.SIGPIPE, signal.SIGXFSZ) else signal.SIG_DFL)
            try:
                signal.signal(sig, handler)
            except (OSError, ValueError):
                pass
        for obj in close:
            obj.close()
        for target, fd in enumerate(fds):
            os.dup2(fd, target)
        for fd in set(fds):
            if fd > 2:
                os.close(fd)
        os.closerange(3, os.sysconf("SC_OPEN_MAX") if hasattr(os, "sysconf") else 1024)
        os.chdir(req["cwd"])
        os.environ.clear()
        os.environ.update(req["env"])
        time.tzset()
        sys.path[0] = req["cwd"]  # as `python -m` puts the working directory first
        sys.argv = [req["module"], *req["argv"]]  # run_module sets argv[0] to the module's file
        sys.orig_argv = [sys.executable, "-m", req["module"], *req["argv"]]
        site = sys.modules.get("sitecustomize")
        if site is not None and os.path.basename(os.path.dirname(getattr(site, "__file__", "") or "")) == "cpu_site":
            import importlib

            importlib.reload(site)  # tests/cpu_site: this process counts itself, as a started one would
        import runpy

        # as `python -m` runs it: the module itself not imported yet (what it imports is, and that
        # is the saving), so runpy runs it as __main__ with no "found in sys.modules" warning
        sys.modules.pop(req["module"], None)
        try:
            runpy.run_module(req["module"], run_name="__main__", alter_sys=True)
            code = 0
        except SystemExit as exc:
            code = _exit_code_of(exc)
        except BaseException as exc:
            import traceback

            traceback.print_exc()  # as the interpreter does, KeyboardInterrupt too
            interrupted = isinstance(exc, KeyboardInterrupt)
            code = 1
        try:
            # what the interpreter does on its way out: atexit (logging's flush among them), then stdio
            atexit._run_exitfuncs()
        finally:
            for f in (sys.stdout, sys.stderr):
                try:
                    f.flush()
                except Exception:
                    pass
        if interrupted:  # an uncaught KeyboardInterrupt ends Python by SIGINT, so its parent sees -2
            signal.signal(signal.SIGINT, signal.SIG_DFL)
            os.kill(os.getpid(), signal.SIGINT)
            code = 128 + signal.SIGINT
    finally:
        os._exit(code)


def _send(sock: socket.socket, msg: dict) -> None:
    sock.send(json.dumps(msg).encode())


def _zygote(fd: int) -> int:
    sock = socket.socket(fileno=fd)
    parent = os.getppid()
    sys.path[0] = os.getcwd()
    import importlib

    for name in PRELOAD:
        try:
            importlib.import_module(name)
        except ImportError:
            pass  # an optional one (uvloop): the child imports it, or not, as it would have
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_r, False)
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)
    signal.signal(signal.SIGCHLD, lambda *_: None)  # the wakeup fd is written: reap in the loop
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # ^C in the terminal is the worker's to handle
    children: set[int] = set()
    _send(sock, {"ready": os.getpid()})
    try:
        while True:
            ready, _, _ = select.select([sock, wake_r], [], [], 1.0)
            if os.getppid() != parent:
                return 0  # the worker died without closing its end
            if wake_r in ready:
                try:
                    while os.read(wake_r, 512):
                        pass
                except BlockingIOError:
                    pass
            while children:
                try:
                    pid, status, ru = os.wait4(-1, os.WNOHANG)
                except ChildProcessError:
                    children.clear()
                    break
                if pid == 0:
                    break
                children.discard(pid)
                me = os.times()
                _send(sock, {"exit": pid, "code": os.waitstatus_to_exitcode(status),
                             "cpu_s": ru.ru_utime + ru.ru_stime, "zygote_cpu_s": me.user + me.system})
            if sock in ready:
                data, fds, _, _ = socket.recv_fds(sock, _MAX_MSG, 3)
                if not data:
                    return 0
                req = json.loads(data)
                for f in (sys.stdout, sys.stderr):
                    f.flush()
                try:
                    pid = os.fork()
                except OSError as exc:
                    for f in fds:
                        os.close(f)
                    _send(sock, {"id": req["id"], "error": str(exc)})
                    continue
                if pid == 0:
                    _become(req, fds, [sock])  # the wakeup pipe goes with the other fds
                children.add(pid)
                for f in fds:
                    os.close(f)
                _send(sock, {"id": req["id"], "pid": pid})
    except OSError:
        return 0  # the worker's end is gone
    finally:
        for pid in children:  # a daemon the worker never stopped does not outlive it
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass
        for pid in children:
            try:
                os.waitpid(pid, 0)
            except OSError:
                pass


# ---------------------------------------------------------------------------------------------
# The worker's side


class ForkServerGone(RuntimeError):
    pass


class ForkServer:
    """One zygote and the socket to it; thread-safe (a reader thread collects its reports)."""

    def __init__(self) -> None:
        self._base = _startup_env(os.environ)
        self.owner = os.getpid()  # a process forked from the worker (multiprocessing) does not own it
        mine, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        env = dict(os.environ)
        env.setdefault("OPENBLAS_NUM_THREADS", "1")  # no BLAS thread alive at fork
        self._stderr = tempfile.TemporaryFile()
        with theirs:
            self._proc = subprocess.Popen([sys.executable, os.path.abspath(__file__), str(theirs.fileno())],
                                          pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL,
                                          stdout=subprocess.DEVNULL, stderr=self._stderr, env=env)
        self._sock = mine
        self._cond = threading.Condition()
        self._replies: dict[int, dict] = {}
        self._exits: dict[int, tuple[int, float]] = {}
        self._next_id = 0
        self._gone = False
        self.cpu_s = 0.0  # the children's reported CPU
        self.zygote_cpu_s = 0.0  # the zygote's own, as last reported
        self.started = 0
        self._spawned: set[int] = set()
        self._send_lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, name="forkserver-reader", daemon=True)
        self._reader.start()

    def compatible(self, env) -> bool:
        return _startup_env(env) == self._base

    def _read(self) -> None:
        try:
            while True:
                data = self._sock.recv(_MAX_MSG)
                if not data:
                    break
                msg = json.loads(data)
                with self._cond:
                    if "exit" in msg:
                        self._exits[msg["exit"]] = (msg["code"], msg["cpu_s"])
                        self.cpu_s += msg["cpu_s"]
                        self.zygote_cpu_s = msg["zygote_cpu_s"]
                    elif "id" in msg:
                        self._replies[msg["id"]] = msg
                    self._cond.notify_all()
        except OSError:
            pass
        finally:
            with self._cond:
                self._gone = True
                self._cond.notify_all()

    def _why_gone(self) -> str:
        self._stderr.seek(0)
        return self._stderr.read().decode(errors="replace").strip()[-2000:] or "no output"

    def spawn(self, module: str, argv: list[str], *, stdin: int, stdout: int, stderr: int, env: dict,
              cwd: str | None = None) -> "ForkedProcess":
        with self._cond:
            if self._gone:
                raise ForkServerGone(f"the fork server exited: {self._why_gone()}")
            self._next_id += 1
            rid = self._next_id
        req = {"id": rid, "module": module, "argv": list(argv), "env": dict(env), "cwd": cwd or os.getcwd()}
        with self._send_lock:
            socket.send_fds(self._sock, [json.dumps(req).encode()], [stdin, stdout, stderr])
        with self._cond:
            while rid not in self._replies and not self._gone:
                self._cond.wait()
            reply = self._replies.pop(rid, None)
        if reply is None:
            raise ForkServerGone(f"the fork server exited: {self._why_gone()}")
        if "error" in reply:
            raise OSError(f"fork server: {reply['error']}")
        self.started += 1
        with self._cond:
            self._spawned.add(reply["pid"])
        return ForkedProcess(self, reply["pid"], [sys.executable, "-m", module, *argv])

    def live(self) -> set[int]:
        """The daemons forked for this process that have not exited (yet reported)."""
        with self._cond:
            return self._spawned - set(self._exits)

    def _status(self, pid: int, timeout: float | None) -> int | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while pid not in self._exits:
                if self._gone:
                    raise ForkServerGone(f"the fork server exited before process {pid} did")
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return None
                self._cond.wait(left)
            return self._exits[pid][0]

    def close(self, timeout_s: float = 10.0) -> None:
        """End the zygote (it kills any child left) and wait for it."""
        try:
            self._sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self._sock.close()
        try:
            self._proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        self._reader.join(timeout_s)
        self._stderr.close()

    @property
    def pid(self) -> int:
        return self._proc.pid


class ForkedProcess:
    """What DaemonSet and the tests use of a :class:`subprocess.Popen`, for a forked daemon."""

    def __init__(self, server: ForkServer, pid: int, args: list[str]) -> None:
        self._server, self.pid, self.args = server, pid, args
        self.returncode: int | None = None
        self.stdin = self.stdout = self.stderr = None

    def poll(self) -> int | None:
        if self.returncode is None:
            self.returncode = self._server._status(self.pid, 0)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        if self.returncode is None:
            code = self._server._status(self.pid, timeout)
            if code is None:
                raise subprocess.TimeoutExpired(self.args, timeout)
            self.returncode = code
        return self.returncode

    def send_signal(self, sig: int) -> None:
        # as Popen: nothing once it is known to have exited (the zygote reaps, so the pid is free then)
        if self.poll() is None:
            try:
                os.kill(self.pid, sig)
            except ProcessLookupError:
                pass

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)

    def __repr__(self) -> str:
        return f"<ForkedProcess: returncode: {self.returncode} args: {self.args!r}>"


_server: list[ForkServer] = []
_closed_cpu = [0.0, 0]
_lock = threading.Lock()


def _get() -> ForkServer:
    with _lock:
        if _server and _server[0].owner != os.getpid():
            _server.clear()  # forked from the worker: start a zygote of its own
        if not _server or _server[0]._gone:
            if _server:
                _retire(_server.pop())
            _server.append(ForkServer())
        return _server[0]


def _retire(server: ForkServer) -> None:
    if server.owner != os.getpid():
        return
    server.close()
    _closed_cpu[0] += server.cpu_s + server.zygote_cpu_s
    _closed_cpu[1] += server.started


def spawn_daemon(module: str, args: list[str], *, log, env: dict):
    """ris_testbed.procs' hook: the daemon forked from the zygote, or Popen'd where it cannot be."""
    if os.name != "posix" or not hasattr(socket, "send_fds"):
        return _popen(module, args, log=log, env=env)
    server = _get()
    if not server.compatible(env):
        return _popen(module, args, log=log, env=env)
    with open(os.devnull, "rb") as null:
        return server.spawn(module, args, stdin=null.fileno(), stdout=log.fileno(), stderr=log.fileno(), env=env)


def _popen(module, args, *, log, env):
    from ris_testbed import procs

    return procs.popen_daemon(module, args, log=log, env=env)


def shutdown() -> None:
    """End this process's zygote, if it started one (the session's end; atexit too)."""
    with _lock:
        while _server:
            _retire(_server.pop())


atexit.register(shutdown)


def children_in_place() -> tuple[set[int], set[int]]:
    """(the zygotes, the live daemons they forked for this process): a test that checks a command
    left no child behind counts the daemons as its children and the zygote as none."""
    with _lock:
        mine = [s for s in _server if s.owner == os.getpid()]
        return {s.pid for s in mine}, set().union(*(s.live() for s in mine))


def forked_cpu_s() -> float:
    """CPU of the forked daemons that have exited, and of their zygotes (tests/cpu_profile.py)."""
    with _lock:
        return _closed_cpu[0] + sum(s.cpu_s + s.zygote_cpu_s for s in _server)


def forked_count() -> int:
    with _lock:
        return _closed_cpu[1] + sum(s.started for s in _server)


if __name__ == "__main__":
    sys.exit(_zygote(int(sys.argv[1])))
