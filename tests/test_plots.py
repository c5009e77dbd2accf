"""Tests for ris_testbed.plots: synthetic run directories on a 4x5 grid, PNG output, fallbacks."""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path

import matplotlib.image as mpimg
import matplotlib.pyplot as plt
import numpy as np
import pytest

from ris_testbed import plot_command, plots

RESULTS_HEADER = "x_m,y_m,z_m,strategy,threshold_dbm,power_dbm,measured_dbm,trials".split(",")
TRACE_HEADER = (
    "strategy,threshold_dbm,position_index,x_m,y_m,z_m,trial,candidate,worse,"
    "measured_dbm,reference_dbm,kept,power_dbm"
).split(",")

# 4 x values, 5 y values; written with float noise (0.1+0.2 style) on purpose.
XS_M = [0.34, 0.54, 0.74, 0.92]
YS_M = [0.0, 0.02, 0.04, 0.06, 0.08]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _positions() -> list[tuple[float, float]]:
    return [(x, y) for x in XS_M for y in YS_M]


def _off_dbm(x: float, y: float) -> float:
    return -90.0 + 10.0 * x + 40.0 * y  # -86.6 .. -77.6 dBm: always below every threshold


def write_run(
    out: Path,
    *,
    thresholds: list[float] = (-75.0, -70.0, -65.0, -60.0),
    algorithms: list[str] = ("algorithm1",),
    model_power: bool = True,
    seed: int = 1,
) -> None:
    """A made-up but self-consistent run: results.csv and a trace.csv matching it."""
    rng = np.random.default_rng(seed)
    res_rows: list[dict[str, object]] = []
    trace_rows: list[dict[str, object]] = []

    def pw(v: float) -> object:
        return f"{v:.3f}" if model_power else ""

    for x, y in _positions():
        off = _off_dbm(x, y)
        for name, value in (("off", off), ("all_on", off + 5), ("mc", -55.0 + 3 * y), ("optimum", -52.0)):
            res_rows.append({"x_m": x + 1e-12, "y_m": y, "z_m": 0, "strategy": name,
                             "threshold_dbm": "", "power_dbm": pw(value), "measured_dbm": "",
                             "trials": ""})
    for a_i, algo in enumerate(algorithms):
        for thr in thresholds:
            for p_i, (x, y) in enumerate(_positions()):
                # Trial-by-trial search: keep a candidate when it is not worse than the reference.
                ref = _off_dbm(x, y) + rng.normal(0, 0.3)
                n_trials = 5 + (p_i * 7 + a_i * 3) % 20
                for trial in range(1, n_trials + 1):
                    meas = ref + rng.normal(0.8 + 0.1 * (thr + 75), 2.0)
                    worse = meas < ref
                    trace_rows.append({
                        "strategy": algo, "threshold_dbm": thr, "position_index": p_i, "x_m": x,
                        "y_m": y, "z_m": 0, "trial": trial, "candidate": f"G{1 + trial % 2}_{trial % 13}",
                        "worse": int(worse), "measured_dbm": f"{meas:.3f}",
                        "reference_dbm": f"{ref:.3f}", "kept": int(not worse),
                        "power_dbm": pw(meas - 0.2),
                    })
                    if not worse:
                        ref = meas
                res_rows.append({"x_m": x, "y_m": y, "z_m": 0, "strategy": algo,
                                 "threshold_dbm": thr, "power_dbm": pw(ref - 0.2),
                                 "measured_dbm": f"{ref:.3f}", "trials": n_trials})
    out.mkdir(parents=True, exist_ok=True)
    with (out / "results.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, RESULTS_HEADER)
        w.writeheader()
        w.writerows(res_rows)
    with (out / "trace.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, TRACE_HEADER)
        w.writeheader()
        w.writerows(trace_rows)


def assert_png(path: Path) -> None:
    assert path.is_file(), path
    assert path.read_bytes()[:8] == PNG_MAGIC
    assert path.stat().st_size > 5_000, (path, path.stat().st_size)
    img = mpimg.imread(path)
    h, w = img.shape[:2]
    assert h > 200 and w > 300
    # Not a blank canvas: a real figure has many distinct pixel values.
    rgba = (img[..., :3] * 255).astype(np.uint32)
    packed = (rgba[..., 0] << 16) | (rgba[..., 1] << 8) | rgba[..., 2]
    assert np.unique(packed).size > 50


BASE_FIGS = ["fig6_mc_vs_algorithm1", "fig7_thresholds", "fig8_row", "fig9_histograms",
             "optimum_map", "convergence"]
MULTI_FIGS = ["gap_cdf", "power_vs_trial"]


def test_full_run_single_algorithm_writes_paper_figures(tmp_path: Path) -> None:
    write_run(tmp_path)
    paths = plots.plot_results(tmp_path)
    assert [p.stem for p in paths] == BASE_FIGS
    for p in paths:
        assert p.parent == tmp_path / "figures"
        assert_png(p)
    # Only one feedback algorithm: the comparison figures are skipped, not drawn empty.
    for name in MULTI_FIGS:
        assert not (tmp_path / "figures" / f"{name}.png").exists()


def test_two_algorithms_add_comparison_figures(tmp_path: Path, monkeypatch) -> None:
    from ris_testbed.figure_format import figure_path

    real_save = plots._save

    def save(fig, path, *args):
        # the paper's figures draw Algorithm 1 alone (plots.PRIMARY_ALGORITHM): rendering them is the
        # test above's; here they are built (and closed), and the comparison figures rendered
        if path.stem in MULTI_FIGS:
            return real_save(fig, path, *args)
        plt.close(fig)
        return figure_path(path)

    monkeypatch.setattr(plots, "_save", save)
    write_run(tmp_path, thresholds=[-70.0, -65.0], algorithms=["algorithm1", "codebook"])
    paths = plots.plot_results(tmp_path, row_x_m=0.5)
    assert [p.stem for p in paths] == BASE_FIGS + MULTI_FIGS
    assert plt.get_fignums() == []  # every figure closed: a long session must not leak memory
    for p in paths:
        if p.stem in MULTI_FIGS:
            assert_png(p)


def test_single_threshold_skips_fig7_only(tmp_path: Path, monkeypatch) -> None:
    from ris_testbed import plots_base
    from ris_testbed.figure_format import figure_path

    def touch(fig, path, **kw):  # which figures are drawn is what this test reads: an empty file each
        path = figure_path(path)
        path.touch()
        return path

    monkeypatch.setattr(plots_base, "save_figure", touch)
    write_run(tmp_path, thresholds=[-65.0])
    paths = plots.plot_results(tmp_path)
    stems = [p.stem for p in paths]
    assert "fig7_thresholds" not in stems
    assert not (tmp_path / "figures" / "fig7_thresholds.png").exists()
    assert stems == [s for s in BASE_FIGS if s != "fig7_thresholds"]


def test_empty_power_column_falls_back_to_measured(tmp_path: Path) -> None:
    write_run(tmp_path, model_power=False)
    res = plots.read_results(tmp_path / "results.csv")
    s = res.get("algorithm1", -70.0)
    assert s is not None and s.source == "measured"
    assert np.isnan(s.power_dbm).all()
    np.testing.assert_array_equal(s.value_dbm, s.measured_dbm)
    # References have neither column on hardware-style rows, so they count as absent.
    assert res.get("mc") is None and res.get("off") is None
    # The written measured value for the first position, read back through the grid.
    with (tmp_path / "results.csv").open() as f:
        first = next(r for r in csv.DictReader(f)
                     if r["strategy"] == "algorithm1" and r["threshold_dbm"] == "-70.0")
    g = res.grid(s)
    ix = XS_M.index(round(float(first["x_m"]), 2))
    iy = YS_M.index(round(float(first["y_m"]), 2))
    assert g[iy, ix] == pytest.approx(float(first["measured_dbm"]))

    paths = plots.plot_results(tmp_path)
    stems = {p.stem for p in paths}
    # Maps of the algorithm from measurements still appear; mc/off/optimum-based ones are skipped.
    assert {"fig7_thresholds", "fig9_histograms", "convergence"} <= stems
    assert "fig6_mc_vs_algorithm1" not in stems and "optimum_map" not in stems
    for p in paths:
        assert_png(p)


def test_partial_power_column_mixes_per_row(tmp_path: Path) -> None:
    (tmp_path / "results.csv").write_text(
        ",".join(RESULTS_HEADER) + "\n"
        "0.1,0.0,0,algorithm1,-70,-60.5,-61.0,3\n"
        "0.1,0.1,0,algorithm1,-70,,-62.0,4\n"
    )
    s = plots.read_results(tmp_path / "results.csv").get("algorithm1", -70.0)
    assert s is not None
    np.testing.assert_allclose(s.value_dbm, [-60.5, -62.0])
    assert s.source == "model+measured"


def test_grid_inferred_from_unique_values(tmp_path: Path) -> None:
    write_run(tmp_path, thresholds=[-70.0])
    res = plots.read_results(tmp_path / "results.csv")
    # x was written with +1e-12 noise for references; it must not double the columns.
    np.testing.assert_allclose(res.x_grid_m, XS_M)
    np.testing.assert_allclose(res.y_grid_m, YS_M)
    off = res.get("off")
    assert off is not None
    g = res.grid(off)
    assert g.shape == (5, 4)
    expected = np.array([[_off_dbm(x, y) for x in XS_M] for y in YS_M])
    np.testing.assert_allclose(g, expected, atol=1e-3)


def test_missing_position_is_a_hole_not_a_crash(tmp_path: Path, monkeypatch) -> None:
    from ris_testbed.figure_format import figure_path

    def built_only(fig, path, *args):  # which figures are drawn is what this test reads, not their pixels
        plt.close(fig)
        return figure_path(path)

    monkeypatch.setattr(plots, "_save", built_only)
    write_run(tmp_path, thresholds=[-70.0, -65.0])
    lines = (tmp_path / "results.csv").read_text().splitlines()
    # Drop algorithm1 at one position for one threshold.
    victim = next(i for i, ln in enumerate(lines) if ",algorithm1,-70.0," in ln)
    del lines[victim]
    (tmp_path / "results.csv").write_text("\n".join(lines) + "\n")
    res = plots.read_results(tmp_path / "results.csv")
    s = res.get("algorithm1", -70.0)
    assert s is not None
    assert np.isnan(res.grid(s)).sum() == 1
    assert "fig7_thresholds" in {p.stem for p in plots.plot_results(tmp_path)}


def test_only_off_strategy_and_no_trace(tmp_path: Path) -> None:
    _write_off_only(tmp_path)
    paths = plots.plot_results(tmp_path)
    assert [p.stem for p in paths] == ["fig9_histograms"]
    assert_png(paths[0])


def test_empty_directory_writes_nothing(tmp_path: Path) -> None:
    assert plots.plot_results(tmp_path) == []


def test_missing_columns_do_not_crash(tmp_path: Path) -> None:
    # A foreign CSV with no power columns at all.
    (tmp_path / "results.csv").write_text("x_m,y_m,strategy\n0.1,0.2,off\n0.2,0.2,mc\n")
    (tmp_path / "trace.csv").write_text("strategy,trial\nalgorithm1,1\n")
    assert plots.plot_results(tmp_path) == []


def test_kept_after_follows_feedback() -> None:
    # Trigger -80; trial 1 better (kept), trial 2 worse (reverted), trial 3 better (kept).
    tr = plots.Trace(
        strategy="algorithm1", threshold_dbm=-70.0, position_index=0, x_m=0.0, y_m=0.0,
        trial=np.array([1.0, 2.0, 3.0]), candidate=["G1_1", "G1_2", "G1_3"],
        kept=np.array([True, False, True]),
        measured_dbm=np.array([-76.0, -79.0, -72.0]),
        reference_dbm=np.array([-80.0, -76.0, -76.0]),
        power_dbm=np.full(3, np.nan),
    )
    assert tr.trigger_dbm == -80.0
    np.testing.assert_array_equal(tr.kept_after_dbm(), [-80.0, -76.0, -76.0, -72.0])


def test_read_trace_groups_and_sorts(tmp_path: Path) -> None:
    rows = [
        # Out of order on purpose; `kept` empty on one row falls back to "not worse".
        ["algorithm1", "-70", "3", "0.9", "0.1", "0", "2", "G1_2", "1", "-80", "-75", "0", ""],
        ["algorithm1", "-70", "3", "0.9", "0.1", "0", "1", "G1_1", "0", "-75", "-78", "", ""],
        ["algorithm1", "-65", "3", "0.9", "0.1", "0", "1", "G1_1", "1", "-90", "-78", "0", ""],
    ]
    path = tmp_path / "trace.csv"
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(TRACE_HEADER)
        w.writerows(rows)
    traces = {(t.threshold_dbm, t.position_index): t for t in plots.read_trace(path)}
    assert set(traces) == {(-70.0, 3), (-65.0, 3)}
    t = traces[(-70.0, 3)]
    np.testing.assert_array_equal(t.trial, [1, 2])
    assert t.candidate == ["G1_1", "G1_2"]
    np.testing.assert_array_equal(t.kept, [True, False])
    assert t.trigger_dbm == -78.0


def _trace(thr: float, pos: int, n: int, strategy: str = "algorithm1") -> plots.Trace:
    z = np.zeros(n)
    return plots.Trace(strategy, thr, pos, 0.0, 0.0, np.arange(1.0, n + 1), [""] * n,
                       np.ones(n, bool), z, z, z)


def test_pick_convergence_trace_most_trials_at_lowest_threshold() -> None:
    traces = [
        _trace(-65.0, 0, 50),  # more trials, but not the lowest threshold
        _trace(-70.0, 1, 10),
        _trace(-70.0, 2, 12),
        _trace(-70.0, 4, 12),  # tie with position 2: lowest index wins
        _trace(-75.0, 5, 99, strategy="codebook"),  # other algorithm ignored
    ]
    picked = plots.pick_convergence_trace(traces)
    assert picked is not None
    assert (picked.threshold_dbm, picked.position_index) == (-70.0, 2)
    assert plots.pick_convergence_trace([_trace(-70.0, 0, 3, "codebook")]) is None


def _write_off_only(out: Path) -> None:
    with (out / "results.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(RESULTS_HEADER)
        for x, y in _positions():
            w.writerow([x, y, 0, "off", "", f"{_off_dbm(x, y):.2f}", "", ""])


def test_cli_plot_subcommand(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _write_off_only(tmp_path)
    parser = argparse.ArgumentParser(prog="ris-testbed")
    sub = parser.add_subparsers(dest="command", required=True)
    plot_command.register(sub)
    args = parser.parse_args(["plot", str(tmp_path), "--row-x-m", "0.34"])
    assert args.row_x_m == 0.34
    assert args.func(args) == 0
    # Unconfigured structlog also prints to stdout; the handler's own lines are the PNG paths.
    printed = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith(str(tmp_path))]
    assert printed == [str(tmp_path / "figures" / "fig9_histograms.png")]
    assert Path(printed[0]).is_file()

    missing = parser.parse_args(["plot", str(tmp_path / "nope")])
    assert missing.func(missing) != 0
    empty = tmp_path / "empty"
    empty.mkdir()
    args = parser.parse_args(["plot", str(empty)])
    assert args.func(args) != 0


def test_values_are_finite_in_synthetic_run(tmp_path: Path) -> None:
    # Guards the fixture itself: every strategy written has a finite value everywhere.
    write_run(tmp_path, thresholds=[-70.0])
    res = plots.read_results(tmp_path / "results.csv")
    for s in res.series.values():
        assert np.isfinite(s.value_dbm).all(), s.strategy
        assert not math.isnan(s.x_m.sum())
