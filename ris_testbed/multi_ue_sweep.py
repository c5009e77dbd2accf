"""The several-UE sweep of issue 30: per-UE and weakest-UE outage and fairness, with the bounds.

    python -m ris_testbed.multi_ue_sweep run --out out/multi-ue-sweep [--seeds 1,2,3,4]
    python -m ris_testbed.multi_ue_sweep report out/multi-ue-sweep

``run`` simulates deploy/multi-ue-sweep.yaml (eight UEs on crossing paths at 0.3 m/s, lab
timings, the paper's algorithm1 and rule; N = 1, 2, 4, 8, the first N UEs; joint and
time_shared) at P_TS = -60 and -50 dBm, once per seed (``sounder.seed`` and ``controller.seed``
both the seed; UE i's sounder draws seed + i), through ``ris-testbed simulate``'s own code
(``simulate_multi.run_multi_simulation``), and writes ``rows.csv``: one ``ue`` row per (seed, N,
sharing, P_TS, UE) with its outage and its oracle's, and one ``across`` row per (seed, N,
sharing, P_TS) with the weakest UE's outage, Jain's fairness, the share of the time some UE is
in outage, the switching share, and the bounds beside them (the oracles'; the per-UE optima's
bound; the joint search, on joint rows only: a search, not a bound).

``report`` reads only ``rows.csv`` and prints the README's Markdown table: means over the seeds.
"""

from __future__ import annotations

import argparse
import csv
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

CONFIG = Path(__file__).resolve().parent.parent / "deploy" / "multi-ue-sweep.yaml"
SEEDS = (1, 2, 3, 4)
THRESHOLDS_DBM = (-60.0, -50.0)
ALGORITHM = "algorithm1"
COLUMNS = ("kind", "seed", "ue_count", "sharing", "threshold_dbm", "ue_id", "outage", "oracle_outage", "median_dbm",
           "oracle_median_dbm", "adaptations", "trials", "weakest_ue_outage", "oracle_weakest_ue_outage",
           "any_ue_outage", "bound_any_ue_outage", "jain_fairness", "oracle_jain_fairness", "switching_share",
           "search_weakest_ue_outage", "search_any_ue_outage", "search_jain_fairness")


def config_of(seed: int) -> dict:
    from ris_core.config import load_config

    cfg = load_config(CONFIG)
    cfg["sounder"]["seed"] = int(seed)
    cfg["controller"]["seed"] = int(seed)
    cfg["experiment"]["thresholds_dbm"] = list(THRESHOLDS_DBM)
    cfg["experiment"]["algorithms"] = [ALGORITHM]
    return cfg


def seed_rows(seed: int) -> list[dict]:
    """Every row of one seed (module docstring)."""
    from ris_testbed.simulate_multi import run_multi_simulation

    rows = []
    with tempfile.TemporaryDirectory(prefix="ris-multi-ue-sweep-") as tmp:
        summary = run_multi_simulation(config_of(seed), Path(tmp), algorithms=[ALGORITHM])
        for p in summary["ues_sweep"]["points"]:
            import json

            one = json.loads((Path(tmp) / p["dir"] / "summary.json").read_text())["ues"]
            for thr, e in one["algorithms"][ALGORITHM].items():
                key = {"seed": seed, "ue_count": p["ue_count"], "sharing": p["sharing"], "threshold_dbm": float(thr)}
                for ue, u in e["per_ue"].items():
                    rows.append({"kind": "ue", **key, "ue_id": ue, "outage": u["outage"],
                                 "oracle_outage": u["oracle"]["outage"], "median_dbm": u["median_dbm"],
                                 "oracle_median_dbm": u["oracle"]["median_dbm"], "adaptations": u["adaptations"],
                                 "trials": u["trials"]})
                a, b = e["across"], e["bounds"]
                found = b.get("search", {})
                rows.append({"kind": "across", **key, "ue_id": "", "weakest_ue_outage": a["weakest_ue_outage"],
                             "oracle_weakest_ue_outage": b["oracle"]["weakest_ue_outage"],
                             "any_ue_outage": a["any_ue_outage"], "bound_any_ue_outage": b["bound"]["any_ue_outage"],
                             "jain_fairness": a["jain_fairness"], "oracle_jain_fairness": b["oracle"]["jain_fairness"],
                             "switching_share": a["switching_share"],
                             "search_weakest_ue_outage": found.get("weakest_ue_outage"),
                             "search_any_ue_outage": found.get("any_ue_outage"),
                             "search_jain_fairness": found.get("jain_fairness")})
    return rows


