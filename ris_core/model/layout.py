"""RIS element layouts and their group sets.

A layout is the list of element ids (1-based, as in the paper and in logs), their positions in the
RIS plane and the group sets that feedback algorithms flip. The RIS lies in the yz-plane, faces +x
and is centred at the origin; z is vertical and y horizontal. Seen from the front (+x) y points to
the right and z up.

Group sets are derived from the lattice instead of being typed in: on a hexagonal lattice the lines
along the two lattice directions at +30 and -30 degrees from the vertical (the third direction is
horizontal and unused), on a rectangular lattice the rows and the columns. For the paper's
127-element RIS the derivation reproduces Tables I and II element for element.
"""

from __future__ import annotations

import csv
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ris_core.errors import ConfigError
from ris_core.userfile import MAX_DATA_BYTES, parse_user_yaml, read_user_text

__all__ = ["Layout", "load_layout", "hexagonal_layout", "rectangular_layout", "derive_group_sets"]

# Relative tolerance (in units of the lattice spacing) when recognising a lattice in a layout file.
_LATTICE_TOL = 1e-3


@dataclass(frozen=True)
class Layout:
    """Element ids, positions and group sets of one RIS.

    ``group_sets[j][l]`` is the list of element ids of subgroup G^{j+1}_{l+1}.
    """

    name: str
    element_ids: list[int]
    positions_m: np.ndarray  # (M, 3), same order as element_ids
    group_sets: list[list[list[int]]]
    lattice: str = "custom"  # hexagonal | rectangular | custom
    _index: dict[int, int] = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        self._index.update({eid: i for i, eid in enumerate(self.element_ids)})

    @property
    def num_elements(self) -> int:
        return len(self.element_ids)

    def indices(self, element_ids: list[int]) -> np.ndarray:
        """Positions in layout order of the given element ids."""
        return np.fromiter((self._index[e] for e in element_ids), dtype=np.intp, count=len(element_ids))

    def subgroup_masks(self) -> list[tuple[str, np.ndarray]]:
        """Every subgroup in the paper's order (G1_1 .. G1_L1, G2_1 ..) as (label, boolean mask)."""
        out = []
        for j, group_set in enumerate(self.group_sets):
            for l, members in enumerate(group_set):
                mask = np.zeros(self.num_elements, dtype=bool)
                mask[self.indices(members)] = True
                out.append((f"G{j + 1}_{l + 1}", mask))
        return out


# --- lattice lines -------------------------------------------------------------------------------


def _lines(yz: np.ndarray, direction: np.ndarray, spacing: float) -> list[np.ndarray]:
    """Partition element indices into lines parallel to ``direction``.

    Lines are ordered top to bottom (decreasing z at y = 0) and the elements of each line from the
    top down, which is the order of the paper's tables; a horizontal line (no z extent) is ordered
    left to right instead.
    """
    normal = np.array([-direction[1], direction[0]])
    if normal[1] < 0:  # make the normal point up so that a larger offset is a higher line
        normal = -normal
    offset = yz @ normal / spacing
    # relative to the lowest line, so that half-integer offsets (even counts) never round apart
    key = np.round(offset - offset.min()).astype(np.int64)
    along = yz @ direction
    if direction[1] < 0:
        along = -along
    lines = []
    for k in sorted(set(key.tolist()), reverse=True):
        members = np.flatnonzero(key == k)
        # top to bottom along the line; for horizontal lines (direction z == 0) left to right
        order = np.argsort(-along[members] if abs(direction[1]) > 1e-12 else along[members], kind="stable")
        lines.append(members[order])
    return lines


