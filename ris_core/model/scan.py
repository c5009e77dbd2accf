"""The stop-and-go scan over the area of interest: the xy table's grid, in the order it is visited."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

__all__ = ["scan_positions"]


def scan_positions(cfg: Mapping) -> np.ndarray:
    """Positions (P, 3) in visiting order.

    The table sweeps y along a row of constant x (as the paper's row x = 92 cm, y = 0..90 cm) and
    steps x between rows; ``serpentine`` reverses every other row so the table never flies back.
    """
    scan = cfg["scan"]
    nx, ny = scan["points"]
    step = scan["step_m"]
    x0, y0, z0 = scan["origin_m"]
    xs = x0 + step * np.arange(nx)
    ys = y0 + step * np.arange(ny)
    out = np.empty((nx * ny, 3))
    for i, x in enumerate(xs):
        row = ys if (scan["order"] == "raster" or i % 2 == 0) else ys[::-1]
        out[i * ny : (i + 1) * ny, 0] = x
        out[i * ny : (i + 1) * ny, 1] = row
        out[i * ny : (i + 1) * ny, 2] = z0
    return np.round(out, 12)
