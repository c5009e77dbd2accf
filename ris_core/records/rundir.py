"""A run directory is a record: its manifest, its owner, and whether a new process may continue it.

Each ``--out`` of the ue-agent holds ``run.json``: the effective configuration, :func:`run_hash`
over the keys that change what the run measures, the threshold, the algorithm, the seeds, the
project's version, start and end times, the host, a status (running / complete / interrupted /
failed) and an ``events`` list (a peer that restarted mid-scan, the signal that stopped it).
``complete`` means every position (a continuous scan: the whole path) is recorded; a scan that
records nothing is never complete.
A process resumes a run only when its hash is the one recorded; anything else is refused with one
line that says what differs and how to start a new run (``--fresh`` moves the old run aside into a
sibling directory; nothing is ever deleted). A directory holding result files but no ``run.json``
(written before manifests existed) cannot be proven to match, so it is refused the same way.

One process owns a run directory at a time: :class:`RunDir` takes an exclusive ``fcntl.flock`` on
``<out>/.lock`` before it reads or writes anything else there, and holds it until it closes. The
OS drops the lock when the process dies, so a crash never leaves a directory locked.

The hash deliberately leaves out addresses, ports, timeouts, logging, event loop, cache paths and
key files: a demo on fresh free ports, or a daemon moved to another host, is the same experiment
and may resume. Campaigns key their points with the same :func:`run_hash`.
"""

from __future__ import annotations

import copy
import datetime as _dt
import errno
import fcntl
import hashlib
import json
import os
import socket
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ris_core.errors import ConfigError
from ris_core.records.provenance import git_state
from ris_core.records.results import write_json_atomic

__all__ = ["run_hash", "run_id", "result_keys", "experiment_digests", "experiment_mismatch", "RunDir", "RunDirError", "MANIFEST", "LOCK", "RECORD_FILES", "RUN_FILES",
           "project_version", "Status", "read_status", "differences"]

MANIFEST = "run.json"
LOCK = ".lock"
# Files whose presence makes a directory a run (a directory with only logs or a lock is empty).
RECORD_FILES = ("results.csv", "trace.csv", "timeline.csv", "summary.json", "kept.json", "kept.csv", MANIFEST)
# What a daemon's --fresh moves aside: the files it writes. Logs and configs that the processes
# around it (demo, bench) have open in the same directory stay where they are.
RUN_FILES = (*RECORD_FILES, "config.yaml")


class Status:
    RUNNING = "running"
    COMPLETE = "complete"
    INTERRUPTED = "interrupted"
    FAILED = "failed"  # ended without recording the scan (e.g. peers running another config)


class RunDirError(ConfigError):
    """The run directory cannot be used as asked (owned by another process, another run in it,
    a malformed record). A usage error: exit status 2, one line."""


# Keys that never change a measured value: where daemons listen, how long they wait, where
# caches and keys live. Everything else in these sections is part of the experiment.
_IGNORED = {
    "controller": ("state_file", "ue_timeout_s"),
    "controller.codebook": ("cache_dir", "disk_cache"),
}
_SECTIONS = ("scenario", "scan", "controller", "sounder", "drivers")


# A continuous scan's rows also depend on the emulator's timings and clock, and on the keys of
# the continuous mode; a stop-and-go scan's do not, so its hash is what it was before them.
_MOBILITY_SCAN_KEYS = ("mode", "speed_m_s", "trajectory_file", "hold_period_s", "trigger_margin_db")


