"""``ris-testbed runs [DIR]``: every run under a folder, one line each.

A run is a directory holding ``run.json`` (ris_core/records/rundir.py for a ue-agent or demo run,
ris_testbed/sweep_record.py for simulate), found at any depth under DIR, the ``<out>.<start time>``
folders that ``--fresh`` moved aside included. Each line says its status, mode (stop-and-go or
continuous), algorithm, threshold, hash, start, duration, the git commit of the code that made it
(``*``: it had uncommitted changes) and its note. A directory with records but no ``run.json``
(an older version's), or a ``run.json`` that does not parse, is one line saying so. ``--json``
prints the same as a JSON list for scripts.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import shutil
import sys
from pathlib import Path

from ris_core.records.rundir import MANIFEST, RECORD_FILES

__all__ = ["find_runs", "register", "run_entry"]

_RECORDS = tuple(n for n in RECORD_FILES if n != MANIFEST)
_FIELDS = ("path", "status", "kind", "mode", "algorithm", "threshold_dbm", "run_hash", "started", "ended",
           "duration_s", "git", "note", "problem")


def _time(text) -> dt.datetime | None:
    try:
        return dt.datetime.fromisoformat(str(text))
    except (TypeError, ValueError):
        return None


def _empty(path: str, problem: str | None = None) -> dict:
    return {name: None for name in _FIELDS} | {"path": path, "problem": problem}


def _text(v) -> str | None:
    return None if v is None else str(v)


def run_entry(run_dir: Path, shown_as: str) -> dict:
    """The listing's fields of one directory; ``problem`` says why it is not a readable run."""
    path = run_dir / MANIFEST
    if not path.is_file():  # a FIFO or a device would block or never end
        return _empty(shown_as, f"{MANIFEST} is not a regular file")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        return _empty(shown_as, f"{MANIFEST} cannot be read: {exc.strerror or exc}")
    except (ValueError, UnicodeDecodeError) as exc:
        return _empty(shown_as, f"{MANIFEST} does not parse: {exc}")
    if not isinstance(doc, dict) or not isinstance(doc.get("run_hash"), str):
        return _empty(shown_as, f"{MANIFEST} is not a run manifest")
    cfg = doc.get("config") if isinstance(doc.get("config"), dict) else {}
    scan = cfg.get("scan") if isinstance(cfg.get("scan"), dict) else {}
    mode = scan.get("mode", "stop_and_go")
    if "algorithms" in doc:  # a simulate sweep
        algs = doc["algorithms"] if isinstance(doc["algorithms"], list) else [doc["algorithms"]]
        algorithm = ",".join(map(str, algs))
        thresholds = doc.get("thresholds_dbm") if isinstance(doc.get("thresholds_dbm"), list) else []
    else:
        algorithm = _text(doc.get("algorithm"))
        thresholds = [doc.get("threshold_dbm")] if doc.get("threshold_dbm") is not None else []
    started, ended = _time(doc.get("started")), _time(doc.get("ended"))
    try:
        duration = (ended - started).total_seconds() if started and ended else None
    except TypeError:  # one with a time zone, one without: a hand-edited manifest
        duration = None
    git = doc.get("git") if isinstance(doc.get("git"), dict) else None
    return _empty(shown_as) | {
        "status": _text(doc.get("status")),
        "kind": _text(doc.get("kind", "ue-agent")),
        "mode": "continuous" if mode == "continuous" else "stop-and-go",
        "algorithm": algorithm,
        "threshold_dbm": thresholds,
        "run_hash": doc["run_hash"],
        "started": _text(doc.get("started")),
        "ended": _text(doc.get("ended")),
        "duration_s": duration,
        "git": ({"commit": _text(git.get("commit")), "dirty": bool(git.get("dirty"))} if git else None),
        "note": _text(doc.get("note")),
    }


def find_runs(root: Path) -> list[dict]:
    """Every run directory under ``root`` (``root`` itself included), by path; hidden folders
    and symbolic links are not followed."""
    entries = []
    for here, dirs, files in os.walk(root, followlinks=False):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        d = Path(here)
        shown = str(d)
        if MANIFEST in files:
            entries.append(run_entry(d, shown))
        elif any(name in files for name in _RECORDS):
            entries.append(_empty(shown, f"records without {MANIFEST} (an older version's run)"))
    if not entries:
        entries.append(_empty(str(root), f"not a run directory, and no {MANIFEST} under it"))
    return entries


def _duration(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    s = int(round(seconds))
    if s < 60:
        return f"{seconds:.0f} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"


def _git(git: dict | None) -> str:
    if not git or not git.get("commit"):
        return "-"
    return git["commit"][:10] + ("*" if git.get("dirty") else "")


def _one_line(text: str | None) -> str:
    # a note is the user's text: no control characters into the terminal
    return "".join(c if c.isprintable() else " " for c in text) if text else ""


def _relative(path: str, root: Path) -> str:
    try:
        return str(Path(path).relative_to(root))
    except ValueError:
        return path


def _print_table(entries: list[dict], root: Path) -> None:
    from rich.console import Console
    from rich.table import Table
    from rich.text import Text

    table = Table(title=f"runs under {root}", title_justify="left", show_edge=False, pad_edge=False,
                  header_style="bold")
    for name in ("run", "status", "mode", "algorithm", "P_TS (dBm)", "hash", "start (UTC)", "duration",
                 "git", "note"):
        # the fields a run is found by stay on one line; a long note folds
        table.add_column(name, overflow="fold", no_wrap=name != "note")
    for e in entries:
        if e["problem"]:
            table.add_row(Text(_one_line(_relative(e["path"], root))), Text("not a run", style="red"), *[""] * 7,
                          Text(_one_line(e["problem"]), style="red"))
            continue
        start = _time(e["started"])
        thr = ",".join(f"{float(t):g}" for t in e["threshold_dbm"] if isinstance(t, (int, float)))
        status_style = {"complete": "green", "running": "yellow", "interrupted": "red"}.get(e["status"] or "", "")
        table.add_row(*(Text(_one_line(v), style=s) for v, s in (
            (_relative(e["path"], root), ""), (e["status"] or "?", status_style), (e["mode"], ""), (e["algorithm"] or "", ""),
            (thr, ""), (e["run_hash"][:12], ""),
            (start.astimezone(dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S") if start else "", ""),
            (_duration(e["duration_s"]) if e["status"] != "running" else "-", ""), (_git(e["git"]), ""),
            (e["note"] or "", ""))))
    # a pipe or a file gets the whole line, not 80 columns
    width = shutil.get_terminal_size((200, 24)).columns if sys.stdout.isatty() else 200
    Console(width=width, highlight=False).print(table)


def _cmd_runs(args: argparse.Namespace) -> int:
    root = Path(args.dir)
    if not root.is_dir():
        print(f"ris-testbed runs: {root} is not a directory", file=sys.stderr)
        return 2
    entries = find_runs(root)
    if args.json:
        print(json.dumps(entries, indent=1))
    else:
        _print_table(entries, root)
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("runs", help="list every run under a folder: status, mode, hash, git commit, note",
                              description="List every run directory (a folder with run.json) under DIR.")
    p.add_argument("dir", nargs="?", default="out", metavar="DIR", help="folder to look in (default: out)")
    p.add_argument("--json", action="store_true", help="a JSON list instead of the table")
    p.set_defaults(func=_cmd_runs)
