"""The UEs of a config's ``ues:`` list (issue 30) as the daemons and ``simulate`` see them.

One function, :func:`ue_specs`, says for every UE its instance (its index in ``ues``: the wire
header's instance), its path, speed, threshold, sounder seed and address, so ``simulate`` (one
process, every UE) and the daemons (``ue-agent --ue ID``, one UE each; the controller and the
emulator, every UE) build the same UEs. :func:`select_ue` is ``--ue``'s check.
"""

from __future__ import annotations

import os
from collections.abc import Mapping

import numpy as np

from ris_core.config import ue_addresses
from ris_core.errors import ConfigError
from ris_core.model.mobility import Trajectory
from ris_core.model.scan import scan_positions

__all__ = ["ue_trajectory", "ue_specs", "select_ue", "shared_clock"]


def _speed_m_s(cfg: Mapping, ue: Mapping) -> float:
    """A UE's own speed, or the scan's (``scan.speed_m_s``)."""
    return float(ue.get("speed_m_s") or cfg["scan"]["speed_m_s"])


def ue_trajectory(cfg: Mapping, ue: Mapping) -> Trajectory:
    """One UE's path: its trajectory file, else its points at its speed, else the scan's
    serpentine shifted by its ``offset_m``, at its speed (default ``scan.speed_m_s``)."""
    speed = _speed_m_s(cfg, ue)
    if ue.get("trajectory_file"):
        path = os.path.expanduser(ue["trajectory_file"])
        src = str(cfg.get("_source", "<config>"))
        if not os.path.isabs(path) and not src.startswith("<"):
            path = os.path.join(os.path.dirname(src), path)
        return Trajectory.from_file(path)
    if ue.get("points_m"):
        return Trajectory.along(ue["points_m"], speed)
    return Trajectory.along(scan_positions(cfg) + np.asarray(ue.get("offset_m") or [0.0, 0.0, 0.0]), speed)


def ue_specs(cfg: Mapping) -> list[dict]:
    """Per UE (instance = its index in ``ues``): id, trajectory, speed, threshold (None: the
    run's), sounder seed (the first UE's is ``sounder.seed``, so one UE draws today's noise) and
    address (``ris_core.config.ue_addresses``)."""
    out = []
    addresses = ue_addresses(cfg)
    for i, ue in enumerate(cfg.get("ues") or []):
        seed = ue.get("sounder_seed")
        traj = ue_trajectory(cfg, ue)
        # the speed column: the UE's own (a trajectory file's mean), as one UE's run writes it
        speed = (round(traj.mean_speed_m_s, 6) if ue.get("trajectory_file")
                 else _speed_m_s(cfg, ue))
        out.append({"id": ue["id"], "instance": i, "trajectory": traj, "speed_m_s": speed,
                    "threshold_dbm": ue.get("threshold_dbm"), "address": addresses[i],
                    "sounder_seed": int(cfg["sounder"]["seed"] + i if seed is None else seed)})
    return out


def shared_clock(cfg: Mapping) -> bool:
    """Whether the daemons of this config share one virtual clock (ris_core/node/vclock.py): a
    ``ues:`` list, a continuous scan and ``emulator.clock: emulated``. The emulator's lanes then
    run on that clock (as ``simulate``'s run on its net's), and so do the controller's slots and
    every UE, so the daemons write ``simulate``'s rows; with ``wall`` each runs on its own."""
    return bool(cfg.get("ues")) and cfg["emulator"]["clock"] == "emulated" and cfg["scan"]["mode"] == "continuous"


def select_ue(cfg: Mapping, ue_id: str | None) -> dict | None:
    """``ue-agent --ue ID``: the spec of the config's UE ``ue_id`` (None without ``ues:`` and
    without ``--ue``: the one UE of today). ConfigError, one line, for a ``--ue`` the config does
    not list, a ``--ue`` on a config without ``ues:``, or a ``ues:`` list and no ``--ue``."""
    src = cfg.get("_source", "<config>")
    ues = cfg.get("ues") or []
    ids = ", ".join(str(u["id"]) for u in ues)
    if ue_id is None:
        if ues:
            raise ConfigError(f"{src} lists {len(ues)} UEs ({ids}): say which this ue-agent is with --ue ID")
        return None
    if not ues:
        raise ConfigError(f"--ue {ue_id}: {src} has no ues: list (one UE: run ue-agent without --ue)")
    for spec in ue_specs(cfg):
        if str(spec["id"]) == ue_id:
            return spec
    raise ConfigError(f"--ue {ue_id}: {src} lists no such UE (its ues: {ids})")
