"""The tracking sweep of issue 29: outage, its causes and the trackable speed of every algorithm.

    python -m ris_testbed.tracking_sweep run --out out/tracking-sweep [--workers 2]
    python -m ris_testbed.tracking_sweep report out/tracking-sweep [--figures docs/figures]

``run`` simulates one continuous scan per (scenario, timing profile, option set, algorithm, seed,
speed) through the same cores ``ris-testbed simulate`` uses (``simulate_mobile.mobile_scan``), the
controller and sounder seeds both set to the seed, and appends one row per scan to ``rows.csv``:
the outage and its three causes (``ris_core.model.outage_causes``), adaptations and trials. The
oracle (the exact optimum at every instant, no seed) has one row per (scenario, speed). A run
resumes: the rows already in ``rows.csv`` are not simulated again.

``report`` reads only ``rows.csv``: the mean outage over the seeds per speed, the trackable speed
from those means (``ris_core.model.mobility.trackable_speed``, 5 %), a Markdown table, and the
figures (outage against speed; outage by cause against speed).

Scenarios: ``default`` (the paper's) and ``oblique``: the BS moved to the other side and above the
scan plane (1.2, 1.3, 0.2 m) and a scan area of 0.48 x 0.80 m shifted to negative y (origin 0.5,
-0.5, 0), so the UE crosses the RIS's broadside and the BS's mirror direction. Option sets:
``paper`` (the paper's rule), ``margin`` (a 3 dB trigger margin and the early stop, the tracking
options before issue 29), ``tracker`` (deploy/mobility-tracking.yaml's scan and controller keys).
"""

from __future__ import annotations

import argparse
import copy
import csv
import math
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

SPEEDS_M_S = (0.1, 0.5, 1.0, 1.5, 2.0, 3.0)
SEEDS = tuple(range(1, 9))
# Seeds per row, chosen to fit the sweep on 2 shared cores (a scan costs about 1.2 s / speed in m/s,
# 12 s at 0.1 m/s): all 8 for the tracking rows at lab timings, where the bar is; 2 at fast
# timings; 1 for the paper's rule, which is tens of percent away from the bar at lab timings.
SEEDS_OF = {("lab", "tracking"): SEEDS, ("fast", "tracking"): SEEDS[:2], ("lab", "paper"): SEEDS[:1],
            ("fast", "paper"): SEEDS[:1]}
PROFILES = ("lab", "fast")
THRESHOLD_DBM = -60.0
SCENARIOS = {
    "default": {},
    "oblique": {"scenario": {"bs": {"position_m": [1.2, 1.3, 0.2]}},
                "scan": {"origin_m": [0.5, -0.5, 0.0], "points": [24, 40]}},
}
_TRACKING_FILE = Path(__file__).resolve().parent.parent / "deploy" / "mobility-tracking.yaml"


def option_sets() -> dict[str, dict]:
    """The option sets (module docstring); ``tracker`` is read from deploy/mobility-tracking.yaml."""
    import yaml

    doc = yaml.safe_load(_TRACKING_FILE.read_text())
    tracker = {"scan": {k: v for k, v in doc["scan"].items() if k not in ("mode", "hold_period_s")},
               "controller": {k: v for k, v in doc["controller"].items() if k != "algorithm"}}
    return {"paper": {}, "margin": {"scan": {"trigger_margin_db": 3.0}, "controller": {"early_stop": True}},
            "tracker": tracker}


# (option set, algorithm): what the sweep runs. The paper's rule for every algorithm; the margin
# for the two that profit from it (docs/algorithms.md); the tracker for predict and, to separate
# what the UE options give from what predict gives, for codebook.
PLAN = ([("paper", a) for a in ("algorithm1", "random_max", "adaptive_partition", "codebook", "track", "predict")]
        + [("margin", "codebook"), ("margin", "track"), ("tracker", "predict"), ("tracker", "codebook")])
FIELDS = ("scenario", "profile", "options", "algorithm", "seed", "speed_m_s", "outage",
          "before_trigger", "worse_candidate", "until_link_back", "adaptations", "trials")


def _deep(base: dict, extra: dict) -> dict:
    for k, v in extra.items():
        if isinstance(v, dict):
            _deep(base.setdefault(k, {}), v)
        else:
            base[k] = copy.deepcopy(v)
    return base


def config_of(scenario: str, profile: str, options: str, seed: int) -> dict:
    from ris_core.config import validate_config

    doc = {"scan": {"mode": "continuous", "hold_period_s": 0.01}, "experiment": {"thresholds_dbm": [THRESHOLD_DBM]},
           "emulator": {"timing_profile": profile}, "controller": {"seed": seed}, "sounder": {"seed": seed}}
    _deep(doc, SCENARIOS[scenario])
    _deep(doc, option_sets()[options])
    return validate_config(doc, f"tracking sweep {scenario}/{profile}/{options}")


