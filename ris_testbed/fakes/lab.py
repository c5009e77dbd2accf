"""A whole fake lab in one process: a RIS board (OpenSourceRIS on a pty, or OpenRIS on TCP), a
GRBL xy table on a pty and a SCPI power meter on TCP that share one state. Each power reading is
the signal model's power at the table's current position for the pattern the board shows
(mapped back to element states through the same ``bit_map`` the driver uses), so the real
drivers and daemons can run the whole closed loop without hardware.
"""

from __future__ import annotations

import asyncio
import copy
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ris_core.drivers.bitmap import BitMap, build_bit_map
from ris_core.drivers.openris import DEFAULT_BIT_MAP as OPENRIS_DEFAULT_BIT_MAP
from ris_core.drivers.openris import TILE_CELLS, openris_bit_map
from ris_core.drivers.opensourceris import BOARD_CELLS
from ris_testbed.fakes.grbl import FakeGrbl
from ris_testbed.fakes.openris import FakeOpenRis
from ris_testbed.fakes.opensourceris import FakeOpenSourceRis
from ris_testbed.fakes.scpi import FakeScpiInstrument

__all__ = ["FakeLab", "PowerFunction"]

# (UE position in testbed metres (3,), element states in layout order (M,)) -> received power dBm
PowerFunction = Callable[[np.ndarray, np.ndarray], float]


def model_power_function(model: Any) -> PowerFunction:
    """A ``PowerFunction`` from a ``ris_core.model.signal_model.SignalModel`` (noise-free dBm)."""

    def power(position_m: np.ndarray, states: np.ndarray) -> float:
        return float(model.power_dbm(np.asarray(position_m, dtype=float)[None, :],
                                     np.asarray(states, dtype=np.int64)[None, :])[0, 0])

    return power