def result_keys(cfg: Mapping, threshold_dbm: float, algorithm: str) -> dict:
    """The part of ``cfg`` (plus the run's threshold and algorithm) that determines its rows."""
    keep = {k: copy.deepcopy(cfg[k]) for k in _SECTIONS if k in cfg}
    if cfg.get("scan", {}).get("mode", "stop_and_go") == "continuous":
        keep["emulator"] = copy.deepcopy(cfg.get("emulator", {}))
    elif "scan" in keep:
        for name in _MOBILITY_SCAN_KEYS:
            keep["scan"].pop(name, None)
    for dotted, names in _IGNORED.items():
        node = keep
        for part in dotted.split("."):
            node = node.get(part, {})
        for name in names:
            node.pop(name, None)
    # A driver's type decides what is measured (emulator or hardware); its arguments are serial
    # ports, URLs and timeouts of this host.
    keep["drivers"] = {kind: spec.get("type") for kind, spec in cfg.get("drivers", {}).items()}
    keep["run"] = {"threshold_dbm": float(threshold_dbm), "algorithm": str(algorithm)}
    if cfg.get("ues"):
        # several UEs (issue 30): their paths, speeds, thresholds and noise make the rows, not where
        # their agents listen; a config without `ues:` hashes as before
        keep["ues"] = [{k: v for k, v in ue.items() if k not in ("host", "port")} for ue in cfg["ues"]]
    return keep


def run_hash(cfg: Mapping, threshold_dbm: float, algorithm: str) -> str:
    """SHA-256 (hex) of :func:`result_keys`: equal exactly when two runs measure the same thing."""
    text = json.dumps(result_keys(cfg, threshold_dbm, algorithm), sort_keys=True, separators=(",", ":"),
                      allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def _digest(value: Any) -> int:
    text = json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "big") or 1  # 0 means "not given"


def experiment_digests(cfg: Mapping) -> tuple[int, ...]:
    """StartRun's digest of each section in ``EXPERIMENT_SECTIONS`` (docs/protocol.md §4.8a), from
    the same keys as :func:`run_hash`: the controller compares scenario and controller, the
    emulator scenario, scan, sounder and emulator. A stop-and-go scan's rows depend on neither
    daemon's scan keys (positions travel in each Move) nor on the emulator's durations, so there
    the scan's digest is of its mode only and the emulator's is 0 (not compared)."""
    from ris_core.net.protocol import EXPERIMENT_SECTIONS

    keys = result_keys(cfg, 0.0, "")
    continuous = cfg.get("scan", {}).get("mode", "stop_and_go") == "continuous"
    if not continuous:
        keys["scan"] = {"mode": cfg.get("scan", {}).get("mode", "stop_and_go")}
    if "ues" in keys:
        # several UEs (issue 30): the UEs' paths, thresholds and seeds are what the emulator's lanes
        # and the controller's sharing serve, so a ue-agent whose list differs is refused by both
        # (without ues: the digests are today's)
        keys["scan"] = {"scan": keys["scan"], "ues": keys["ues"]}
        keys["controller"] = {"controller": keys["controller"], "ues": keys["ues"]}
    return tuple(_digest(keys[s]) if s in keys else 0 for s in EXPERIMENT_SECTIONS)


def experiment_mismatch(mine: tuple[int, ...], theirs: tuple[int, ...], sections: tuple[str, ...]) -> list[str]:
    """The sections (of those this daemon depends on) where a StartRun's digests differ from ours."""
    from ris_core.net.protocol import EXPERIMENT_SECTIONS

    return [s for s, a, b in zip(EXPERIMENT_SECTIONS, mine, theirs) if s in sections and a and b and a != b]


