import numpy as np
import pytest

from paper_tables import paper_table
from ris_core.errors import ConfigError
from ris_core.model.layout import load_layout


def test_hexagonal_groups_equal_tables_I_and_II_element_for_element():
    layout = load_layout("hexagonal-127")
    assert layout.group_sets[0] == paper_table("group1")
    assert layout.group_sets[1] == paper_table("group2")


def test_hexagonal_geometry():
    layout = load_layout("hexagonal-127", element_spacing_m=8.7e-3)
    p = layout.positions_m
    assert layout.element_ids == list(range(1, 128))
    assert np.allclose(p[:, 0], 0.0) and np.allclose(p[0], 0.0)
    r = np.linalg.norm(p[:, 1:], axis=1)
    # rings of 6k elements: ring k holds ids 3k(k-1)+2 .. 3k(k+1)+1, at hexagon distance k
    for k in range(1, 7):
        ring = slice(3 * k * (k - 1) + 1, 3 * k * (k + 1) + 1)
        assert r[ring].max() == pytest.approx(k * 8.7e-3)
        assert np.sum(np.isclose(r[ring], k * 8.7e-3)) == 6  # the six corners
        assert r[ring].min() >= k * 8.7e-3 * np.sqrt(3) / 2 - 1e-12  # nothing inside the hexagon's incircle
    d = np.linalg.norm(p[:, None, 1:] - p[None, :, 1:], axis=2) + np.eye(127)
    assert d.min() == pytest.approx(8.7e-3)
    assert np.allclose(p.mean(axis=0), 0.0, atol=1e-12)
    # element 2 right of the centre (+y), 5 left, 3 upper right: the numbering the tables imply
    assert p[1, 1] > 0 and p[1, 2] == pytest.approx(0) and p[4, 1] < 0 and p[2, 2] > 0


def test_every_element_in_exactly_one_subgroup_per_set():
    layout = load_layout("hexagonal-127")
    for group_set in layout.group_sets:
        flat = sorted(e for sg in group_set for e in sg)
        assert flat == layout.element_ids


def test_rectangular_rows_and_columns():
    layout = load_layout("rectangular-16x16", element_spacing_m=5e-3)
    rows, cols = layout.group_sets
    assert len(rows) == 16 and len(cols) == 16
    assert rows[0] == list(range(1, 17))  # top row first, left to right
    assert cols[0] == list(range(1, 257, 16))  # left column, top down
    z = layout.positions_m[layout.indices(rows[0]), 2]
    assert np.allclose(z, z[0]) and z[0] > 0
    assert np.allclose(layout.positions_m.mean(axis=0), 0.0)


def test_layout_file_yaml_with_and_without_groups(tmp_path):
    hexa = load_layout("hexagonal-19", element_spacing_m=0.01)
    lines = ["elements:"] + [
        f"  - {{id: {i + 100}, position_m: [{y:.6f}, {z:.6f}]}}" for i, (y, z) in enumerate(hexa.positions_m[:, 1:])
    ]
    f = tmp_path / "hex.yaml"
    f.write_text("\n".join(lines) + "\n")
    derived = load_layout(f)
    assert derived.lattice == "hexagonal"
    expected = [[[e + 99 for e in sg] for sg in gs] for gs in hexa.group_sets]
    assert derived.group_sets == expected
    g = tmp_path / "own.yaml"
    g.write_text("\n".join(lines) + "\ngroup_sets: [[[100, 101], [102]]]\n")
    assert load_layout(g).group_sets == [[[100, 101], [102]]]


def test_layout_file_csv_rectangular_and_custom_groups(tmp_path):
    f = tmp_path / "grid.csv"
    f.write_text("id,y_m,z_m\n" + "".join(f"{i + 1},{0.01 * (i % 3)},{-0.02 * (i // 3)}\n" for i in range(6)))
    layout = load_layout(f)
    assert layout.lattice == "rectangular"
    assert layout.group_sets == [[[1, 2, 3], [4, 5, 6]], [[1, 4], [2, 5], [3, 6]]]
    g = tmp_path / "groups.csv"
    g.write_text("id,y_m,z_m,set1\n1,0,0,1\n2,0.013,0.002,2\n3,0.05,0.031,1\n")
    assert load_layout(g).group_sets == [[[1, 3], [2]]]


def test_off_lattice_layout_without_groups_is_an_error(tmp_path):
    f = tmp_path / "odd.csv"
    f.write_text("id,y_m,z_m\n1,0,0\n2,0.0103,0.0017\n3,0.031,0.0211\n")
    with pytest.raises(ConfigError, match="no group_sets"):
        load_layout(f)


@pytest.mark.parametrize("name", ["hexagonal-128", "pentagonal-5", "rectangular-0x3"])
def test_unknown_layout_names(name):
    with pytest.raises(ConfigError):
        load_layout(name)
