"""The configuration kept at a position: kept.csv from the ue-agent, drawn on the RIS by `plot`."""

import json

import numpy as np

from daemon_harness import small_config, start_all
from ris_core.net.telemetry import encode_states
from ris_testbed.cli import main
from ris_testbed.plots import configuration_at, read_kept


def _render_only_the_kept_figure(monkeypatch) -> None:
    """`plot` still builds every figure and prints every path, but only kept_configuration (the
    figure under test) is rendered to a file: the others' rendering is tests/test_plots.py's and
    tests/test_run_figures.py's, and here it was nine seconds of two full `plot` runs."""
    import matplotlib.pyplot as plt

    from ris_testbed import plots
    from ris_testbed.figure_format import figure_path

    real_save = plots._save

    def save(fig, path, *args):
        if path.stem == "kept_configuration":
            return real_save(fig, path, *args)
        plt.close(fig)
        return figure_path(path)

    monkeypatch.setattr(plots, "_save", save)


def test_kept_csv_gives_the_configuration_at_each_position_and_plot_draws_it(tmp_path, capsys, monkeypatch):
    cfg = small_config()
    cfg["scan"].update(points=[4, 5], step_m=0.05)
    _, d = start_all(tmp_path, cfg, threshold=-60.0)
    with d:
        assert d.wait("ue_agent", 120) == 0
    out = tmp_path / "out"
    kept = read_kept(out / "kept.csv")
    trials = {}
    for line in (out / "results.csv").read_text().splitlines()[1:]:
        trials[len(trials)] = int(line.rsplit(",", 1)[1])
    adapted = [p for p, n in trials.items() if n > 0]
    assert adapted, "the scan should adapt somewhere at -60 dBm"
    # a row at the first position, then one wherever an adaptation kept another configuration
    assert kept[0][0] == 0 and {p for p, _ in kept[1:]} <= set(adapted)
    last = json.loads((out / "kept.json").read_text())
    states, _, _ = configuration_at(kept, last["after_position"])
    assert encode_states(states) == encode_states(last["kept"])
    p = kept[-1][0]
    states, before, chosen = configuration_at(kept, p)
    assert chosen == p and before is not None and (states != before).any()
    # between two changes a position shows the configuration chosen before it
    if p > 0:
        mid, mid_before, mid_chosen = configuration_at(kept, p - 1)
        assert mid_chosen < p and np.array_equal(mid, before)
    _render_only_the_kept_figure(monkeypatch)
    assert main(["plot", str(out), "--position", str(p)]) == 0
    figure = out / "figures" / "kept_configuration.png"
    assert str(figure) in capsys.readouterr().out and figure.stat().st_size > 10_000
    (out / "kept.csv").unlink()  # an older run directory: the other figures still draw, this one not
    assert main(["plot", str(out)]) == 0
    assert "kept_configuration" not in capsys.readouterr().out