def _flat(node: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(node, Mapping):
        out = {}
        for k, v in node.items():
            out.update(_flat(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: node}


def run_id(run_hash_hex: str) -> int:
    """The run's 64-bit identity on the wire (StartRun): the first 16 hex digits of its hash."""
    return int(run_hash_hex[:16], 16)


def differences(old: Mapping, new: Mapping) -> list[str]:
    """Dotted keys whose values differ, as ``key recorded -> now`` (``run.`` prefix dropped)."""
    a, b = _flat(old), _flat(new)
    out = []
    for key in sorted(set(a) | set(b), key=lambda k: (not k.startswith("run."), k)):
        if a.get(key, "<unset>") != b.get(key, "<unset>"):
            name = key.removeprefix("run.")
            out.append(f"{name} {json.dumps(a.get(key, '<unset>'))} -> {json.dumps(b.get(key, '<unset>'))}")
    return out


def project_version() -> str:
    try:
        from importlib.metadata import version

        return version("ris-testbed")
    except Exception:  # not installed (a source checkout on sys.path)
        return "unknown"


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _seeds(cfg: Mapping) -> dict:
    return {
        "impairments": cfg["scenario"]["impairments"]["seed"],
        "controller": cfg["controller"]["seed"],
        "sounder": cfg["sounder"]["seed"],
        "experiment": cfg["experiment"]["seed"],
    }


class RunDir:
    """The run directory of one process: locked on :meth:`open`, released on :meth:`close`."""

    def __init__(self, out: str | Path) -> None:
        self.path = Path(out)
        self._lock_fd: int | None = None
        self.manifest: dict | None = None  # written (commit); finish() updates only this one
        self.pending: dict | None = None  # decided, not yet written
        self.moved_to: Path | None = None
        self.note: str | None = None  # the user's words for run.json (--note); a resume without one keeps its own

    # --- ownership ---------------------------------------------------------------------------------

    def lock(self, *, claim: bool = True) -> "RunDir":
        """Create the directory if needed and take its lock; a second owner is refused.

        ``claim=False`` leaves ``.lock``'s text (the owner's pid, for a second process's message)
        as it is until :meth:`commit`, so a resume refused in between changes no byte there."""
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise RunDirError(f"{self.path}: cannot create the run directory: {exc.strerror}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            owner = ""
            try:
                owner = os.pread(fd, 64, 0).decode(errors="replace").strip()
            except OSError:
                pass
            os.close(fd)
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                who = f" (pid {owner})" if owner.isdigit() else ""
                raise RunDirError(f"{self.path}: another process{who} is writing this run directory; "
                                  "stop it or use another --out") from None
            raise RunDirError(f"{self.path}: cannot lock {LOCK}: {exc.strerror}") from None
        self._lock_fd = fd
        if claim:
            self._claim()
        return self

    def _claim(self) -> None:
        try:  # who owns it, for the message a second process prints (best effort)
            os.ftruncate(self._lock_fd, 0)
            os.pwrite(self._lock_fd, f"{os.getpid()}\n".encode(), 0)
        except OSError:
            pass

    def close(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # releases the flock
            self._lock_fd = None

    def __enter__(self) -> "RunDir":
        return self.lock()

    def __exit__(self, *exc) -> None:
        self.close()

    # --- what is there -----------------------------------------------------------------------------

    def holds_run(self) -> bool:
        return any((self.path / name).exists() for name in RECORD_FILES)

    def read_manifest(self) -> dict | None:
        p = self.path / MANIFEST
        if not p.exists():
            return None
        try:
            doc = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise RunDirError(f"{p}: unreadable manifest ({exc}); use --fresh to move this run aside") from None
        if not isinstance(doc, dict) or not isinstance(doc.get("run_hash"), str):
            raise RunDirError(f"{p}: not a run manifest; use --fresh to move this run aside")
        return doc

    def move_aside(self, names: tuple[str, ...] | None = None) -> Path:
        """Move ``names`` (default: every entry but the lock) into a new sibling directory
        ``<name>.<start time>`` (``-2``, ``-3`` ... if that exists). Nothing is deleted."""
        manifest = None
        try:
            manifest = self.read_manifest()
        except RunDirError:
            pass
        stamp = (manifest or {}).get("started") or _now()
        stamp = "".join(c for c in stamp if c.isalnum())[:15] or "previous"
        target = self.path.with_name(f"{self.path.name}.{stamp}")
        n = 1
        while target.exists():
            n += 1
            target = self.path.with_name(f"{self.path.name}.{stamp}-{n}")
        try:
            target.mkdir()
            for entry in sorted(self.path.iterdir()):
                if entry.name != LOCK and (names is None or entry.name in names):
                    entry.rename(target / entry.name)
        except OSError as exc:
            raise RunDirError(f"{self.path}: cannot move the previous run to {target}: {exc.strerror}") from None
        self.moved_to = target
        return target

    # --- the decision ------------------------------------------------------------------------------

    def begin(self, cfg: Mapping, threshold_dbm: float, algorithm: str, *, fresh: bool,
              fresh_flag: str = "--fresh", extra: Mapping | None = None) -> bool:
        """:meth:`decide`, then :meth:`commit` at once (nothing to check in the records first)."""
        resume = self.decide(cfg, threshold_dbm, algorithm, fresh=fresh, fresh_flag=fresh_flag, extra=extra)
        self.commit()
        return resume

    def decide(self, cfg: Mapping, threshold_dbm: float, algorithm: str, *, fresh: bool,
               fresh_flag: str = "--fresh", extra: Mapping | None = None) -> bool:
        """Decide whether this process resumes the run in the directory, writing nothing there
        (but for ``fresh``, which moves what is there aside): the manifest waits in ``pending``
        for :meth:`commit`, so a resume the records then refuse leaves ``run.json`` as it was.

        Returns True to resume (same hash), False for a new run (nothing there, or ``fresh``).
        Raises :class:`RunDirError` for another run's directory. Call with the lock held."""
        assert self._lock_fd is not None, "lock() first"
        digest = run_hash(cfg, threshold_dbm, algorithm)
        keys = result_keys(cfg, threshold_dbm, algorithm)
        old = self.read_manifest() if not fresh else None
        resume = False
        if fresh:
            if self.holds_run():
                self.move_aside(RUN_FILES)
        elif old is not None:
            if old["run_hash"] != digest:
                diff = differences(old.get("result_keys", {}), keys) or ["the recorded run's hash"]
                shown = "; ".join(diff[:3]) + (f"; and {len(diff) - 3} more" if len(diff) > 3 else "")
                raise RunDirError(f"{self.path} holds another run ({shown}); use another --out, or "
                                  f"{fresh_flag} to move that run aside and start a new one")
            resume = True
        elif self.holds_run():
            raise RunDirError(f"{self.path} holds results without a {MANIFEST} (from an older version), so "
                              f"they cannot be resumed safely; use another --out, or {fresh_flag} to move "
                              "them aside and start a new one")
        now = _now()
        manifest = {
            "run_hash": digest,
            "status": Status.RUNNING,
            "threshold_dbm": float(threshold_dbm),
            "algorithm": algorithm,
            "seeds": _seeds(cfg),
            "version": project_version(),
            "host": socket.gethostname(),
            "git": git_state(),  # the commit of the code that measured (None: not a git checkout)
            "note": self.note if self.note is not None else (old.get("note") if resume else None),
            "started": old["started"] if resume and old.get("started") else now,
            "resumed": ([*old.get("resumed", []), now] if resume else []),
            # what happened to the run besides its records: a peer that restarted mid-scan, a stop
            # by a signal (add_event); a resumed run keeps its earlier ones
            "events": ([*old.get("events", [])] if resume and isinstance(old.get("events"), list) else []),
            "ended": None,
            "config_source": str(cfg.get("_source", "<config>")),
            "result_keys": keys,
            "config": {k: v for k, v in cfg.items() if not str(k).startswith("_")},
            **(extra or {}),
        }
        self.pending = manifest
        return resume

    def commit(self) -> None:
        """Write the manifest :meth:`decide` prepared: from here on the run is this process's."""
        assert self.pending is not None, "decide() first"
        self.manifest, self.pending = self.pending, None
        self._claim()
        self.write_manifest()

    def write_manifest(self) -> None:
        write_json_atomic(self.path / MANIFEST, self.manifest)

    def add_event(self, event: str, **fields) -> dict:
        """Record one event of the run in ``run.json`` at once (``{"t": ..., "event": ..., **fields}``):
        rare things an operator must see afterwards (a peer restarted mid-scan), so one atomic
        rewrite of the manifest each is cheap. Returns the event."""
        entry = {"t": _now(), "event": event, **fields}
        if self.manifest is not None:
            self.manifest.setdefault("events", []).append(entry)
            self.write_manifest()
        return entry

    def finish(self, status: str, **fields) -> None:
        """Record how the run ended (``complete`` or ``interrupted``) and when."""
        if self.manifest is None:
            return
        self.manifest.update(status=status, ended=_now(), **fields)
        self.write_manifest()


def read_status(out: str | Path) -> dict | None:
    """The manifest of ``out`` without taking its lock (for operators and ``demo``); None if none."""
    try:
        return RunDir(out).read_manifest()
    except RunDirError:
        return None

