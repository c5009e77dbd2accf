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

Several UEs (a ``ues:`` config; each row's ``ue_id`` says whose it is, its index in ``ues:`` which
UE that is): ``simulate``'s one directory of every UE, or the daemons' one per UE given together
(:func:`load_runs`: several directories, or the one that holds them). The first UE found is the
run shown, as the live view's first UE; every other becomes the view of it its batches would have
left (:class:`~ris_testbed.watch.ues.UeView`: marker, power trace, counts, progress). Directories
of another experiment (their configurations differ) or a UE recorded twice are one line.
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
from ris_core.model.ues import ue_specs
from ris_core.net.telemetry import encode_states

from .state import WatchState
from .ues import UeView

__all__ = ["load_run", "load_runs", "run_config"]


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


def _is_run_dir(path: Path) -> bool:
    return (path / MANIFEST).exists() or (path / "config.yaml").exists()


def _manifest(run_dir: Path) -> dict:
    try:
        doc = load_user_json(run_dir / MANIFEST, "run record")
    except ConfigError:
        return {}
    return doc if isinstance(doc, dict) else {}


def load_runs(paths) -> tuple[WatchState, dict]:
    """What ``ris-testbed watch RUN_DIR...`` replays: one run directory (:func:`load_run`); a
    directory that is none but holds several (the daemons' ``--out`` of each UE side by side):
    those; or several: the UEs of one multi-UE experiment (one ``ue-agent --ue ID`` each, or
    ``simulate``'s one directory of every UE), each UE shown as the live view showed it."""
    dirs = [Path(p) for p in paths]
    if len(dirs) == 1 and dirs[0].is_dir() and not _is_run_dir(dirs[0]):
        dirs = sorted(c for c in dirs[0].iterdir() if c.is_dir() and _is_run_dir(c)) or dirs
    if len(dirs) == 1:
        d = dirs[0]
        if d.is_dir() and not any((d / name).exists() for name in ("timeline.csv", "results.csv")):
            points = sorted(c.name for c in d.iterdir() if c.is_dir() and _is_run_dir(c))
            if points:  # simulate's sweep (experiment.ues_counts, sharing_modes): a directory per point
                raise ConfigError(f"{d}: a sweep of {len(points)} experiments, each in its own run directory; "
                                  f"replay one: {', '.join(points[:8])}{', ...' if len(points) > 8 else ''}")
        return load_run(d)
    runs = []
    for d in dirs:
        if not d.is_dir():
            raise ConfigError(f"{d}: no such run directory")
        cfg = run_config(d)
        if not cfg.get("ues") or not is_continuous(cfg):
            raise ConfigError(f"{d}: a run of one UE; several run directories replay together only as the UEs "
                              "of one experiment with a ues: list (give one directory to replay it alone)")
        runs.append((d, cfg, _manifest(d)))
    first = {k: v for k, v in runs[0][1].items() if not k.startswith("_")}
    for d, cfg, _ in runs[1:]:
        other = {k: v for k, v in cfg.items() if not k.startswith("_")}
        if other != first:
            keys = sorted(k for k in first.keys() | other.keys() if first.get(k) != other.get(k))
            raise ConfigError(f"{d}: not of the experiment of {runs[0][0]} (their configurations differ in "
                              f"{', '.join(keys)}); several run directories replay the UEs of one experiment")
    return _load_ues(runs), runs[0][1]


def _threshold(run_dir: Path, manifest: dict, default: float) -> float:
    value = manifest.get("threshold_dbm", default)
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{run_dir / MANIFEST}: threshold_dbm {str(value)[:40]!r} is not a number") from None


def _has_ue_column(run_dir: Path) -> bool:
    try:
        with open(run_dir / "timeline.csv", newline="", encoding="utf-8") as f:
            return "ue_id" in f.readline().strip().split(",")
    except (OSError, UnicodeDecodeError):
        return False


def _load_ues(runs: list[tuple[Path, dict, dict]]) -> WatchState:
    """Several UEs' timeline rows (each row's ``ue_id``; the run directories of one experiment):
    the first UE found is the run shown, as the live view's first UE; every other is its own
    :class:`~ris_testbed.watch.ues.UeView`, with its marker, power trace, row and progress."""
    cfg = runs[0][1]
    try:
        specs = ue_specs(cfg)
    except ConfigError:  # a trajectory file gone since the run: the view shows the rest, without paths
        specs = [{"id": u["id"], "instance": i, "trajectory": None, "threshold_dbm": u.get("threshold_dbm")}
                 for i, u in enumerate(cfg["ues"])]
    by_id = {str(s["id"]): s for s in specs}
    found: dict[int, tuple[Path, dict, str, float, list[dict]]] = {}
    for run_dir, run_cfg, manifest in runs:
        strategy = str(manifest.get("algorithm", run_cfg["controller"]["algorithm"]))
        rows: dict[str, list[dict]] = {}
        for r in _read_timeline(run_dir, strategy):
            if r.get("ue_id") in by_id:  # (a row of no UE listed: skipped, as a malformed one)
                rows.setdefault(r["ue_id"], []).append(r)
        for ue_id, own in rows.items():
            spec = by_id[ue_id]
            # a ue-agent's directory: its threshold (its --threshold-dbm, else its own, else the run's)
            threshold = _threshold(run_dir, manifest, spec["threshold_dbm"] if spec["threshold_dbm"] is not None
                                   else run_cfg["experiment"]["thresholds_dbm"][0])
            if spec["instance"] in found:
                raise ConfigError(f"UE {ue_id} is recorded in both {found[spec['instance']][0]} and {run_dir}: "
                                  "give each UE's run directory once")
            found[spec["instance"]] = (run_dir, manifest, strategy, threshold, _of_threshold(own, threshold))
    if not found:  # nothing recorded yet: the first UE's empty view
        d, _, manifest = runs[0]
        found[0] = (d, manifest, str(manifest.get("algorithm", cfg["controller"]["algorithm"])),
                    _threshold(d, manifest, cfg["experiment"]["thresholds_dbm"][0]), [])
    main, *others = sorted(found)

    def duration_s(instance: int) -> float | None:
        traj = specs[instance]["trajectory"]
        return None if traj is None else float(traj.duration_s)

    run_dir, manifest, strategy, threshold, rows = found[main]
    state = _load_timeline(run_dir, cfg, manifest, strategy, threshold, rows=rows, path_duration_s=duration_s(main),
                           ue_id=str(specs[main]["id"]))
    _identify(state, run_dir, manifest, strategy)
    state.ue_id, state.ue_instance = str(specs[main]["id"]), main
    hold_s = float(cfg["scan"]["hold_period_s"])
    for instance in others:
        run_dir, manifest, _, _, rows = found[instance]
        ue = UeView(instance)
        state.add_other_ue(ue, _replay_ue(ue, str(specs[instance]["id"]), rows, hold_s, duration_s(instance), manifest))
    return state


