"""bit_map: identity, explicit lists and the automatic grid placement, with their validation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ris_core.drivers import DriverArgumentError
from ris_core.drivers.bitmap import build_bit_map, grid_cells
from ris_core.model.layout import hexagonal_layout, rectangular_layout


def test_identity_without_layout_accepts_any_length_up_to_the_board():
    bm = build_bit_map("identity", board_cells=256)
    assert not bm.fixed
    board = bm.to_board([1, 0, 1])
    assert board.tolist() == [1, 0, 1] + [0] * 253
    assert bm.from_board(board, 3).tolist() == [1, 0, 1]
    with pytest.raises(ValueError):
        bm.to_board([0] * 257)


def test_identity_with_layout_is_fixed_and_checks_the_count():
    bm = build_bit_map(None, board_cells=256, layout=hexagonal_layout())
    assert bm.fixed and bm.num_elements == 127 and bm.cells.tolist() == list(range(127))
    with pytest.raises(ValueError):
        bm.to_board([0] * 126)
    with pytest.raises(DriverArgumentError, match="identity needs 256 cells"):
        build_bit_map("identity", board_cells=200, layout=rectangular_layout(16, 16))


def test_explicit_list_places_each_element():
    bm = build_bit_map([255, 0, 17], board_cells=256)
    board = bm.to_board([1, 1, 0])
    assert np.flatnonzero(board).tolist() == [0, 255]
    assert bm.from_board(board).tolist() == [1, 1, 0]


@pytest.mark.parametrize(
    "spec, key, text",
    [
        ([0, 1, 1], "bit_map[2]", "cell 1 is already used by entry 1"),
        ([0, 256], "bit_map[1]", "out of range 0..255"),
        ([0, -1], "bit_map[1]", "out of range"),
        ([0, "a"], "bit_map[1]", "must be an integer"),
        ([0, True], "bit_map[1]", "must be an integer"),
        ("diagonal", "bit_map", "unknown mapping"),
        (3, "bit_map", "must be identity"),
        ({"rows": 16}, "bit_map.cols", "missing"),
        ({"rows": 16, "cols": 16, "order": "snake"}, "bit_map.order", "row_major or column_major"),
        ({"rows": 16, "cols": 16, "flip": True}, "bit_map.flip", "unknown key"),
        ({"rows": 17, "cols": 16}, "bit_map", "more cells than the board"),
    ],
)
def test_validation_names_the_key(spec, key, text):
    with pytest.raises(DriverArgumentError) as info:
        build_bit_map(spec, board_cells=256, layout=None if isinstance(spec, (list, str, int)) else hexagonal_layout())
    assert info.value.key == key
    assert text in info.value.message


def test_list_length_must_match_the_layout():
    with pytest.raises(DriverArgumentError, match="3 entries but the layout has 7"):
        build_bit_map([0, 1, 2], board_cells=256, layout=hexagonal_layout(rings=1))


def test_grid_form_needs_the_layout():
    with pytest.raises(DriverArgumentError, match="needs the RIS layout"):
        build_bit_map({"rows": 16, "cols": 16}, board_cells=256)


def test_square_layout_lands_cell_for_cell():
    # rectangular_layout numbers row-major from the top left seen from the front, which is
    # exactly the grid's row-major order, so the mapping must be the identity.
    bm = build_bit_map({"rows": 16, "cols": 16}, board_cells=256, layout=rectangular_layout(16, 16))
    assert bm.cells.tolist() == list(range(256))
    col = build_bit_map({"rows": 16, "cols": 16, "order": "column_major"}, board_cells=256,
                        layout=rectangular_layout(16, 16))
    r, c = np.divmod(np.arange(256), 16)
    assert col.cells.tolist() == (c * 16 + r).tolist()


def test_small_square_layout_is_centred():
    bm = build_bit_map({"rows": 16, "cols": 16}, board_cells=256, layout=rectangular_layout(8, 8))
    rows, cols = np.divmod(bm.cells, 16)
    assert rows.min() == 4 and rows.max() == 11 and cols.min() == 4 and cols.max() == 11
    assert bm.cells[0] == 4 * 16 + 4  # element 1 is the top-left corner


def test_paper_hexagon_on_16x16():
    layout = hexagonal_layout()
    bm = build_bit_map({"rows": 16, "cols": 16, "order": "row_major"}, board_cells=256, layout=layout)
    cells = bm.cells
    assert len(set(cells.tolist())) == 127
    rows, cols = np.divmod(cells, 16)
    # 13 lattice rows centred in 16: rows 1..13; element 1 (the centre) on row 7
    assert rows.min() == 1 and rows.max() == 13
    assert cells[0] == 7 * 16 + 7
    # every lattice row keeps its elements together, left to right in y
    z = layout.positions_m[:, 2]
    y = layout.positions_m[:, 1]
    for level in np.unique(np.round(z, 9)):
        members = np.flatnonzero(np.isclose(z, level))
        assert len(set(rows[members].tolist())) == 1
        order = members[np.argsort(y[members])]
        assert np.all(np.diff(cols[order]) == 1)  # consecutive cells, no gaps
    # the top lattice row is higher (smaller row index) than the bottom one
    assert rows[np.argmax(z)] < rows[np.argmin(z)]
    # element 2 is right of the centre, element 5 left of it
    assert cols[1] == cols[0] + 1 and cols[4] == cols[0] - 1


def test_layout_too_big_for_the_grid():
    with pytest.raises(DriverArgumentError, match="spans 13 rows x 13 columns; the grid has 12 x 16"):
        build_bit_map({"rows": 12, "cols": 16}, board_cells=256, layout=hexagonal_layout())


def test_grid_cells_single_element():
    assert grid_cells(np.zeros((1, 3)), 16, 16).tolist() == [[7, 7]]


@settings(max_examples=40, deadline=None)
@given(st.data())
def test_list_map_round_trip(data):
    m = data.draw(st.integers(1, 64))
    cells = data.draw(st.lists(st.integers(0, 255), min_size=m, max_size=m, unique=True))
    values = data.draw(st.lists(st.integers(0, 1), min_size=m, max_size=m))
    bm = build_bit_map(cells, board_cells=256)
    board = bm.to_board(values)
    assert bm.from_board(board).tolist() == values
    assert int(board.sum()) == sum(values)  # unused cells stay 0
    unused = np.setdiff1d(np.arange(256), cells)
    assert np.all(board[unused] == 0)


@settings(max_examples=15, deadline=None)
@given(st.integers(1, 8), st.integers(1, 8), st.integers(8, 16), st.integers(8, 16))
def test_rectangular_layouts_map_one_to_one_and_keep_neighbours(rows, cols, grid_r, grid_c):
    layout = rectangular_layout(rows, cols)
    rc = grid_cells(layout.positions_m, grid_r, grid_c)
    assert len({tuple(x) for x in rc.tolist()}) == rows * cols
    # element (i, j) of the layout sits at a constant offset from grid cell (i, j)
    ij = np.stack(np.divmod(np.arange(rows * cols), cols), axis=1)
    offset = rc - ij
    assert np.all(offset == offset[0])
    assert 0 <= rc[:, 0].min() and rc[:, 0].max() < grid_r and rc[:, 1].max() < grid_c


def test_presets_are_offered_only_by_the_driver_that_has_them():
    from ris_core.drivers.bitmap import OPENRIS_PRESETS

    with pytest.raises(DriverArgumentError, match=r"unknown mapping 'openris_matlab' \(identity, a list"):
        build_bit_map("openris_matlab", board_cells=256)  # e.g. the OpenSourceRIS board
    with pytest.raises(DriverArgumentError, match=r"unknown mapping 'nope' \(identity, openris_matlab, openris_wire,"):
        build_bit_map("nope", board_cells=256, presets=OPENRIS_PRESETS)
    m = build_bit_map("openris_matlab", board_cells=512, presets=OPENRIS_PRESETS)
    assert not m.fixed and m.description.startswith("openris_matlab (")
    # element (i, j) -> wire cell 16 j + 15 - i; element 256 + k is on the second tile
    assert m.to_board([1]).nonzero()[0].tolist() == [15]
    assert m.to_board([0] * 17 + [1]).nonzero()[0].tolist() == [16 * 1 + 14]    # element 17 = (1, 1)
    assert m.to_board([0] * 256 + [1]).nonzero()[0].tolist() == [256 + 15]      # tile 2, (0, 0)
    assert sorted(m.cells.tolist()) == list(range(512))                          # a permutation
    layout = hexagonal_layout(rings=1)  # 7 elements
    fixed = build_bit_map("openris_matlab", board_cells=256, layout=layout, presets=OPENRIS_PRESETS)
    assert fixed.cells.tolist() == [15, 31, 47, 63, 79, 95, 111]


def test_grid_with_a_preset_order_checks_the_tile_width():
    from ris_core.drivers.bitmap import OPENRIS_PRESETS

    layout = hexagonal_layout(rings=1)
    with pytest.raises(DriverArgumentError, match=r"bit_map: order openris_matlab places grid row r, column c"):
        build_bit_map({"rows": 8, "cols": 32, "order": "openris_matlab"}, board_cells=512, layout=layout,
                      presets=OPENRIS_PRESETS)
    with pytest.raises(DriverArgumentError, match=r"bit_map\.order: must be row_major, column_major, "
                                                  r"openris_matlab or openris_wire, got 'snake'"):
        build_bit_map({"rows": 16, "cols": 16, "order": "snake"}, board_cells=256, layout=layout,
                      presets=OPENRIS_PRESETS)
