"""Figures of the RIS itself: its layout (paper Fig. 3) and the configuration kept at a position.

``draw_layout`` numbers every element at its place, coloured by subgroup; ``draw_configuration``
colours each element by its state (the live view's colours) and, beside it, marks the elements a
position's adaptation changed. ``plot_results`` (ris_testbed/plots.py) draws both for a run
directory with a layout in its config.yaml (and a ``kept.csv`` for the configuration).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .plots_base import Skip, plt, save_titled


if TYPE_CHECKING:
    from .plots_data import Results, Trace

__all__ = ["STATE_COLOURS", "configuration_at", "draw_configuration", "draw_layout", "read_kept"]


def _number_elements(ax, element_ids, yz_cm: np.ndarray) -> None:
    """Each element's number at its centre. Out of the layout: the numbers lie inside the axes,
    and measuring hundreds of them for the constrained layout and the tight bounding box cost
    seconds a figure (most of ``demo``'s drawing time) without moving anything."""
    # Measured (demo's 127 elements): layout + kept figures 2.9 -> 1.4 s CPU, same pixels.
    for eid, (y, z) in zip(element_ids, yz_cm, strict=True):
        ax.text(y, z, str(eid), ha="center", va="center", fontsize=5.5, in_layout=False)


def draw_layout(layout, path: Path, *, save=save_titled) -> Path:
    """The RIS as the paper draws it (Fig. 3, Tables I-II): every element at its place on the
    surface with its number, one panel per group set, coloured by subgroup."""
    yz = np.asarray(layout.positions_m, dtype=float)[:, 1:3] * 100.0
    sets = layout.group_sets or [[list(layout.element_ids)]]
    fig, axes = plt.subplots(1, len(sets), figsize=(5.2 * len(sets), 5.4), squeeze=False,
                             constrained_layout=True)
    cmap = plt.get_cmap("tab20")
    big = layout.num_elements > 400  # numbers would overlap: subgroups only
    for j, (ax, group_set) in enumerate(zip(axes[0], sets, strict=True)):
        colour = np.zeros(layout.num_elements, dtype=int)
        for k, members in enumerate(group_set):
            colour[layout.indices(members)] = k
        ax.scatter(yz[:, 0], yz[:, 1], c=[cmap(k % 20) for k in colour], s=9000 / max(layout.num_elements, 60),
                   edgecolors="0.3", linewidths=0.4)
        if not big:
            _number_elements(ax, layout.element_ids, yz)
        ax.set_aspect("equal")
        ax.set_xlabel("y on the surface (cm)")
        ax.set_ylabel("z on the surface (cm)")
        ax.set_title(f"group set {j + 1}: {len(group_set)} subgroups G{j + 1}_1..G{j + 1}_{len(group_set)}",
                     fontsize=10)
    fig.suptitle(f"RIS layout {layout.name}: {layout.num_elements} elements, numbered, coloured by subgroup")
    return save(fig, path)


# The live view's colours for element states (ris_testbed/watch/static/app.js), so a figure and the
# page show a configuration alike.
STATE_COLOURS = ("#1e88e5", "#fdd835", "#43a047", "#e53935", "#8e24aa", "#00acc1", "#fb8c00", "#6d4c41",
                 "#3949ab", "#c0ca33", "#d81b60", "#00897b", "#5e35b1", "#f4511e", "#546e7a", "#7cb342")


def read_kept(path: Path) -> list[tuple[int, np.ndarray]]:
    """``kept.csv`` as (position index, states) in file order; malformed rows are skipped."""
    from ris_core.net.telemetry import decode_states

    out = []
    with path.open(newline="") as f:
        for row in csv.DictReader(f):
            try:
                out.append((int(row["position_index"]), decode_states(row["kept"])))
            except (KeyError, TypeError, ValueError):
                continue
    return out


def configuration_at(kept: list[tuple[int, np.ndarray]], position_index: int):
    """(states kept at ``position_index``, the states before its own adaptation or None, the
    position the configuration was chosen at): the last row at or before the position."""
    rows = [(p, s) for p, s in kept if p <= position_index]
    if not rows:
        return None, None, None
    p, states = rows[-1]
    before = next((s for q, s in reversed(rows[:-1]) if not np.array_equal(s, states)), None) \
        if p == position_index else None
    return states, before, p


def _element_patches(layout, yz_cm: np.ndarray) -> list:
    """One patch per element in its real shape and size: the cell of its lattice (hexagon,
    square) or, for a free layout, a disc of 0.45 times the nearest-neighbour distance."""
    from matplotlib.patches import Circle, Rectangle, RegularPolygon

    n = len(yz_cm)
    if n > 1:
        sample = yz_cm if n <= 3000 else yz_cm[:3000]
        d2 = ((sample[:, None, :] - sample[None, :, :]) ** 2).sum(-1)
        d2[np.diag_indices(len(sample))] = np.inf
        d = float(np.sqrt(d2.min()))
    else:
        d = 1.0
    if layout.lattice == "hexagonal":
        # pointy-top cells: neighbours at distance d along the horizontal, circumradius d/sqrt(3)
        return [RegularPolygon((y, z), 6, radius=0.97 * d / math.sqrt(3)) for y, z in yz_cm]
    if layout.lattice == "rectangular":
        s = 0.94 * d
        return [Rectangle((y - s / 2, z - s / 2), s, s) for y, z in yz_cm]
    return [Circle((y, z), 0.45 * d) for y, z in yz_cm]


def draw_configuration(layout, states: np.ndarray, path: Path, *, num_states: int, title: str,
                       before: np.ndarray | None = None, save=save_titled) -> Path:
    """The RIS with each element coloured by its state in ``states``; with ``before``, a second
    panel marks the elements the adaptation at this position changed."""
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Patch

    yz = np.asarray(layout.positions_m, dtype=float)[:, 1:3] * 100.0
    panels = 1 if before is None else 2
    fig, axes = plt.subplots(1, panels, figsize=(5.6 * panels, 5.6), squeeze=False, constrained_layout=True)
    colours = [STATE_COLOURS[int(k) % len(STATE_COLOURS)] for k in states]
    faces = [colours]
    if before is not None:
        changed = np.asarray(states) != np.asarray(before)
        faces.append(["#ff6f00" if c else "#eceff1" for c in changed])
    for ax, face in zip(axes[0], faces):
        ax.add_collection(PatchCollection(_element_patches(layout, yz), facecolors=face, edgecolors="0.3",
                                          linewidths=0.4))
        if layout.num_elements <= 400:
            _number_elements(ax, layout.element_ids, yz)
        ax.autoscale_view()
        ax.set_aspect("equal")
        ax.set_xlabel("y on the surface (cm)")
        ax.set_ylabel("z on the surface (cm)")
    counts = np.bincount(np.asarray(states, dtype=int), minlength=num_states)
    axes[0][0].legend(handles=[Patch(facecolor=STATE_COLOURS[k % len(STATE_COLOURS)], edgecolor="0.3",
                                     label=f"state {k}: {counts[k]}") for k in range(num_states)],
                      loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8, frameon=False)
    axes[0][0].set_title("kept configuration", fontsize=10)
    if before is not None:
        axes[0][1].set_title(f"{int(faces[1].count('#ff6f00'))} elements changed by this position's adaptation",
                             fontsize=10)
    fig.suptitle(title)
    return save(fig, path, layout.name)


def _kept_figure(res: Results, fig_dir: Path, row_x_m: float, traces: list[Trace], *, save=save_titled) -> Path:
    if res.layout is None or not res.kept:
        raise Skip("needs kept.csv (a ue-agent run) and the run's config.yaml")
    if res.kept_position is None:
        position = res.kept[-1][0]  # the last position where the configuration changed
    else:
        position = res.kept_position
    states, before, chosen_at = configuration_at(res.kept, position)
    if states is None:
        raise Skip(f"no configuration is recorded at or before position {position}")
    if states.size != res.layout.num_elements:
        raise Skip("kept.csv is of another RIS than the run's layout")
    where = ""
    if res.positions_m is not None and 0 <= position < len(res.positions_m):
        x, y = res.positions_m[position][:2]
        where = f" (x = {x * 100:.0f} cm, y = {y * 100:.0f} cm)"
    since = "" if chosen_at == position else f", chosen at position {chosen_at}"
    title = f"Configuration kept at position {position}{where}{since}"
    return draw_configuration(res.layout, states, fig_dir / "kept_configuration.png", num_states=res.num_states,
                              title=title, before=before, save=save)


def _layout_figure(res: Results, fig_dir: Path, row_x_m: float, traces: list[Trace], *, save=save_titled) -> Path:
    if res.layout is None:
        raise Skip("needs the run's config.yaml naming a layout")
    return draw_layout(res.layout, fig_dir / "layout.png", save=save)
