"""Swappable hardware. The package, by concern (this module re-exports the public names, so
``from ris_core.drivers import ...`` keeps working for the daemons and for third-party drivers):

* ``interfaces``: the three protocols the daemons see (``RisDriver``, ``PowerSensor``,
  ``Positioner``) and the ``PathFollower`` extra;
* ``registry``: ``create_driver``/``check_driver``/``resolve_driver``, built-in names and entry
  points;
* ``arguments``: how a driver declares the arguments it takes from YAML;
* ``links``: the one link interface and its transports (``SerialLine``, ``TcpStream``,
  ``MemoryLink``), with ``LinkLost``/``DeviceTimeout``;
* ``reconnect``: ``ReconnectingDriver``, the connection discipline of the built-in drivers;
* the drivers: ``emulator``, ``static``, ``opensourceris``, ``openris``, ``scpi``, ``grbl`` (with
  its motion model in ``grbl_planner``), and ``bitmap`` (element -> board cell).

The daemons only ever see the three protocols; which class stands behind them is chosen by the
``drivers`` section of the config::

    drivers:
      ris:          {type: opensourceris, port: /dev/ttyUSB0, bit_map: {rows: 16, cols: 16}}
      power_sensor: {type: scpi, host: 192.168.0.20, query: "FETC?"}
      positioner:   {type: grbl, port: /dev/ttyACM0, origin_m: [0.34, 0.0, 0.0]}

Rules every driver keeps: blocking I/O never runs on the event loop; every wait has a timeout; the
only exception a driver lets out of ``apply``/``read_dbm``/``move_to`` is ``DeviceError``, whose
message names the device and the port; ``close()`` may be called any number of times.
Constructors do no I/O; the first call (or the optional ``open()``) connects.
"""

from __future__ import annotations

from ris_core.drivers.arguments import (
    RECONNECT_ARGUMENTS,
    Arguments,
    DriverArgumentError,
    check_bool,
    check_number,
    check_str,
)
from ris_core.drivers.interfaces import KINDS, PathFollower, Positioner, PowerSensor, RisDriver, states_array
from ris_core.drivers.links import DeviceTimeout, Link, LinkLost, MemoryLink, SerialLine, TcpStream
from ris_core.drivers.reconnect import ReconnectingDriver
from ris_core.drivers.registry import (
    BUILTIN,
    CONTEXT_NAMES,
    ENTRY_POINT_GROUPS,
    SUPPLIED,
    check_driver,
    create_driver,
    open_driver,
    read_back,
    resolve_driver,
)
from ris_core.errors import DeviceError

__all__ = [
    "RisDriver",
    "PowerSensor",
    "Positioner",
    "PathFollower",
    "KINDS",
    "BUILTIN",
    "ENTRY_POINT_GROUPS",
    "CONTEXT_NAMES",
    "create_driver",
    "check_driver",
    "resolve_driver",
    "Arguments",
    "SUPPLIED",
    "RECONNECT_ARGUMENTS",
    "read_back",
    "open_driver",
    "DriverArgumentError",
    "DeviceError",
    "LinkLost",
    "DeviceTimeout",
    "Link",
    "ReconnectingDriver",
    "SerialLine",
    "TcpStream",
    "MemoryLink",
    "check_number",
    "check_bool",
    "check_str",
    "states_array",
]