def _hex_directions() -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors (y, z) of the two slanted lattice directions, +30 and -30 deg from vertical."""
    s, c = math.sin(math.radians(30.0)), math.cos(math.radians(30.0))
    return np.array([s, c]), np.array([-s, c])


def derive_group_sets(
    element_ids: list[int], positions_m: np.ndarray, lattice: str, spacing_m: tuple[float, float]
) -> list[list[list[int]]]:
    """Group sets of a layout on a known lattice (see the module docstring)."""
    yz = np.asarray(positions_m, dtype=float)[:, 1:3]
    ids = np.asarray(element_ids)
    if lattice == "hexagonal":
        d = spacing_m[0]
        perp = d * math.sqrt(3.0) / 2.0  # distance between parallel lattice lines
        sets = [_lines(yz, direction, perp) for direction in _hex_directions()]
    elif lattice == "rectangular":
        dy, dz = spacing_m
        rows = _lines(yz, np.array([1.0, 0.0]), dz)  # constant z, top row first
        cols = _lines(yz, np.array([0.0, -1.0]), dy)  # constant y
        cols = cols[::-1]  # left (smallest y) first
        sets = [rows, cols]
    else:
        raise ValueError(f"no group derivation for lattice {lattice!r}")
    return [[ids[line].tolist() for line in group_set] for group_set in sets]


# --- built-in layouts ----------------------------------------------------------------------------


def hexagonal_layout(rings: int = 6, element_spacing_m: float = 8.7e-3) -> Layout:
    """The paper's hexagonal RIS: element 1 at the centre and rings of 6k elements.

    Ring k starts at the corner on the +y axis (k spacings to the right of the centre) and runs
    counter-clockwise as seen from the front, so element 2 is right of the centre, 3 upper right,
    4 upper left, 5 left, 6 lower left and 7 lower right. With this numbering the derived lattice
    lines are exactly Tables I and II.
    """
    if rings < 1:
        raise ValueError("a hexagonal layout needs at least one ring")
    # axial lattice directions at 0, 60, ..., 300 degrees from +y
    ang = np.radians(np.arange(6) * 60.0)
    unit = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    cells = [np.zeros(2)]
    for k in range(1, rings + 1):
        p = k * unit[0]
        for side in range(6):
            step = unit[(2 + side) % 6]  # walk counter-clockwise along the ring's sides
            for _ in range(k):
                cells.append(p.copy())
                p = p + step
    yz = np.array(cells) * element_spacing_m
    positions = np.column_stack([np.zeros(len(yz)), yz])
    positions[np.abs(positions) < 1e-15] = 0.0
    ids = list(range(1, len(yz) + 1))
    groups = derive_group_sets(ids, positions, "hexagonal", (element_spacing_m, element_spacing_m))
    return Layout(f"hexagonal-{len(ids)}", ids, positions, groups, "hexagonal")


def rectangular_layout(rows: int, cols: int, element_spacing_m: float = 8.7e-3) -> Layout:
    """A rows x cols grid centred at the origin; ids row-major from the top-left seen from the front.

    Group set 1 holds the rows (top first), group set 2 the columns (left first): the row and column
    flipping of Pei et al. 2021.
    """
    if rows < 1 or cols < 1:
        raise ValueError("a rectangular layout needs at least one row and one column")
    r, c = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    y = (c.ravel() - (cols - 1) / 2.0) * element_spacing_m
    z = ((rows - 1) / 2.0 - r.ravel()) * element_spacing_m
    positions = np.column_stack([np.zeros(rows * cols), y, z])
    ids = list(range(1, rows * cols + 1))
    groups = derive_group_sets(ids, positions, "rectangular", (element_spacing_m, element_spacing_m))
    return Layout(f"rectangular-{rows}x{cols}", ids, positions, groups, "rectangular")


# --- layout files ----------------------------------------------------------------------------------


def _detect_lattice(yz: np.ndarray) -> tuple[str, tuple[float, float]] | None:
    """Recognise a hexagonal (horizontal nearest-neighbour direction) or rectangular lattice."""
    if len(yz) < 2:
        return None
    diff = yz[:, None, :] - yz[None, :, :]
    dist = np.hypot(diff[..., 0], diff[..., 1])
    np.fill_diagonal(dist, np.inf)
    d = float(dist.min())
    if d <= 0:
        return None
    rel = yz - yz[0]
    # hexagonal: rel = d (i e0 + j e60) with integers i, j
    j = rel[:, 1] / (d * math.sqrt(3.0) / 2.0)
    i = rel[:, 0] / d - j / 2.0
    if np.all(np.abs(i - np.round(i)) < _LATTICE_TOL * 10) and np.all(np.abs(j - np.round(j)) < _LATTICE_TOL * 10):
        if np.any(np.abs(j - np.round(j)) + np.abs(np.round(j)) > 0.5):  # truly two-dimensional
            return "hexagonal", (d, d)
    # rectangular: independent spacings along y and z
    def spacing(v: np.ndarray) -> float | None:
        u = np.unique(np.round(v / (d * _LATTICE_TOL)) * (d * _LATTICE_TOL))
        if len(u) < 2:
            return d
        step = float(np.min(np.diff(u)))
        k = (v - v.min()) / step
        return step if np.all(np.abs(k - np.round(k)) < _LATTICE_TOL * 10) else None

    dy, dz = spacing(yz[:, 0]), spacing(yz[:, 1])
    if dy is not None and dz is not None:
        return "rectangular", (dy, dz)
    return None


def _read_layout_file(path: Path) -> tuple[list[int], np.ndarray, list[list[list[int]]] | None]:
    src = str(path)
    text = read_user_text(path, "layout file", MAX_DATA_BYTES)
    if path.suffix.lower() in (".yaml", ".yml"):
        doc = parse_user_yaml(text, src)
        if not isinstance(doc, dict) or "elements" not in doc:
            raise ConfigError(f"{src}: a layout file needs a list 'elements' of {{id, position_m}}")
        unknown = set(doc) - {"elements", "group_sets", "name"}
        if unknown:
            raise ConfigError(f"{src}: {sorted(unknown)[0]}: unknown key (expected elements, group_sets, name)")
        ids, pos = [], []
        for k, el in enumerate(doc["elements"] or []):
            if not isinstance(el, dict) or set(el) - {"id", "position_m"} or "id" not in el or "position_m" not in el:
                raise ConfigError(f"{src}: elements[{k}]: needs exactly the keys id and position_m")
            p = el["position_m"]
            if (
                not isinstance(el["id"], int)
                or not isinstance(p, list)
                or len(p) not in (2, 3)
                or not all(isinstance(v, (int, float)) for v in p)
            ):
                raise ConfigError(f"{src}: elements[{k}]: id must be an integer, position_m [y, z] or [x, y, z] in metres")
            ids.append(el["id"])
            pos.append([0.0, *p] if len(p) == 2 else p)
        groups = doc.get("group_sets")
        if groups is not None and not (
            isinstance(groups, list)
            and all(isinstance(gs, list) and all(isinstance(sg, list) for sg in gs) for gs in groups)
        ):
            raise ConfigError(f"{src}: group_sets: must be a list of group sets, each a list of lists of element ids")
        return ids, np.array(pos, dtype=float).reshape(-1, 3), groups
    # CSV: id,x_m,y_m,z_m (x_m optional) and optional group-set columns set1, set2, ... holding
    # the 1-based subgroup number of each element in that set.
    try:
        rows = list(csv.DictReader(text.splitlines()))
    except csv.Error as exc:  # e.g. a field over csv's size limit
        raise ConfigError(f"{src}: not a CSV layout: {exc}") from None
    if not rows:
        raise ConfigError(f"{src}: empty layout file")
    cols = set(rows[0])
    if not {"id", "y_m", "z_m"} <= cols:
        raise ConfigError(f"{src}: a CSV layout needs the columns id, y_m, z_m (x_m and set1, set2, ... optional)")
    set_cols = sorted((c for c in cols if re.fullmatch(r"set\d+", c)), key=lambda c: int(c[3:]))
    extra = cols - {"id", "x_m", "y_m", "z_m", *set_cols}
    if extra:
        raise ConfigError(f"{src}: {sorted(extra)[0]}: unknown column")
    ids, pos, member = [], [], {c: [] for c in set_cols}
    for n, row in enumerate(rows, start=2):
        try:
            ids.append(int(row["id"]))
            pos.append([float(row.get("x_m") or 0.0), float(row["y_m"]), float(row["z_m"])])
            for c in set_cols:
                member[c].append(int(row[c]))
        except (TypeError, ValueError):
            raise ConfigError(f"{src}: line {n}: id and set columns must be integers, positions numbers") from None
    groups = None
    if set_cols:
        groups = []
        for c in set_cols:
            labels = member[c]
            groups.append([[ids[i] for i in range(len(ids)) if labels[i] == g] for g in sorted(set(labels))])
    return ids, np.array(pos, dtype=float), groups


def _validate(src: str, ids: list[int], positions: np.ndarray, groups: list[list[list[int]]]) -> None:
    if len(ids) == 0:
        raise ConfigError(f"{src}: the layout has no elements")
    if len(set(ids)) != len(ids):
        raise ConfigError(f"{src}: duplicate element ids")
    if any(i < 1 for i in ids):
        raise ConfigError(f"{src}: element ids are 1-based")
    if not np.all(np.isfinite(positions)):
        raise ConfigError(f"{src}: element positions must be finite")
    known = set(ids)
    for j, gs in enumerate(groups):
        if not gs:
            raise ConfigError(f"{src}: group_sets[{j}] is empty")
        for l, sg in enumerate(gs):
            bad = [e for e in sg if e not in known]
            if bad or not sg:
                raise ConfigError(f"{src}: group_sets[{j}][{l}]: unknown or missing element ids {bad}")


_RECT = re.compile(r"rectangular-(\d+)x(\d+)")
_HEX = re.compile(r"hexagonal-(\d+)")


def load_layout(name_or_path: str | Path, element_spacing_m: float = 8.7e-3) -> Layout:
    """A built-in layout by name (``hexagonal-127``, ``hexagonal-N`` for a full hexagon,
    ``rectangular-RxC``) or a YAML/CSV layout file.

    A file without group sets on a hexagonal or rectangular lattice gets its lattice lines; any
    other file without group sets is an error, since the algorithms have nothing to flip.
    """
    name = str(name_or_path)
    if not (element_spacing_m > 0):
        raise ConfigError(f"element_spacing_m must be positive, got {element_spacing_m}")
    if m := _HEX.fullmatch(name):
        count = int(m.group(1))
        rings = next((k for k in range(0, 64) if 1 + 3 * k * (k + 1) == count), None)
        if not rings:
            raise ConfigError(f"{name}: a full hexagon has 1 + 3k(k+1) elements (7, 19, 37, 61, 91, 127, ...)")
        return hexagonal_layout(rings, element_spacing_m)
    if m := _RECT.fullmatch(name):
        r, c = int(m.group(1)), int(m.group(2))
        if r < 1 or c < 1 or r * c > 65535:
            raise ConfigError(f"{name}: rows and columns must be positive and the grid at most 65535 elements")
        return rectangular_layout(r, c, element_spacing_m)
    path = Path(name)
    if path.suffix.lower() not in (".yaml", ".yml", ".csv"):
        raise ConfigError(
            f"{name}: unknown layout (built-in: hexagonal-127, hexagonal-N, rectangular-RxC; or a .yaml/.csv file)"
        )
    ids, positions, groups = _read_layout_file(path)
    lattice = "custom"
    if groups is None:
        found = _detect_lattice(positions[:, 1:3])
        if found is None:
            raise ConfigError(
                f"{name}: the layout has no group_sets and its elements are not on a hexagonal or rectangular "
                "lattice, so no lattice lines can be derived; add group_sets"
            )
        lattice, spacing = found
        groups = derive_group_sets(ids, positions, lattice, spacing)
    _validate(name, ids, positions, groups)
    return Layout(path.stem, ids, positions, groups, lattice)
