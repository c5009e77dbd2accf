"""What every figure module shares: pyplot (imported on first use), the figures' folder and
resolution, the skip signal, and the one way a figure is written (title naming the RIS layout,
in ``--format``'s format)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from ris_core.extras import require_extra

from .figure_format import save_figure

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["DPI", "FIGURES_SUBDIR", "Skip", "plt", "save_titled"]

FIGURES_SUBDIR = "figures"
DPI = 130


class _Pyplot:
    """pyplot, imported on first use: every ``ris-testbed`` command registers ``plot``, and
    importing matplotlib costs about a second that ``status`` or ``--help`` should not pay."""

    def __getattr__(self, name):
        require_extra(extra="plots", feature="drawing figures")
        import matplotlib

        matplotlib.use("Agg")  # before pyplot: never open a window, works headless
        import matplotlib.pyplot as pyplot

        return getattr(pyplot, name)


plt = _Pyplot()


class Skip(Exception):
    """Raised inside a figure builder when its inputs are absent; logged, never propagated."""


def save_titled(fig: Figure, path: Path, layout: str | None = None) -> Path:
    """Write the figure; ``layout`` (the RIS layout's name) goes into its title, so a figure
    taken out of its run directory still says which surface it shows."""
    if layout:
        head = fig.get_suptitle()
        if head:
            if layout not in head:
                fig.suptitle(f"{head} — RIS {layout}")
        elif fig.axes and layout not in fig.axes[0].get_title():
            ax = fig.axes[0]
            ax.set_title(f"{ax.get_title()} — RIS {layout}", fontsize=10)
    path = save_figure(fig, path, dpi=DPI, bbox_inches="tight")  # in --format's (vector for a paper)
    plt.close(fig)
    return path
