"""``run.json`` for a ``simulate`` run: the same record a ue-agent run has, for a sweep.

A simulate run sweeps every (algorithm, threshold) of ``experiment`` in one directory, so its
manifest lists them (``algorithms``, ``thresholds_dbm``) instead of the ue-agent's one
``algorithm`` and ``threshold_dbm``; its ``run_hash`` is over the same result keys
(ris_core/records/rundir.py) with the whole ``experiment`` section as the run's part. Status, start and
end, version, git commit and note are as for every run, so ``ris-testbed runs`` lists both alike.
The directory is locked for the run (ris_core/records/rundir.py): a simulate on the ``--out`` of a running
ue-agent stops with one line instead of writing over its records.
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import json
import socket
from collections.abc import Mapping
from pathlib import Path

from ris_core.records.provenance import git_state
from ris_core.records.rundir import MANIFEST, RunDir, Status, _now, project_version, result_keys
from ris_core.records.results import write_json_atomic

__all__ = ["sweep_record", "sweep_hash"]

KIND = "simulate"


def sweep_hash(cfg: Mapping, algorithms: list[str]) -> tuple[str, dict]:
    """(SHA-256 hex, keys) of what a sweep's rows depend on."""
    thresholds = [float(t) for t in cfg["experiment"]["thresholds_dbm"]]
    keys = result_keys(cfg, thresholds[0] if thresholds else 0.0, ",".join(algorithms))
    experiment = {k: v for k, v in copy.deepcopy(dict(cfg.get("experiment", {}))).items()}
    keys["run"] = {"algorithms": list(algorithms), "experiment": experiment}
    text = json.dumps(keys, sort_keys=True, separators=(",", ":"), allow_nan=False, default=str)
    return hashlib.sha256(text.encode()).hexdigest(), keys


@contextlib.contextmanager
def sweep_record(out: Path, cfg: Mapping, algorithms: list[str], *, note: str | None = None):
    """Hold ``out`` and its ``run.json`` for the block: running, then complete, or interrupted
    when the block raises (Ctrl-C, a full disk); the exception goes on."""
    with RunDir(out):
        digest, keys = sweep_hash(cfg, algorithms)
        manifest = {
            "kind": KIND,
            "run_hash": digest,
            "status": Status.RUNNING,
            "algorithms": list(algorithms),
            "thresholds_dbm": [float(t) for t in cfg["experiment"]["thresholds_dbm"]],
            "version": project_version(),
            "host": socket.gethostname(),
            "git": git_state(),
            "note": note,
            "started": _now(),
            "ended": None,
            "config_source": str(cfg.get("_source", "<config>")),
            "result_keys": keys,
            "config": {k: v for k, v in cfg.items() if not str(k).startswith("_")},
        }
        path = Path(out) / MANIFEST
        write_json_atomic(path, manifest)
        try:
            yield manifest
        except BaseException as exc:
            # what stopped it, in one line (a config error found by the run, Ctrl-C, a full disk)
            why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            with contextlib.suppress(Exception):  # best effort: the disk may be what failed
                write_json_atomic(path, manifest | {"status": Status.INTERRUPTED, "ended": _now(), "error": why})
            raise
        write_json_atomic(path, manifest | {"status": Status.COMPLETE, "ended": _now()})
