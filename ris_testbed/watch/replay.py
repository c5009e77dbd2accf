"""A finished (or interrupted) run directory as the live view would have seen it.

The ue-agent's record (ris_core/records/rundir.py): ``run.json`` (configuration, threshold, algorithm,
status), ``results.csv`` (one row per recorded position, in scan order), ``trace.csv`` (each trial's
bit and powers), ``kept.csv`` (the kept configuration wherever it changed) and ``kept.json`` (the
last one). They are fed to a :class:`WatchState` as the telemetry events they stand for, in the
order they happened; the power plot's abscissa is then the event's number, not a time (the record
has no clock). A directory without ``kept.csv`` (older runs) shows its ``kept.json`` as the last
configuration.

A continuous scan's directory (``scan.mode: continuous``) has ``timeline.csv`` instead: each row
becomes the ``sample`` event it was (at its scan time, where the UE was), each trial row also a
trial whose bit is recomputed as the UE decided it (worse than the reference: the adaptation's
trigger measurement, then the last kept trial's), so the page shows the path, the power along it
and the UE where the scan ended.
"""

from __future__ import annotations

import math
from pathlib import Path

from ris_core.config import validate_config
from ris_core.errors import ConfigError
from ris_core.records.results import read_rows
from ris_core.model.mobility import is_continuous
from ris_core.records.rundir import MANIFEST
from ris_core.userfile import load_user_json, load_user_yaml
from ris_core.model.scan import scan_positions
from ris_core.model.signal_model import layout_from_config
from ris_core.net.telemetry import encode_states

from .state import WatchState

__all__ = ["load_run", "run_config"]


def run_config(run_dir: Path) -> dict:
    """The configuration the run was made with (``run.json``, else ``config.yaml``)."""
    manifest = run_dir / MANIFEST
    doc = None
    try:
        if manifest.exists():
            doc = load_user_json(manifest, "run record").get("config")
        if doc is None and (run_dir / "config.yaml").exists():
            doc = load_user_yaml(run_dir / "config.yaml", "run's config file")
    except (OSError, ValueError, AttributeError) as exc:  # AttributeError: run.json is not an object
        raise ConfigError(f"{run_dir}: cannot read the run's configuration: {exc}") from None
    if doc is None:
        raise ConfigError(f"{run_dir}: not a run directory (no {MANIFEST} or config.yaml)")
    cfg = validate_config(doc, str(run_dir / "config.yaml"))
    return cfg


def _float(text: str | None) -> float:
    try:
        return float(text) if text not in (None, "") else math.nan
    except ValueError:
        return math.nan


def load_run(run_dir: str | Path) -> tuple[WatchState, dict]:
    """(the state after the run's last recorded event, the run's configuration)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ConfigError(f"{run_dir}: no such run directory")
    cfg = run_config(run_dir)
    manifest = {}
    try:
        manifest = load_user_json(run_dir / MANIFEST, "run record")
    except ConfigError:
        pass
    layout = layout_from_config(cfg)
    positions = scan_positions(cfg)
    threshold = manifest.get("threshold_dbm", cfg["experiment"]["thresholds_dbm"][0])
    strategy = manifest.get("algorithm", cfg["controller"]["algorithm"])
    if is_continuous(cfg):
        state = _load_timeline(run_dir, cfg, manifest, strategy, float(threshold))
        _identify(state, run_dir, manifest, strategy)
        return state, cfg
    state = WatchState(layout.num_elements, len(positions), threshold_dbm=threshold, mode="replay",
                       history=1_000_000)
    _identify(state, run_dir, manifest, strategy)

    def ours(row: dict) -> bool:
        return row.get("strategy") == strategy and math.isclose(_float(row.get("threshold_dbm")), float(threshold))

    try:
        results = [r for r in read_rows(run_dir / "results.csv") if ours(r)] if (run_dir / "results.csv").exists() else []
        trace = [r for r in read_rows(run_dir / "trace.csv") if ours(r)] if (run_dir / "trace.csv").exists() else []
        kept_rows = read_rows(run_dir / "kept.csv") if (run_dir / "kept.csv").exists() else []
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{run_dir}: cannot read the run: {exc}") from None
    trials_at: dict[int, list[dict]] = {}
    for r in trace:
        try:
            trials_at.setdefault(int(r["position_index"]), []).append(r)
        except (KeyError, ValueError):
            continue  # a malformed row: the plot and the record tools name it, the view skips it
    kept_at: dict[int, str] = {}
    for r in kept_rows:
        try:
            kept_at[int(r["position_index"])] = r["kept"]
        except (KeyError, ValueError):
            continue
    x = 0
    for i, row in enumerate(results[: len(positions)]):
        for t in trials_at.get(i, []):
            x += 1
            state.event(["trial", i, int(t["trial"]), t["candidate"], int(t["worse"] == "1"),
                         _float(t["measured_dbm"]), _float(t["reference_dbm"])], x)
        if i in kept_at:
            try:
                state.event(["kept", i, kept_at[i]], x)
            except ValueError:
                pass
        x += 1
        measured = _float(row.get("measured_dbm"))
        state.event(["position", i, measured, _float(row.get("power_dbm")), int(_float(row.get("trials")) or 0)], x)
    if not kept_at:
        try:
            doc = load_user_json(run_dir / "kept.json", "kept configuration")
            state.event(["kept", int(doc["after_position"]), encode_states(doc["kept"])], x)
        except (ConfigError, ValueError, KeyError, TypeError):
            pass
    state.trial = 0
    state.step = str(manifest.get("status", "unknown"))
    state.phase = "idle"
    state.adaptations = sum(1 for i in range(len(results)) if trials_at.get(i))
    state.finish()
    return state, cfg


def _identify(state: WatchState, run_dir: Path, manifest: dict, strategy) -> None:
    """The run's identity as the live view would have had it from the ue-agent."""
    digest = manifest.get("run_hash")
    ok = isinstance(digest, str) and 0 < len(digest) <= 64 and not digest.strip("0123456789abcdef")
    state.run |= {"run_hash": digest if ok else None, "out_dir": str(run_dir), "algorithm": str(strategy)}