class FakeLab:
    """The fakes of one testbed, wired together.

    ``power_fn``: see ``PowerFunction``; ``bit_map``: element -> board cell (a fixed-size map, so
    the lab knows the number of elements); ``state_values``: board value of each alphabet index
    (bits for OpenSourceRIS, 2-bit codes for OpenRIS); ``origin_m``: testbed position of the
    table's zero; ``noise_db``: standard deviation of Gaussian noise added to each reading;
    ``table_options``: more ``FakeGrbl`` keywords (e.g. ``accel_mm_s2``, ``max_rate_mm_min``, ``clock``).
    """

    def __init__(
        self,
        *,
        power_fn: PowerFunction,
        bit_map: BitMap,
        ris: str = "opensourceris",
        state_values: Sequence[int] | None = None,
        origin_m: Sequence[float] = (0.0, 0.0, 0.0),
        openris_tiles: Sequence[int] = (1,),
        noise_db: float = 0.0,
        seed: int = 0,
        host: str = "127.0.0.1",
        scpi_port: int = 0,
        openris_port: int = 0,
        link_dir: str | os.PathLike | None = None,
        rapid_mm_s: float = 2000.0,
        table_options: Mapping[str, Any] | None = None,
    ) -> None:
        if ris not in ("opensourceris", "openris"):
            raise ValueError(f"the lab's RIS is opensourceris or openris, got {ris!r}")
        if not bit_map.fixed:
            raise ValueError("the lab needs a bit_map of fixed size (give the layout)")
        self.power_fn = power_fn
        self.bit_map = bit_map
        self.ris_type = ris
        values = list(state_values) if state_values is not None else list(range(2 if ris == "opensourceris" else 4))
        self._inverse = {int(v): i for i, v in enumerate(values)}
        self.origin_m = np.asarray(origin_m, dtype=float)
        self.openris_tiles = list(openris_tiles)
        self.noise_db = float(noise_db)
        self._rng = np.random.default_rng(seed)
        link = Path(link_dir) if link_dir is not None else None
        if link is not None:
            link.mkdir(parents=True, exist_ok=True)  # where the stable pty symlinks go
        if ris == "opensourceris":
            self.ris = FakeOpenSourceRis(None if link is None else link / "tty-opensourceris")
        else:
            self.ris = FakeOpenRis(host, openris_port)
        self.table = FakeGrbl(None if link is None else link / "tty-grbl", rapid_mm_s=rapid_mm_s,
                              **dict(table_options or {}))
        self.meter = FakeScpiInstrument(host, scpi_port, power_dbm=self.power_dbm)
        self._loop = None
        self.readings = 0

    # --- shared state ----------------------------------------------------------------------------

    def board(self) -> np.ndarray:
        if isinstance(self.ris, FakeOpenSourceRis):
            return self.ris.pattern
        return self.ris.board(self.openris_tiles)

    def element_states(self) -> np.ndarray:
        """Alphabet index of each element (layout order) for the pattern the board shows."""
        values = self.bit_map.from_board(self.board())
        return np.array([self._inverse.get(int(v), 0) for v in values], dtype=np.int64)

    def ue_position_m(self) -> np.ndarray:
        """The UE antenna's testbed position: table position (mm) + ``origin_m``."""
        return self.origin_m + self.table.work_position_mm(self.table.now()) / 1000.0

    def power_dbm(self) -> float:
        """One reading, as the SCPI fake serves it."""
        self.readings += 1
        p = self.power_fn(self.ue_position_m(), self.element_states())
        if self.noise_db:
            p += float(self._rng.normal(0.0, self.noise_db))
        return p

    # --- lifecycle -------------------------------------------------------------------------------

    @property
    def devices(self) -> list:
        return [self.ris, self.table, self.meter]

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        started = []
        try:
            for d in self.devices:
                await d.start()
                started.append(d)
        except BaseException:
            for d in reversed(started):
                await d.stop()
            raise

    async def stop(self) -> None:
        for d in reversed(self.devices):
            await d.stop()

    async def __aenter__(self) -> "FakeLab":
        await self.start()
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.stop()

    def drivers_config(self, base: Mapping | None = None) -> dict:
        """A ``drivers`` section that points the real drivers at these fakes.

        ``base`` (a config's ``drivers`` section) contributes the extra keys of drivers of the
        same type, so e.g. a ``bit_map`` or ``origin_m`` carries over.
        """
        base = base or {}

        def keep(kind: str, type_name: str) -> dict:
            spec = base.get(kind) or {}
            return copy.deepcopy(dict(spec)) if spec.get("type") == type_name else {}

        ris = keep("ris", self.ris_type) | {"type": self.ris_type}
        if isinstance(self.ris, FakeOpenSourceRis):
            ris["port"] = self.ris.path
        else:
            ris |= {"host": self.ris.host, "port": self.ris.port}
            ris.setdefault("tiles", self.openris_tiles)
        sensor = keep("power_sensor", "scpi") | {"type": "scpi", "host": self.meter.host, "port": self.meter.port}
        sensor.pop("resource", None)
        table = keep("positioner", "grbl") | {"type": "grbl", "port": self.table.path,
                                               "origin_m": [float(v) for v in self.origin_m]}
        table.setdefault("boot_s", 0.0)  # a pty does not reset an Arduino
        return {"ris": ris, "power_sensor": sensor, "positioner": table}

    def describe(self) -> list[str]:
        return [f"{d.kind}: {d.describe()}" for d in self.devices]

    # --- from a testbed config -------------------------------------------------------------------

    @classmethod
    def from_config(
        cls,
        cfg: Mapping,
        *,
        layout: Any = None,
        model: Any = None,
        power_fn: PowerFunction | None = None,
        **kwargs: Any,
    ) -> "FakeLab":
        """A lab for a validated testbed config: the scenario's signal model and layout, the RIS
        type, ``bit_map`` and state mapping of ``drivers.ris`` (OpenSourceRIS unless it names
        openris) and the ``origin_m`` of ``drivers.positioner``."""
        drivers = cfg.get("drivers", {})
        ris_spec = dict(drivers.get("ris") or {})
        ris = "openris" if ris_spec.get("type") == "openris" else "opensourceris"
        if power_fn is None:
            if model is None:
                from ris_core.model.signal_model import SignalModel, layout_from_config

                layout = layout or layout_from_config(cfg)
                model = SignalModel.from_config(cfg, layout=layout)
            layout = layout or model.layout
            power_fn = model_power_function(model)
        if layout is None:
            raise ValueError("FakeLab.from_config needs the layout (or a model that has one)")
        if ris == "openris":
            tiles = ris_spec.get("tiles") or [ris_spec.get("tile", 1)]
            cells = TILE_CELLS * len(tiles)
            values = ris_spec.get("state_codes")
            kwargs.setdefault("openris_tiles", tiles)
        else:
            cells = BOARD_CELLS
            values = ris_spec.get("state_values")
        same_type = ris_spec.get("type") == ris
        if ris == "openris":  # decode as the driver encodes: its presets and default orientation
            bit_map = openris_bit_map(ris_spec.get("bit_map", OPENRIS_DEFAULT_BIT_MAP), board_cells=cells,
                                      layout=layout)
        else:
            bit_map = build_bit_map(ris_spec.get("bit_map", "identity") if same_type else "identity",
                                    board_cells=cells, layout=layout)
        origin = (drivers.get("positioner") or {}).get("origin_m", (0.0, 0.0, 0.0))
        return cls(power_fn=power_fn, bit_map=bit_map, ris=ris,
                   state_values=values if same_type else None, origin_m=origin, **kwargs)
