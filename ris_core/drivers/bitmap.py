"""Element id -> board cell mapping (``bit_map`` in a RIS driver's config).

A board has ``board_cells`` addressable cells (256 on the OpenSourceRIS 16x16 board, 256 per
OpenRIS tile). The layout may use fewer: the paper's 127-element hexagon on the 256-cell board
uses a subset, and the unused cells are driven with 0. Three forms:

``identity`` (the default of most drivers)
    element k in layout order (0-based) -> cell k.
a preset name a driver offers (``presets`` of ``build_bit_map``)
    element k -> ``preset(board_cells)[k]``; e.g. OpenRIS's ``openris_matlab``, the authors'
    MATLAB orientation (see ``OPENRIS_PRESETS``).
a list of cell indices
    ``[c_0, c_1, ...]``, one per element in layout order; distinct, each in [0, board_cells).
``{rows: R, cols: C, order: row_major}``
    automatic placement of the layout on an R x C grid (cell = row * C + col for ``row_major``,
    col * R + row for ``column_major``). The RIS plane is the layout's yz-plane seen from the front
    (+x): grid columns run along +y (left to right), grid rows along -z (row 0 at the top). Rows of
    the layout are its distinct z values; the row pitch is the smallest gap between them and the
    column pitch the smallest spacing inside a row, so a square lattice lands cell for cell and a
    hexagonal one lands with every other row shifted by half a cell. The layout's bounding box is
    centred on the grid (rounded down to whole cells), then each element, top row first and left
    to right, takes the nearest free cell; a tie goes to the lower cell index. The result is
    deterministic and one-to-one; a layout wider or taller than the grid is an error. ``order``
    may also name a preset: grid cell (row, col) is then preset element ``row * 16 + col`` (the
    presets are defined on 16-wide tiles, so ``cols`` is at most 16).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ris_core.drivers import DriverArgumentError

__all__ = ["BitMap", "build_bit_map", "grid_cells", "OPENRIS_PRESETS", "openris_matlab_cells", "openris_wire_cells"]

_TOL = 1e-3  # relative to the smallest element distance
_PRESET_COLS = 16  # presets are defined on 16 x 16 tiles


def openris_matlab_cells(board_cells: int) -> np.ndarray:
    """The authors' orientation: ``c1 = mapbits_singletile(fliplr(conf))`` (jimrains/OpenRIS
    ``control/examples/sendset.m``), element k = ``conf(i, j)`` with (i, j) = divmod(k % 256, 16).

    Worked out from ``mapbits_singletile.m``: ``fliplr`` mirrors the columns (j -> 15 - j), the
    transpose ``g.'`` swaps rows and columns, and the final ``rot90(rot90(.))`` turns the 16 x 32
    bit matrix by 180 degrees. Net effect: element (i, j) lands on wire row j, column pair 15 - i.
    The 180-degree turn also swaps the two bits of each pair, which exactly undoes the
    ``1, 3, 2, 4`` relabelling that ``mapbits_singletile`` applies before ``int2bit``, so the
    authors' value v (1..4) is control code v - 1 with the driver's MSB-first pair encoding: the
    mapping is a pure cell permutation. Tiles follow one another (element k on tile k // 256).
    """
    k = np.arange(board_cells, dtype=np.intp)
    tile, m = np.divmod(k, 256)
    i, j = np.divmod(m, 16)
    return (tile * 256 + j * 16 + (15 - i)).astype(np.intp)


def openris_wire_cells(board_cells: int) -> np.ndarray:
    """The wire order: element (r, c) on wire row r, column pair c (what ``identity`` gives)."""
    return np.arange(board_cells, dtype=np.intp)


# name -> (cells for a board of n cells, one-line description for the start-up log)
Preset = tuple[Callable[[int], np.ndarray], str]
OPENRIS_PRESETS: dict[str, Preset] = {
    "openris_matlab": (openris_matlab_cells,
                       "authors' MATLAB mapbits_singletile(fliplr(conf)): element (i, j) -> wire row j, pair 15 - i"),
    "openris_wire": (openris_wire_cells, "wire order: element (r, c) -> wire row r, pair c"),
}


@dataclass(frozen=True)
class BitMap:
    """Where each element of the layout sits on the board.

    ``cells[k]`` is the board cell of element k (layout order). ``fixed`` is False for an
    ``identity`` map built without a layout: it then accepts any number of elements up to
    ``board_cells``.
    """

    cells: np.ndarray  # (M,) intp
    board_cells: int
    fixed: bool = True
    description: str = "identity"

    @property
    def num_elements(self) -> int | None:
        return len(self.cells) if self.fixed else None

    def _cells_for(self, n: int) -> np.ndarray:
        if self.fixed:
            if n != len(self.cells):
                raise ValueError(f"expected {len(self.cells)} element states, got {n}")
            return self.cells
        if n > self.board_cells:
            raise ValueError(f"{n} element states do not fit on a board of {self.board_cells} cells")
        return self.cells[:n]

    def to_board(self, values: Sequence[int] | np.ndarray) -> np.ndarray:
        """Board cell values (unused cells 0) from one value per element in layout order."""
        v = np.asarray(values, dtype=np.int64).reshape(-1)
        board = np.zeros(self.board_cells, dtype=np.int64)
        board[self._cells_for(len(v))] = v
        return board

    def from_board(self, board: Sequence[int] | np.ndarray, n: int | None = None) -> np.ndarray:
        """Per-element values (layout order) read off a board; ``n`` elements for a non-fixed map."""
        b = np.asarray(board, dtype=np.int64).reshape(-1)
        if len(b) != self.board_cells:
            raise ValueError(f"expected {self.board_cells} board cells, got {len(b)}")
        cells = self.cells if self.fixed else self.cells[: (self.board_cells if n is None else n)]
        return b[cells]


def _as_int(key: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        if isinstance(value, float) and value.is_integer():
            return int(value)
        raise DriverArgumentError(key, f"must be an integer, got {value!r}")
    return int(value)


def build_bit_map(spec: Any, *, board_cells: int, layout: Any = None, key: str = "bit_map",
                  presets: Mapping[str, Preset] | None = None, default_order: str = "row_major") -> BitMap:
    """Validate a ``bit_map`` config value against a board and (optionally) the layout.

    ``layout`` is anything with ``positions_m`` (M x 3) and ``element_ids``; it is needed for the
    grid form and makes the other forms check the element count. ``presets`` are the named
    mappings the driver offers besides ``identity``; ``default_order`` is the grid form's order
    when the config gives none (a preset name or ``row_major``).
    """
    presets = dict(presets or {})
    m = None if layout is None else len(layout.element_ids)
    if isinstance(spec, str) and spec in presets:
        fn, text = presets[spec]
        cells = np.asarray(fn(board_cells), dtype=np.intp)
        if m is None:
            return BitMap(cells, board_cells, fixed=False, description=f"{spec} ({text})")
        if m > board_cells:
            raise DriverArgumentError(key, f"{spec} needs {m} cells but the board has {board_cells}")
        return BitMap(cells[:m], board_cells, description=f"{spec} ({text})")
    if spec is None or spec == "identity":
        if m is None:
            return BitMap(np.arange(board_cells, dtype=np.intp), board_cells, fixed=False)
        if m > board_cells:
            raise DriverArgumentError(key, f"identity needs {m} cells but the board has {board_cells}")
        return BitMap(np.arange(m, dtype=np.intp), board_cells)
    if isinstance(spec, str):
        names = ", ".join(["identity", *presets])
        raise DriverArgumentError(key, f"unknown mapping {spec!r} ({names}, a list of cell indices, "
                                       "or {rows, cols, order})")
    if isinstance(spec, Mapping):
        return _grid_map(spec, board_cells=board_cells, layout=layout, key=key, presets=presets,
                         default_order=default_order)
    if isinstance(spec, (list, tuple, np.ndarray)):
        cells = [_as_int(f"{key}[{i}]", c) for i, c in enumerate(spec)]
        if m is not None and len(cells) != m:
            raise DriverArgumentError(key, f"has {len(cells)} entries but the layout has {m} elements")
        seen: dict[int, int] = {}
        for i, c in enumerate(cells):
            if not 0 <= c < board_cells:
                raise DriverArgumentError(f"{key}[{i}]", f"cell {c} is out of range 0..{board_cells - 1}")
            if c in seen:
                raise DriverArgumentError(f"{key}[{i}]", f"cell {c} is already used by entry {seen[c]}")
            seen[c] = i
        return BitMap(np.asarray(cells, dtype=np.intp), board_cells, description="list")
    raise DriverArgumentError(key, f"must be identity, a list of cell indices or a mapping, got {spec!r}")


def _grid_map(spec: Mapping, *, board_cells: int, layout: Any, key: str,
              presets: Mapping[str, Preset], default_order: str) -> BitMap:
    unknown = set(spec) - {"rows", "cols", "order"}
    if unknown:
        raise DriverArgumentError(f"{key}.{sorted(unknown)[0]}", "unknown key (expected one of: rows, cols, order)")
    for name in ("rows", "cols"):
        if name not in spec:
            raise DriverArgumentError(f"{key}.{name}", "missing")
    rows = _as_int(f"{key}.rows", spec["rows"])
    cols = _as_int(f"{key}.cols", spec["cols"])
    if rows < 1 or cols < 1:
        raise DriverArgumentError(key, f"rows and cols must be >= 1, got {rows} x {cols}")
    order = spec.get("order", default_order)
    orders = ("row_major", "column_major", *presets)
    if not isinstance(order, str) or order not in orders:
        names = f"{', '.join(orders[:-1])} or {orders[-1]}"
        raise DriverArgumentError(f"{key}.order", f"must be {names}, got {order!r}")
    if order in presets and (cols > _PRESET_COLS or rows * _PRESET_COLS > board_cells):
        raise DriverArgumentError(key, f"order {order} places grid row r, column c on preset element "
                                       f"r * 16 + c: cols must be <= 16 and rows * 16 <= {board_cells}")
    if rows * cols > board_cells:
        raise DriverArgumentError(key, f"a {rows} x {cols} grid has more cells than the board ({board_cells})")
    if layout is None:
        raise DriverArgumentError(key, "the grid form needs the RIS layout, which this program does not supply")
    positions = np.asarray(layout.positions_m, dtype=float)
    try:
        rc = grid_cells(positions, rows, cols)
    except ValueError as exc:
        raise DriverArgumentError(key, str(exc)) from None
    r, c = rc[:, 0], rc[:, 1]
    if order in presets:
        fn, text = presets[order]
        cells = np.asarray(fn(board_cells), dtype=np.intp)[r * _PRESET_COLS + c]
        return BitMap(cells, board_cells, description=f"{rows}x{cols} grid, {order} ({text})")
    cells = r * cols + c if order == "row_major" else c * rows + r
    return BitMap(cells.astype(np.intp), board_cells, description=f"{rows}x{cols} {order}")


def _levels(v: np.ndarray, tol: float) -> np.ndarray:
    """Integer level of each value: values closer than ``tol`` share a level (sorted ascending)."""
    order = np.argsort(v, kind="stable")
    level = np.zeros(len(v), dtype=np.int64)
    current = 0
    for prev, idx in zip(order[:-1], order[1:]):
        if v[idx] - v[prev] > tol:
            current += 1
        level[idx] = current
    return level


def grid_cells(positions_m: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """(row, col) of each element on a rows x cols grid; see the module docstring for the rule."""
    yz = np.asarray(positions_m, dtype=float)[:, 1:3]
    n = len(yz)
    if n == 0:
        raise ValueError("the layout has no elements")
    if n > rows * cols:
        raise ValueError(f"{n} elements do not fit on a {rows} x {cols} grid")
    if n == 1:
        return np.array([[(rows - 1) // 2, (cols - 1) // 2]])
    diff = yz[:, None, :] - yz[None, :, :]
    dist = np.hypot(diff[..., 0], diff[..., 1])
    np.fill_diagonal(dist, np.inf)
    d_min = float(dist.min())
    if d_min <= 0:
        raise ValueError("two elements share a position")
    tol = _TOL * d_min
    z_level = _levels(-yz[:, 1], tol)  # 0 = top row
    z_values = np.array([yz[z_level == k, 1].mean() for k in range(z_level.max() + 1)])
    row_pitch = float(np.min(-np.diff(z_values))) if len(z_values) > 1 else None
    col_pitch = math.inf
    for k in range(z_level.max() + 1):
        y = np.sort(yz[z_level == k, 0])
        if len(y) > 1:
            col_pitch = min(col_pitch, float(np.min(np.diff(y))))
    if not math.isfinite(col_pitch):
        col_pitch = row_pitch  # a single column
    if row_pitch is None:
        row_pitch = col_pitch  # a single row
    col_f = (yz[:, 0] - yz[:, 0].min()) / col_pitch
    row_f = (yz[:, 1].max() - yz[:, 1]) / row_pitch
    width, height = int(round(col_f.max())) + 1, int(round(row_f.max())) + 1
    if width > cols or height > rows:
        raise ValueError(f"the layout spans {height} rows x {width} columns; the grid has {rows} x {cols}")
    col_f = col_f + (cols - width) // 2
    row_f = row_f + (rows - height) // 2
    grid_r, grid_c = np.divmod(np.arange(rows * cols), cols)
    taken = np.zeros(rows * cols, dtype=bool)
    out = np.empty((n, 2), dtype=np.int64)
    for i in np.lexsort((col_f, row_f)):  # top row first, left to right
        d2 = (grid_r - row_f[i]) ** 2 + (grid_c - col_f[i]) ** 2
        d2 = np.round(d2, 9)  # so that exact half-cell ties compare equal
        d2[taken] = np.inf
        cell = int(np.argmin(d2))
        taken[cell] = True
        out[i] = (grid_r[cell], grid_c[cell])
    return out