def _replay_ue(ue: UeView, ue_id: str, rows: list[dict], hold_s: float, path_duration_s: float | None,
               manifest: dict) -> list[list]:
    """A UE beyond the first from its rows: the one batch its ue-agent would have sent of them all;
    returns its power trace (each point at its scan time, as live)."""
    events, adaptations, tick, samples = [], 0, 0, 0
    for _, tick, row_events, first_trial in _timeline_events(rows, hold_s):
        events += row_events
        adaptations += first_trial
        samples += 1
    digest = manifest.get("run_hash")
    state = {"step": str(manifest.get("status", "unknown")), "ue_id": ue_id, "scan_mode": "continuous",
             "samples": samples, "adaptations": adaptations, "position_index": tick,
             "run_hash": digest if isinstance(digest, str) else None}
    if path_duration_s is not None:
        state["path_duration_s"] = path_duration_s
        state["positions_total"] = int(path_duration_s / hold_s) + 1 if hold_s > 0 else 1
    points = ue.apply({"seq": 1, "events": events, "state": state}, 0.0,
                      lambda i, n, ev: float(ev[2] if ev[0] == "sample" else ev[7]))
    ue.finish()
    return points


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
    if is_continuous(cfg) and cfg.get("ues") and _has_ue_column(run_dir):
        return _load_ues([(run_dir, cfg, manifest)]), cfg  # several UEs' rows (simulate's)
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


def _read_timeline(run_dir: Path, strategy: str) -> list[dict]:
    """``timeline.csv``'s rows of the run's algorithm (every threshold, every UE)."""
    path = run_dir / "timeline.csv"
    try:
        return [r for r in read_rows(path) if r.get("strategy") == strategy] if path.exists() else []
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{run_dir}: cannot read the run: {exc}") from None


def _of_threshold(rows: list[dict], threshold: float) -> list[dict]:
    return [r for r in rows if math.isclose(_float(r.get("threshold_dbm")), threshold)]


def _timeline_events(rows: list[dict], hold_s: float):
    """Per readable row: (t_s, tick, its events, whether it is an adaptation's first trial). A row
    is the ``sample`` it was; a trial row also the trial, its bit recomputed as the UE decided it."""
    reference = math.nan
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
        events = [["sample", tick, t_s, _float(r.get("x_m")), _float(r.get("y_m")), phase, trial, measured,
                   _float(r.get("power_dbm"))]]
        if phase == "trial":
            worse = measured < reference
            events.append(["trial", tick, trial, "", int(worse), measured, reference, t_s])
            if not worse:
                reference = measured
        else:
            reference = measured  # a hold measurement: the reference of the adaptation it may trigger
        yield t_s, tick, events, phase == "trial" and trial == 1


def _load_timeline(run_dir: Path, cfg: dict, manifest: dict, strategy: str, threshold: float, *,
                   rows: list[dict] | None = None, path_duration_s: float | None = None,
                   ue_id: str | None = None) -> WatchState:
    """A continuous run's state from its timeline rows (``rows``: one UE's of several, ``ue_id``'s;
    its own path's ``path_duration_s``), each kept configuration of its ``kept.csv`` where its
    adaptation ended (simulate's of several UEs names each row's experiment and UE: theirs only)."""
    from .server import new_state

    state = new_state(cfg, mode="replay", history=1_000_000)
    state.threshold_dbm = threshold
    if path_duration_s is not None:
        state.path_duration_s = path_duration_s
    if rows is None:
        rows = _of_threshold(_read_timeline(run_dir, strategy), threshold)
    kept = []  # (t_s, states): kept.csv of a continuous run, by scan time
    try:
        for r in (read_rows(run_dir / "kept.csv") if (run_dir / "kept.csv").exists() else []):
            if "ue_id" in r and (r["ue_id"] != ue_id or r.get("strategy") != strategy
                                 or not math.isclose(_float(r.get("threshold_dbm")), threshold)):
                continue  # another UE's, or another experiment's of a simulate run
            t_kept = _float(r.get("t_s"))
            if t_kept == t_kept and r.get("kept"):
                kept.append((t_kept, r["kept"]))
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{run_dir}: cannot read the run: {exc}") from None
    hold_s = float(cfg["scan"]["hold_period_s"])
    samples = adaptations = 0
    for t_s, tick, events, first_trial in _timeline_events(rows, hold_s):
        state.event(events[0], t_s)
        samples += 1
        state.position_index = tick
        if len(events) > 1:
            adaptations += first_trial
            state.event(events[1], t_s)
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