def read_rows(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def run(out: Path, seeds=SEEDS) -> int:
    out.mkdir(parents=True, exist_ok=True)
    path = out / "rows.csv"
    done = {int(r["seed"]) for r in read_rows(path)}
    new = not path.exists()
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, COLUMNS)
        if new:
            w.writeheader()
        for seed in seeds:
            if seed in done:
                continue
            t0 = time.perf_counter()
            w.writerows({k: ("" if r.get(k) is None else r.get(k)) for k in COLUMNS} for r in seed_rows(seed))
            f.flush()
            print(f"seed {seed}: {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0


def _num(v: str) -> float | None:
    return None if v in ("", None) else float(v)


def _mean(values) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def means(rows: list[dict]) -> dict[tuple, dict]:
    """Per (N, sharing, P_TS): the seeds' means of the across figures and, per UE, of its outage."""
    groups: dict[tuple, dict] = defaultdict(lambda: {"across": defaultdict(list), "ues": defaultdict(list),
                                                     "seeds": set()})
    for r in rows:
        key = (int(r["ue_count"]), r["sharing"], float(r["threshold_dbm"]))
        g = groups[key]
        g["seeds"].add(int(r["seed"]))
        if r["kind"] == "ue":
            g["ues"][r["ue_id"]].append(_num(r["outage"]))
        else:
            for k in COLUMNS[12:]:
                g["across"][k].append(_num(r[k]))
    return {key: {"seeds": sorted(g["seeds"]), "ues": {u: _mean(v) for u, v in g["ues"].items()},
                  **{k: _mean(v) for k, v in g["across"].items()}} for key, g in sorted(groups.items())}


def _pct(v) -> str:
    return "-" if v is None else f"{100 * v:.1f} %"


def table(rows: list[dict], threshold_dbm: float) -> str:
    """The README's table at one P_TS: a row per (N, sharing), means over the seeds."""
    head = ("| N | sharing | each UE's outage | weakest UE | Jain | some UE | switching "
            "| oracle: weakest UE | bound: some UE | joint search: weakest UE, Jain |")
    lines = [head, "| ---: | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for (n, sharing, thr), m in means(rows).items():
        if thr != threshold_dbm:
            continue
        each = " / ".join(f"{100 * v:.0f}" for v in m["ues"].values())
        found = ("-" if m["search_weakest_ue_outage"] is None else
                 f"{_pct(m['search_weakest_ue_outage'])}, {m['search_jain_fairness']:.2f}")
        lines.append(f"| {n} | {sharing} | {each} % | {_pct(m['weakest_ue_outage'])} | {m['jain_fairness']:.2f} "
                     f"| {_pct(m['any_ue_outage'])} | {_pct(m['switching_share'])} "
                     f"| {_pct(m['oracle_weakest_ue_outage'])} | {_pct(m['bound_any_ue_outage'])} | {found} |")
    return "\n".join(lines)


def report(out: Path) -> int:
    rows = read_rows(out / "rows.csv")
    if not rows:
        print(f"{out / 'rows.csv'}: no rows (run the sweep first)", file=sys.stderr)
        return 2
    for thr in THRESHOLDS_DBM:
        print(f"P_TS = {thr:g} dBm\n\n{table(rows, thr)}\n")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ris_testbed.multi_ue_sweep", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="simulate the sweep (resumes: seeds already in rows.csv are kept)")
    r.add_argument("--out", type=Path, default=Path("out/multi-ue-sweep"))
    r.add_argument("--seeds", default=",".join(map(str, SEEDS)), help="comma-separated seeds")
    p = sub.add_parser("report", help="the README table from rows.csv")
    p.add_argument("out", type=Path)
    args = ap.parse_args(argv)
    if args.cmd == "run":
        try:
            seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
        except ValueError:
            ap.error(f"--seeds: {args.seeds!r} is not a comma-separated list of integers")
        return run(args.out, seeds)
    return report(args.out)


if __name__ == "__main__":
    sys.exit(main())