def _load_timeline(run_dir: Path, cfg: dict, manifest: dict, strategy: str, threshold: float) -> WatchState:
    from .server import new_state

    state = new_state(cfg, mode="replay", history=1_000_000)
    state.threshold_dbm = threshold
    path = run_dir / "timeline.csv"
    try:
        rows = read_rows(path) if path.exists() else []
        rows = [r for r in rows if r.get("strategy") == strategy
                and math.isclose(_float(r.get("threshold_dbm")), threshold)]
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{run_dir}: cannot read the run: {exc}") from None
    kept = []  # (t_s, states): kept.csv of a continuous run, by scan time
    try:
        for r in (read_rows(run_dir / "kept.csv") if (run_dir / "kept.csv").exists() else []):
            t_kept = _float(r.get("t_s"))
            if t_kept == t_kept and r.get("kept"):
                kept.append((t_kept, r["kept"]))
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{run_dir}: cannot read the run: {exc}") from None
    hold_s = float(cfg["scan"]["hold_period_s"])
    reference = math.nan
    samples = adaptations = 0
    for r in rows:
        t_s, measured = _float(r.get("t_s")), _float(r.get("measured_dbm"))
        if t_s != t_s:
            continue  # a malformed row: the plot and the record tools name it, the view skips it
        phase = r.get("phase", "")
        try:
            trial = int(r.get("trial") or 0)
        except ValueError:
            continue
        tick = int(t_s // hold_s) if hold_s > 0 else 0
        state.event(["sample", tick, t_s, _float(r.get("x_m")), _float(r.get("y_m")), phase, trial, measured,
                     _float(r.get("power_dbm"))], t_s)
        samples += 1
        state.position_index = tick
        if phase == "trial":
            adaptations += trial == 1
            worse = measured < reference
            state.event(["trial", tick, trial, "", int(worse), measured, reference, t_s], t_s)
            if not worse:
                reference = measured
        else:
            reference = measured  # a hold measurement: the reference of the adaptation it may trigger
        while kept and kept[0][0] <= t_s:  # kept from the last measurement before the adaptation ended
            try:
                state.event(["kept", tick, kept.pop(0)[1]], t_s)
            except ValueError:
                pass  # a configuration of another layout: the view shows none
    state.samples = samples
    state.adaptations = adaptations
    if state.path_duration_s is not None:
        state.positions_total = int(state.path_duration_s / hold_s) + 1 if hold_s > 0 else state.positions_total
    state.trial = 0
    state.step = str(manifest.get("status", "unknown"))
    state.phase = "idle"
    state.finish()
    return state