def scan_row(scenario: str, profile: str, options: str, alg: str, seed: int, speed: float) -> dict:
    """One scan (module docstring) as a rows.csv row."""
    from channel_emulator.core import EmulatorTimings
    from channel_emulator.sounder import EmulatedSounder
    from ris_core.model.outage_causes import outage_causes
    from ris_core.model.signal_model import SignalModel, layout_from_config
    from ris_core.records.summary import mobile_entry

    from .simulate_mobile import _MobileRun, mobile_scan

    cfg = config_of(scenario, profile, options, seed)
    layout = layout_from_config(cfg)
    model = SignalModel.from_config(cfg, layout=layout)
    sounder = EmulatedSounder(model.noise_mw, cfg["sounder"]["samples"], cfg["sounder"]["seed"], cache_blocks=64)
    run = _MobileRun(cfg, layout, model, sounder, EmulatorTimings.from_config(cfg))
    _, arrays = mobile_scan(run, alg, THRESHOLD_DBM, speed)
    entry = mobile_entry(arrays, THRESHOLD_DBM, speed)
    causes = outage_causes(arrays, THRESHOLD_DBM)
    return {"scenario": scenario, "profile": profile, "options": options, "algorithm": alg, "seed": seed,
            "speed_m_s": speed, "outage": entry["outage"], **{k: causes[k] for k in FIELDS[7:10]},
            "adaptations": entry["adaptations"], "trials": entry["trials"]}


def oracle_row(scenario: str, speed: float) -> dict:
    from ris_core.model.mobility import timeline_metrics
    from ris_core.model.signal_model import SignalModel, layout_from_config

    from .simulate_mobile import _trajectory, baseline_timelines

    cfg = config_of(scenario, "lab", "paper", 1)
    trajectory = _trajectory(cfg, speed)
    t, base = baseline_timelines(SignalModel.from_config(cfg, layout=layout_from_config(cfg)), trajectory, 0.01)
    outage = timeline_metrics(t, base["oracle"], THRESHOLD_DBM, end_s=trajectory.duration_s)["outage"]
    return {"scenario": scenario, "profile": "", "options": "", "algorithm": "oracle", "seed": "", "speed_m_s": speed,
            "outage": outage, "before_trigger": 0.0, "worse_candidate": 0.0, "until_link_back": 0.0,
            "adaptations": 0, "trials": 0}


def _key(row) -> tuple:
    return (row["scenario"], row["profile"], row["options"], row["algorithm"], str(row["seed"]),
            f"{float(row['speed_m_s']):g}")


