"""The campaign's grid: dotted config keys, each with a list of values; the points are their product.

GRID.yaml::

    experiment.seed: [1, 2, 3, 4, 5]
    scenario.impairments.phase_std_deg: [0, 15, 30]
    experiment.algorithms: [[algorithm1], [codebook]]   # a list-valued key takes a list of lists

Every point is the base config with its values set, checked like a config file before anything
runs (the schema, then every start check of ``ris-testbed config --check``: layout files, the
memory bound, drivers); an error is one line naming the grid key (and the value) that makes the
point invalid. The grid's size, the product of its value lists' lengths, is bounded before any
point is built (``max_points``, ``--max-points``).
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ris_controller.algorithms.codebook import codebook_array_needs
from ris_core.config import SCHEMA, List, Vec, source_of, validate_config
from ris_core.shell.daemon import check_shared_config
from ris_core.errors import ConfigError
from ris_core.records.rundir import run_hash
from ris_core.userfile import load_user_yaml

__all__ = ["Point", "load_grid", "expand", "set_dotted", "point_hash", "grid_value", "grid_size",
           "DEFAULT_MAX_POINTS"]

# A campaign larger than this is most likely a grid typed wrong (1,000 values where 10 were
# meant); its points alone would take minutes and gigabytes to build before the first one runs.
DEFAULT_MAX_POINTS = 100_000


@dataclass(frozen=True)
class Point:
    """One point of the campaign: its grid values (key -> value), effective config and identity."""

    values: dict[str, Any]
    cfg: dict
    hash: str

    def label(self) -> str:
        return ", ".join(f"{k}={json.dumps(v)}" for k, v in self.values.items())


def _spec_of(key: str):
    node: Any = SCHEMA
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node


def load_grid(path: str | Path) -> dict[str, list]:
    """GRID.yaml as {dotted key: [values]}; one line naming the file (and key) on a mistake."""
    src = str(path)
    doc = load_user_yaml(path, "grid file")
    if not isinstance(doc, Mapping) or not doc:
        raise ConfigError(f"{src}: a grid maps dotted config keys to lists of values "
                          "(e.g. 'experiment.seed: [1, 2, 3]')")
    grid: dict[str, list] = {}
    for key, values in doc.items():
        if not isinstance(key, str) or not key or key.startswith(".") or key.endswith(".") or ".." in key:
            raise ConfigError(f"{src}: {key!r}: a grid key is a dotted config key such as experiment.seed")
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{src}: {key}: must be a non-empty list of values, got {values!r}")
        spec = _spec_of(key)
        if isinstance(spec, (List, Vec)) and not all(isinstance(v, list) for v in values):
            raise ConfigError(f"{src}: {key}: takes a list per point, so the grid needs a list of lists "
                              f"(e.g. {key}: [{json.dumps(spec.default)}])")
        if len({json.dumps(v, sort_keys=True) for v in values}) != len(values):
            raise ConfigError(f"{src}: {key}: values must be distinct")
        grid[key] = values
    return grid


def set_dotted(doc: dict, key: str, value: Any) -> None:
    """``doc[a][b][c] = value`` for ``key`` ``a.b.c`` (a number indexes a list: ``alphabet.0.phase_deg``)."""
    parts = key.split(".")
    node: Any = doc
    for i, part in enumerate(parts[:-1]):
        if isinstance(node, list) and part.isdigit() and int(part) < len(node):
            node = node[int(part)]
        elif isinstance(node, dict):
            node = node.setdefault(part, {})
        else:
            raise ConfigError(f"{key}: {'.'.join(parts[:i + 1])} is not a section")
    last = parts[-1]
    if isinstance(node, list) and last.isdigit() and int(last) < len(node):
        node[int(last)] = copy.deepcopy(value)
    elif isinstance(node, dict):
        node[last] = copy.deepcopy(value)
    else:
        raise ConfigError(f"{key}: {'.'.join(parts[:-1])} is not a section")


def _effective(base: Mapping, values: Mapping[str, Any], source: str, *, start_checks: bool = True) -> dict:
    doc = {k: copy.deepcopy(v) for k, v in base.items() if not str(k).startswith("_")}
    for key, value in values.items():
        set_dotted(doc, key, value)
    cfg = validate_config(doc, source)
    from ris_testbed.simulate import algorithms_of  # unknown algorithms fail here, not on a worker

    algorithms_of(cfg | {"_source": source})
    cfg["_source"] = base_source = source_of(base)  # layout files stay relative to the base config
    if cfg.get("ues"):
        from ris_testbed.simulate_multi import sweep_points

        if len(sweep_points(cfg)) > 1:  # a point is one experiment: its summary has one ues block
            raise ConfigError(f"{source}: experiment.ues_counts and experiment.sharing_modes: a campaign point "
                              "runs one N and one sharing; grid them (experiment.ues_counts: [[1], [2]], "
                              "controller.sharing)")
    if not start_checks:
        return cfg
    try:  # the start checks of `config --check` (a point sends no datagram: no key file needed)
        check_shared_config(cfg, codebook_array_needs, key=False)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {str(exc).removeprefix(f'{base_source}: ')}") from None
    return cfg


def grid_value(cfg: Mapping, key: str) -> Any:
    """The effective (validated) value of a dotted key in ``cfg``."""
    node: Any = cfg
    for part in key.split("."):
        node = node[int(part)] if isinstance(node, list) else node[part]
    return node


def point_hash(cfg: Mapping) -> str:
    """The point's identity: the run hashes (``ris_core.records.rundir.run_hash``) of its scans, one per
    (algorithm, threshold), and the ``experiment`` section, which run_hash leaves out but which the
    point's baselines (mc seed and iterations) and its set of scans depend on."""
    from ris_testbed.simulate import algorithms_of

    scans = [run_hash(cfg, thr, alg) for alg in algorithms_of(cfg) for thr in cfg["experiment"]["thresholds_dbm"]]
    text = json.dumps({"scans": scans, "experiment": cfg["experiment"]}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def grid_size(grid: Mapping[str, list]) -> int:
    """The number of points: the product of the value lists' lengths (nothing is expanded)."""
    return math.prod(len(values) for values in grid.values())


def expand(base: Mapping, grid: Mapping[str, list], grid_source: str, *,
           max_points: int | None = DEFAULT_MAX_POINTS) -> list[Point]:
    """Every point of the product, validated. The size is bounded first (``max_points``; None:
    no bound); each key's values are checked against the schema on their own next, so a bad value
    is reported with its key alone; then each point (combinations can clash), with the start
    checks of ``config --check``."""
    size = grid_size(grid)
    if max_points is not None and size > max_points:
        raise ConfigError(f"{grid_source}: {size:,} points ({' x '.join(str(len(v)) for v in grid.values())} "
                          f"values), more than the bound of {max_points:,}; split the grid or raise --max-points")
    for key, values in grid.items():
        for value in values:
            # the schema only: a value alone may clash with a base value every point overrides
            # (a scan too large for the base's layout when the grid sets the layout too)
            _effective(base, {key: value}, f"{grid_source}: {key} = {json.dumps(value)}", start_checks=False)
    points, seen = [], {}
    for combo in itertools.product(*grid.values()):
        values = dict(zip(grid, combo))
        label = ", ".join(f"{k} = {json.dumps(v)}" for k, v in values.items())
        cfg = _effective(base, values, f"{grid_source}: point {label}")
        values = {k: grid_value(cfg, k) for k in grid}  # as validated (15 -> 15.0)
        h = point_hash(cfg)
        if h in seen:
            raise ConfigError(f"{grid_source}: points {seen[h]} and {label} are the same experiment")
        seen[h] = label
        points.append(Point(values, cfg, h))
    return points