def read_rows(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def tasks(scenarios=tuple(SCENARIOS), profiles=PROFILES, seeds=None, speeds=SPEEDS_M_S) -> list[tuple]:
    """Every scan of the sweep (``seeds`` None: ``SEEDS_OF``): the tracking rows at lab timings
    first (a sweep cut short has the bar's rows), the slowest (lowest speed) first within."""
    out = [(sc, pr, opt, alg, seed, v) for sc in scenarios for pr in profiles for opt, alg in PLAN
           for seed in (seeds or SEEDS_OF[(pr, "paper" if opt == "paper" else "tracking")]) for v in speeds]
    return sorted(out, key=lambda t: (t[1] != "lab", t[2] == "paper", t[5]))


def run(out: Path, workers: int, **grid) -> int:
    out.mkdir(parents=True, exist_ok=True)
    path = out / "rows.csv"
    done = {_key(r) for r in read_rows(path)}
    todo = [t for t in tasks(**grid) if _key(dict(zip(FIELDS, t))) not in done]
    oracles = [(sc, v) for sc in grid.get("scenarios", SCENARIOS) for v in grid.get("speeds", SPEEDS_M_S)
               if _key({"scenario": sc, "profile": "", "options": "", "algorithm": "oracle", "seed": "",
                        "speed_m_s": v}) not in done]
    new = not path.exists()
    with path.open("a", newline="") as f, ProcessPoolExecutor(max(1, workers)) as pool:
        w = csv.DictWriter(f, FIELDS)
        if new:
            w.writeheader()
        futures = [pool.submit(oracle_row, *o) for o in oracles] + [pool.submit(scan_row, *t) for t in todo]
        for i, fut in enumerate(as_completed(futures), 1):
            w.writerow(fut.result())
            f.flush()
            if i % 20 == 0 or i == len(futures):
                print(f"{i}/{len(futures)} scans", file=sys.stderr, flush=True)
    return 0


# --- the report ------------------------------------------------------------------------------------


def mean_outages(rows: list[dict]) -> dict[tuple, dict[float, dict]]:
    """(scenario, profile, options, algorithm) -> speed -> mean over the seeds of the outage and
    its causes, and the number of seeds. The oracle's rows (no profile) count for every profile."""
    acc: dict[tuple, dict[float, list]] = {}
    for r in rows:
        profiles = PROFILES if r["algorithm"] == "oracle" else (r["profile"],)
        for pr in profiles:
            key = (r["scenario"], pr, r["options"], r["algorithm"])
            acc.setdefault(key, {}).setdefault(float(r["speed_m_s"]), []).append(r)
    out: dict[tuple, dict[float, dict]] = {}
    for key, by_speed in acc.items():
        out[key] = {}
        for v, rs in sorted(by_speed.items()):
            m = {k: float(np.mean([float(r[k]) for r in rs])) for k in ("outage", *FIELDS[7:10])}
            m["seeds"] = len(rs)  # the oracle: one row per speed, no seed
            m["max_outage"] = max(float(r["outage"]) for r in rs)
            out[key][v] = m
    return out


def trackable(means: dict[tuple, dict[float, dict]]) -> dict[tuple, float | None]:
    """The trackable speed of every row of the table, from its mean outages (swept speeds only)."""
    from ris_core.model.mobility import trackable_speed

    return {key: trackable_speed({v: m["outage"] for v, m in by_speed.items()}) for key, by_speed in means.items()}


def table(means, speeds) -> str:
    spd = trackable(means)
    head = ("| scenario | timings | options | algorithm | " + " | ".join(f"{v:g}" for v in speeds)
            + " | trackable m/s |")
    lines = [head, "|" + " --- |" * 4 + " ---: |" * (len(speeds) + 1)]
    order = {name: i for i, name in enumerate(["paper", "margin", "tracker", ""])}
    for key in sorted(means, key=lambda k: (k[0], k[1], k[3] != "oracle", order.get(k[2], 9), k[3])):
        sc, pr, opt, alg = key
        cells = [f"{100 * means[key][v]['outage']:.1f}" if v in means[key] else "" for v in speeds]
        v = spd[key]
        best = f"below {min(speeds):g}" if v is None else (f">= {v:g}" if v == max(speeds) else f"{v:g}")
        lines.append(f"| {sc} | {pr} | {opt or '-'} | {alg} | " + " | ".join(cells) + f" | {best} |")
    return "\n".join(lines)


def per_adaptation_table(rows: list[dict], speeds=(1.0, 1.5, 2.0), profile: str = "lab") -> str:
    """Per adaptation, mean over the seeds: trials, and the milliseconds below P_TS of each cause
    (a cause's share x the scan's duration / its adaptations; ``outage_causes.per_adaptation``
    gives the same adaptation by adaptation)."""
    from ris_core.model.mobility import Trajectory

    keys = [("paper", "codebook"), ("margin", "codebook"), ("tracker", "codebook"), ("tracker", "predict")]
    lines = ["| scenario | options | algorithm | m/s | adaptations | trials / adaptation | ms before trigger | "
             "ms worse candidates | ms until link back |", "|" + " --- |" * 3 + " ---: |" * 6]
    for sc in SCENARIOS:
        for opt, alg in keys:
            for v in speeds:
                rs = [r for r in rows if (r["scenario"], r["profile"], r["options"], r["algorithm"]) ==
                      (sc, profile, opt, alg) and float(r["speed_m_s"]) == v]
                if not rs:
                    continue
                duration = Trajectory.from_config(config_of(sc, profile, opt, 1), speed_m_s=v).duration_s
                n = np.mean([float(r["adaptations"]) for r in rs])
                per = [np.mean([float(r[c]) * duration / max(1.0, float(r["adaptations"])) for r in rs]) * 1e3
                       for c in FIELDS[7:10]]
                trials = np.mean([float(r["trials"]) / max(1.0, float(r["adaptations"])) for r in rs])
                lines.append(f"| {sc} | {opt} | {alg} | {v:g} | {n:.0f} | {trials:.2f} | "
                             + " | ".join(f"{x:.1f}" for x in per) + " |")
    return "\n".join(lines)


def figures(means, out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    made = []
    fig, axes = plt.subplots(2, 2, figsize=(12, 9), sharey=True)
    labels = sorted({f"{k[3]} ({k[2]})" for k in means if k[3] != "oracle"})
    color = {name: plt.get_cmap("tab20")(i % 20) for i, name in enumerate(labels)}
    for (i, sc), (j, pr) in ((a, b) for a in enumerate(SCENARIOS) for b in enumerate(PROFILES)):
        ax = axes[i][j]
        for key, by_speed in sorted(means.items()):
            if key[0] != sc or key[1] != pr:
                continue
            v = sorted(by_speed)
            label = key[3] if key[3] == "oracle" else f"{key[3]} ({key[2]})"
            style = ({"lw": 2.5, "color": "k"} if key[3] == "oracle" else
                     {"lw": 2.5 if key[2] == "tracker" else 1.2, "color": color[label]})
            ax.plot(v, [100 * by_speed[s]["outage"] for s in v], marker="o", ms=3, label=label, **style)
        ax.axhline(5, color="grey", ls=":", lw=1)
        ax.set_title(f"{sc} scenario, {pr} timings")
        ax.set_xlabel("UE speed (m/s)")
        ax.set_ylabel("outage, mean over the seeds (%)")
        ax.set_ylim(0, 100)
        ax.set_yscale("symlog", linthresh=10)  # the bar's 5 % and the paper's rule's 50 % both readable
        ax.set_yticks([0, 2, 5, 10, 20, 50, 100], ["0", "2", "5", "10", "20", "50", "100"])
    axes[0][0].legend(fontsize=7, ncol=2)
    fig.tight_layout()
    made.append(out_dir / "tracking_outage_vs_speed.png")
    fig.savefig(made[-1], dpi=110)
    plt.close(fig)
    # outage by cause, lab timings: the codebook under the paper's rule and with the margin, and
    # the tracker's predict
    rows = [("paper", "codebook"), ("margin", "codebook"), ("tracker", "predict")]
    fig, axes = plt.subplots(2, 3, figsize=(15, 7))
    colors = {"before_trigger": "tab:blue", "worse_candidate": "tab:red", "until_link_back": "tab:orange"}
    for i, sc in enumerate(SCENARIOS):
        for j, (opt, alg) in enumerate(rows):
            ax = axes[i][j]
            by_speed = means.get((sc, "lab", opt, alg), {})
            v = sorted(by_speed)
            x = np.arange(len(v))
            bottom = np.zeros(len(v))
            for cause, c in colors.items():
                h = np.array([100 * by_speed[s][cause] for s in v])
                ax.bar(x, h, bottom=bottom, color=c, label=cause.replace("_", " "))
                bottom += h
            ax.set_xticks(x, [f"{s:g}" for s in v])
            ax.axhline(5, color="grey", ls=":", lw=1)
            ax.set_title(f"{alg} ({opt}), {sc} scenario, lab timings")
            ax.set_xlabel("UE speed (m/s)")
            ax.set_ylabel("outage by cause (%)")
            ax.set_ylim(0, 100 if opt == "paper" else 50)  # the paper's rule: up to 90 %
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    made.append(out_dir / "tracking_outage_by_cause.png")
    fig.savefig(made[-1], dpi=110)
    plt.close(fig)
    return made


def report(out: Path, fig_dir: Path | None) -> int:
    path = out if out.suffix == ".csv" else out / "rows.csv"  # a sweep's directory or its rows
    rows = read_rows(path)
    if not rows:
        print(f"tracking sweep: no rows in {path} (run it first)", file=sys.stderr)
        return 2
    means = mean_outages(rows)
    speeds = sorted({float(r["speed_m_s"]) for r in rows})
    text = table(means, speeds)
    per = per_adaptation_table(rows)
    if path.parent == out:
        (out / "table.md").write_text(text + "\n\n" + per + "\n")
    print(text + "\n\n" + per)
    for p in figures(means, fig_dir or path.parent):
        print(f"wrote {p}", file=sys.stderr)
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ris_testbed.tracking_sweep", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="simulate the sweep (resumes)")
    r.add_argument("--out", type=Path, required=True)
    r.add_argument("--workers", type=int, default=2)
    r.add_argument("--seeds", type=int, nargs="+", default=None, help="default: SEEDS_OF (8 for the bar's rows)")
    r.add_argument("--speeds", type=float, nargs="+", default=list(SPEEDS_M_S))
    p = sub.add_parser("report", help="table and figures from rows.csv")
    p.add_argument("out", type=Path, help="the sweep's directory (its rows.csv) or a rows CSV file")
    p.add_argument("--figures", type=Path, default=None, help="where the figures go (default: the sweep's directory)")
    args = ap.parse_args(argv)
    if args.cmd == "run":
        if any(not (v > 0 and math.isfinite(v)) for v in args.speeds):
            print("tracking sweep: speeds must be positive", file=sys.stderr)
            return 2
        return run(args.out, args.workers, seeds=tuple(args.seeds) if args.seeds else None, speeds=tuple(args.speeds))
    return report(args.out, args.figures)


if __name__ == "__main__":
    sys.exit(main())
