"""Configuration: one YAML file shared by the three daemons and the ``ris-testbed`` command.

Every key is declared in ``SCHEMA`` with its type, range and default. Loading fills in defaults
and stops at the first mistake with one line that names the file and the dotted key, so a typo
never silently falls back to a default. ``DEFAULTS`` is the embedded default configuration (the
paper's scenario); ``deploy/testbed.yaml`` spells the same values out for users to copy.
"""

from __future__ import annotations

import copy
import ipaddress
import math
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from ris_core.errors import ConfigError
from ris_core.userfile import load_user_yaml

__all__ = ["load_config", "validate_config", "DEFAULTS", "SCHEMA", "dump_config", "THRESHOLD_DBM", "option_type",
           "require_auth", "key_path", "DEFAULT_KEY_FILE", "GIB"]

GIB = 2**30
# Where `ris-testbed keygen` writes by default and what deploy/testbed.yaml names: one per user,
# outside any checkout, copied to every host of the testbed.
DEFAULT_KEY_FILE = "~/.config/ris-testbed/testbed.key"


_FLOAT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")


class _Spec:
    default: Any = None

    def check(self, value: Any, where: str) -> Any:  # pragma: no cover - interface
        raise NotImplementedError


class Num(_Spec):
    def __init__(self, default=None, *, ge=None, gt=None, le=None, lt=None, integer=False, doc=""):
        self.default, self.ge, self.gt, self.le, self.lt, self.integer, self.doc = default, ge, gt, le, lt, integer, doc

    def check(self, value, where):
        if isinstance(value, str) and _FLOAT.fullmatch(value.strip()):
            # YAML 1.1 reads 23.8e9 (no sign in the exponent) as a string; it is plainly a number.
            value = float(value)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            kind = "an integer" if self.integer else "a number"
            raise ConfigError(f"{where}: must be {kind}, got {_show(value)}")
        if self.integer and not float(value).is_integer():
            raise ConfigError(f"{where}: must be an integer, got {_show(value)}")
        if not math.isfinite(value):
            raise ConfigError(f"{where}: must be finite, got {value}")
        for bound, ok, text in (
            (self.ge, lambda b: value >= b, ">="),
            (self.gt, lambda b: value > b, ">"),
            (self.le, lambda b: value <= b, "<="),
            (self.lt, lambda b: value < b, "<"),
        ):
            if bound is not None and not ok(bound):
                raise ConfigError(f"{where}: must be {text} {bound}, got {value}")
        return int(value) if self.integer else float(value)


class Str(_Spec):
    """A non-empty string (``empty=True``: may be empty); ``choices`` limits it to those,
    ``match`` = (regex, what it means) to strings the regex matches in full."""

    def __init__(self, default=None, *, choices=None, match=None, empty=False, doc=""):
        self.default, self.choices, self.match, self.empty, self.doc = default, choices, match, empty, doc

    def check(self, value, where):
        if not isinstance(value, str) or not (value or self.empty):
            raise ConfigError(f"{where}: must be a {'' if self.empty else 'non-empty '}string, got {_show(value)}")
        if self.choices and value not in self.choices:
            raise ConfigError(f"{where}: must be one of {', '.join(self.choices)}, got {value!r}")
        if self.match and not self.match[0].fullmatch(value):
            raise ConfigError(f"{where}: must be {self.match[1]}, got {_show(value)}")
        return value


# RFC 1123 section 2.1: letters, digits and hyphens, labels of 1..63 characters that neither start
# nor end with a hyphen, at most 253 in all (one trailing dot allowed). An all-numeric last label is
# refused (RFC 3696 section 2), so a mistyped address such as 192.168.0.300 is not taken for a name.
_LABEL = r"(?!-)[A-Za-z0-9-]{1,63}(?<!-)"
_HOSTNAME = re.compile(rf"(?=.{{1,253}}\.?$)({_LABEL}\.)*(?=[A-Za-z0-9-]*[A-Za-z-])({_LABEL})\.?")


def is_host(text: str) -> bool:
    """Whether ``text`` is an IPv4/IPv6 address or a syntactically valid host name (no lookup)."""
    try:
        ipaddress.ip_address(text)
        return True
    except ValueError:
        return bool(_HOSTNAME.fullmatch(text))


class Host(Str):
    """An IPv4 or IPv6 address or a host name (RFC 1123), checked by syntax only: the name is
    looked up where it is used (bind, connect), so a check on another host needs no DNS."""

    def check(self, value, where):
        if not isinstance(value, str) or not is_host(value):
            raise ConfigError(f"{where}: must be an IP address or a host name, got {_show(value)}")
        return value


class OptHost(Host):
    nullable = True

    def check(self, value, where):
        return None if value is None else super().check(value, where)


# What pyserial's serial_for_url opens besides a device path; socket:// and rfc2217:// name a host.
SERIAL_URL_SCHEMES = ("socket", "rfc2217", "loop", "spy", "alt", "hwgrep", "cp2110")


class SerialPort(Str):
    """A serial device (/dev/ttyUSB0, COM3, a /dev/serial/by-id link) or a pyserial URL
    (socket://host:port ...). Not opened or looked for: the check runs on every host of the
    testbed, and only the one that drives the device has it."""

    def check(self, value, where):
        value = super().check(value, where)
        if any(not c.isprintable() or c.isspace() for c in value):
            raise ConfigError(f"{where}: must be a device path or a pyserial URL, got {_show(value)}")
        scheme, sep, rest = value.partition("://")
        if not sep:
            return value
        if scheme not in SERIAL_URL_SCHEMES:
            raise ConfigError(f"{where}: unknown URL scheme {scheme!r} (expected a device path or one of "
                              f"{', '.join(s + '://' for s in SERIAL_URL_SCHEMES)})")
        if scheme in ("socket", "rfc2217"):
            host, _, port = rest.split("?", 1)[0].rpartition(":")
            if not is_host(host.strip("[]")) or not port.isdigit() or not 0 < int(port) < 65536:
                raise ConfigError(f"{where}: {scheme}:// needs HOST:PORT, got {_show(value)}")
        return value


class Opt(_Spec):
    """``spec`` or null (null: the driver's default behaviour, e.g. no feed rate limit)."""

    nullable = True
    default = None

    def __init__(self, spec: _Spec, *, doc=""):
        self.spec, self.doc = spec, doc or getattr(spec, "doc", "")

    def check(self, value, where):
        return None if value is None else self.spec.check(value, where)


class AnyValue(_Spec):
    """Any value; checked where it is used (a driver's ``bit_map``, which needs the layout)."""

    def __init__(self, default=None, *, doc=""):
        self.default, self.doc = default, doc

    def check(self, value, where):
        return value


class OptStr(Str):
    """A string or null."""

    nullable = True

    def check(self, value, where):
        return None if value is None else super().check(value, where)


class OptNum(Num):
    """A number or null (null: a default chosen elsewhere, e.g. a timing profile)."""

    nullable = True

    def check(self, value, where):
        return None if value is None else super().check(value, where)


class Bool(_Spec):
    def __init__(self, default=None, *, doc=""):
        self.default, self.doc = default, doc

    def check(self, value, where):
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: must be true or false, got {_show(value)}")
        return value


class Vec(_Spec):
    """A fixed-length list of numbers, each checked by ``item``."""

    def __init__(self, default, n, item: Num | None = None, *, doc=""):
        self.default, self.n, self.item, self.doc = default, n, item or Num(), doc

    def check(self, value, where):
        if not isinstance(value, (list, tuple)) or len(value) != self.n:
            raise ConfigError(f"{where}: must be a list of {self.n} numbers, got {_show(value)}")
        return [self.item.check(v, f"{where}[{i}]") for i, v in enumerate(value)]


class List(_Spec):
    def __init__(self, default, item, *, min_len=0, max_len=None, unique=False, doc=""):
        self.default, self.item, self.min_len, self.max_len, self.unique, self.doc = (
            default, item, min_len, max_len, unique, doc)

    def check(self, value, where):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: must be a list, got {_show(value)}")
        if len(value) < self.min_len:
            raise ConfigError(f"{where}: needs at least {self.min_len} entr{'y' if self.min_len == 1 else 'ies'}")
        if self.max_len is not None and len(value) > self.max_len:
            raise ConfigError(f"{where}: at most {self.max_len} entries, got {len(value)}")
        out = [_check_node(self.item, v, f"{where}[{i}]") for i, v in enumerate(value)]
        if self.unique and len({repr(v) for v in out}) != len(out):
            raise ConfigError(f"{where}: entries must be distinct")
        return out


class FreeMap(_Spec):
    """A mapping whose keys are checked elsewhere (driver keyword arguments)."""

    def __init__(self, default, *, required=(), doc=""):
        self.default, self.required, self.doc = default, required, doc

    def check(self, value, where):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: must be a mapping, got {_show(value)}")
        for key in self.required:
            if key not in value:
                raise ConfigError(f"{where}.{key}: missing")
        bad = [k for k in value if not isinstance(k, str)]
        if bad:
            raise ConfigError(f"{where}: keys must be strings, got {bad[0]!r}")
        return dict(value)


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


# A received power threshold P_TS: finite and within what a sounder can report (the same check
# for experiment.thresholds_dbm and every --threshold-dbm option).
THRESHOLD_DBM = Num(None, ge=-300.0, le=100.0, doc="received power threshold P_TS")


def option_type(spec: _Spec, option: str):
    """An argparse ``type`` that checks a command-line number as ``spec`` checks the YAML, so
    ``--threshold-dbm nan`` or ``1e400`` is one line and exit 2, as in a config file."""
    import argparse

    def parse(text: str):
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
        try:
            return spec.check(value, option)
        except ConfigError as exc:
            raise argparse.ArgumentTypeError(str(exc).removeprefix(f"{option}: ")) from None

    parse.__name__ = "number"  # what argparse names in "invalid number value"
    return parse


def _reflection() -> dict:
    return {"amplitude": Num(None, ge=0.0, doc="linear amplitude"), "phase_deg": Num(0.0, doc="phase in degrees")}


def _address(port: int) -> dict:
    return {"host": Host("127.0.0.1", doc="where this daemon binds and the others send to it"), "port": Num(port, ge=0, le=65535, integer=True)}


def _driver() -> FreeMap:
    return FreeMap({"type": "emulator"}, required=("type",))


# --- continuous mobility (issue 18): the UE moves while the loop runs --------------------------------
# One block, spread into the sections whose users read them: the UE agent's settings live in
# ``scan`` (as ``repeats``), the emulator's timings and clock in ``emulator``, the sweep in
# ``experiment``. The timing defaults come from ``emulator.timing_profile`` (ris_core/model/mobility.py,
# sources in docs/config.md); with ``auto`` a stop-and-go scan keeps today's instantaneous hardware.
MOBILITY_SCAN = {
    "mode": Str("stop_and_go", choices=("stop_and_go", "continuous"),
                doc="stop_and_go: the UE stops, measures and waits (the paper); continuous: it moves along the "
                    "path while the loop runs"),
    "speed_m_s": Num(0.1, gt=0, le=100, doc="continuous: the UE's speed along the serpentine path"),
    "trajectory_file": OptStr(None, doc="continuous: CSV t_s,x_m,y_m,z_m, linearly interpolated; its times rule "
                                        "and scan.speed_m_s is ignored; relative to the config file"),
    "hold_period_s": Num(0.01, gt=0, le=60, doc="continuous: time between the UE's measurements while above the "
                                               "trigger level"),
    "trigger_margin_db": Num(0.0, ge=0, le=60, doc="continuous: trigger below P_TS + margin (0 = the paper's "
                                                  "rule, trigger below P_TS)"),
    "trigger_lookahead_s": Num(0.0, ge=0, le=10, doc="continuous: also trigger when the power's slope since the last "
                                                     "measurement would cross the trigger level within this time "
                                                     "(0 = off)"),
    "age_reference": Bool(False, doc="continuous: a trial is compared with the kept configuration's power "
                                     "extrapolated at its slope to the trial's instant (false: the paper's bit)"),
    "sequential_readings": Num(0, ge=0, le=1000, integer=True,
                               doc="continuous: a sequential test, first this many readings, the rest of repeats only "
                                   "when the mean is within sequential_margin_db of what it is compared with (0 = off)"),
    "sequential_margin_db": Num(1.0, ge=0, le=60, doc="continuous: a difference this large is decided on the first "
                                                      "readings of a sequential test"),
}
MOBILITY_EMULATOR = {
    "timing_profile": Str("auto", choices=("auto", "instant", "lab", "fast"),
                          doc="defaults of the three timings: auto = instant for stop_and_go, lab for continuous"),
    "switching_time_s": OptNum(None, ge=0, le=10, doc="time the emulated RIS takes to switch (null: the profile's)"),
    "measurement_time_s": OptNum(None, ge=0, le=10,
                                 doc="time the emulated sounder takes per reading (null: the profile's)"),
    "link_latency_s": OptNum(None, ge=0, le=10, doc="one-way latency of the UE-controller feedback link "
                                                    "(null: the profile's)"),
    "clock": Str("emulated", choices=("emulated", "wall"),
                 doc="continuous: emulated = the emulator owns the clock (reproducible); wall = it paces in real time"),
}
MOBILITY_CONTROLLER = {
    "track": {
        "max_local_trials": Num(8, ge=1, le=1000, integer=True,
                                doc="track: trials of one tracking adaptation (neighbouring codewords)"),
        "step_codewords": Num(4, ge=1, le=100, integer=True,
                              doc="track: the compass step in codewords (the codebook's angle_step_deg each)"),
        "acquire_after_misses": Num(3, ge=1, le=1000, integer=True,
                                    doc="track: adaptations in a row without a winning neighbour before a new "
                                        "acquisition"),
    },
}
MOBILITY_CONTROLLER["predict"] = {
    "lead_codewords": Num(5, ge=1, le=100, integer=True,
                          doc="predict: how many codewords ahead of the kept one (in its direction) the first probe is"),
    "elevation_probes": Bool(False, doc="predict: also probe the elevation neighbours before falling back to the "
                                        "tournament (off: azimuth and range only, for a path in one plane)"),
}
MOBILITY_EXPERIMENT = {
    "speeds_m_s": List([], Num(gt=0, le=100), unique=True,
                       doc="continuous: speeds simulate sweeps; empty = scan.speed_m_s only"),
}

# The schema. Nested dicts are sections; leaves are specs carrying the default.
SCHEMA: dict = {
    "scenario": {
        "frequency_hz": Num(23.8e9, gt=0, doc="centre frequency f"),
        "noise_dbm": Num(-90.0, doc="noise power P_N in eq. (3) and of the emulated sounder's samples"),
        "bs": {
            "position_m": Vec([1.5, -1.09, 0.0], 3, doc="BS antenna position a (Table III)"),
            "aim_m": Vec([0.0, 0.0, 0.0], 3, doc="point the BS horn is aimed at (default: RIS centre)"),
            "power_dbm": Num(10.0, doc="BS transmit power P_BS"),
            "gain_db": Num(19.0, ge=3.0103, doc="BS horn gain G_BS; its cos^q pattern has q = G/2 - 1 (G linear)"),
        },
        "ue": {
            "gain_db": Num(3.2, doc="UE antenna gain G_UE"),
            "pattern_q": Num(0.0, ge=0, doc="UE elevation pattern exponent; 0 = omnidirectional monopole"),
        },
        "ris": {
            "layout": Str("hexagonal-127", doc="built-in layout name or a .yaml/.csv layout file"),
            "element_spacing_m": Num(8.7e-3, gt=0, doc="nearest-neighbour distance d"),
            "element_size_m": Vec([6.6e-3, 6.6e-3], 2, Num(gt=0), doc="effective element size [d_y, d_z]"),
            "element_pattern_q": Num(1.0, ge=0, doc="element pattern cos^q; 1 = projected aperture"),
            "alphabet": List(
                [{"amplitude": 1.25, "phase_deg": 0.0}, {"amplitude": 0.0, "phase_deg": 0.0}],
                _reflection(), min_len=2, max_len=16, doc="reflection coefficients gamma_k",
            ),
            "off_state": _reflection() | {"amplitude": Num(0.0, ge=0.0)},
        },
        "impairments": {
            "amplitude_std_db": Num(0.0, ge=0, doc="per-element amplitude error, Gaussian in dB"),
            "phase_std_deg": Num(0.0, ge=0, doc="per-element phase error, Gaussian in degrees"),
            "failed_elements": Num(0.0, ge=0, le=1, doc="share of elements stuck in one (random) state"),
            "seed": Num(0, ge=0, integer=True),
        },
    },
    "scan": {
        "origin_m": Vec([0.34, 0.0, 0.0], 3, doc="first grid point (x, y, z)"),
        "step_m": Num(0.02, gt=0, doc="grid spacing in x and y"),
        "points": Vec([30, 46], 2, Num(ge=1, integer=True), doc="[nx, ny]"),
        "order": Str("serpentine", choices=("serpentine", "raster")),
        "repeats": Num(5, ge=1, le=1000, integer=True, doc="power readings averaged per measurement"),
        **MOBILITY_SCAN,
    },
    "experiment": {
        "thresholds_dbm": List([-75.0, -70.0, -65.0, -60.0], THRESHOLD_DBM, min_len=1, unique=True),
        "mc_iterations": Num(100, ge=1, integer=True, doc="random configurations per position for mc"),
        "seed": Num(1, ge=0, integer=True, doc="seed of the mc benchmark"),
        "algorithms": List(
            ["all"], Str(), min_len=1, unique=True,
            doc="algorithms simulate compares; 'all' = every built-in algorithm",
        ),
        **MOBILITY_EXPERIMENT,
    },
    "controller": {
        "algorithm": Str("algorithm1", doc="feedback algorithm the controller runs"),
        "max_trials": Num(100, ge=1, le=65535, integer=True, doc="trials per adaptation (I)"),
        "early_stop": Bool(False, doc="stop once the UE reports it is above the threshold"),
        "resume_order": Bool(False, doc="continue the subgroup order where the last adaptation stopped"),
        "seed": Num(1, ge=0, integer=True, doc="seed of the random initial configuration"),
        "bs_offset_m": Vec(
            [0.0, 0.0, 0.0], 3,
            doc="error of the BS position the controller believes in (added to scenario.bs.position_m)",
        ),
        "codebook": {
            "region_m": List(
                [], Vec(None, 2), max_len=3,
                doc="candidate UE region [[x0, x1], [y0, y1], [z0, z1]]; empty = scan area +- margin_m",
            ),
            "margin_m": Num(0.05, ge=0, doc="margin around the scan area of the default region"),
            "angle_step_deg": Num(1.0, gt=0, le=10, doc="azimuth and elevation spacing of the candidates"),
            "range_points": Num(4, ge=1, le=64, integer=True, doc="candidate ranges, geometric over the region"),
            "coarse_step_deg": Num(6.0, gt=0, doc="azimuth spacing of the tournament's first, coarse pass"),
            "refine": Str("marginal", choices=("marginal", "subgroups", "none"),
                          doc="what the trials left after the tournament flip"),
            "cache_dir": OptStr(None, doc="codebook cache directory; null = $RIS_TESTBED_CACHE or ~/.cache/ris-testbed"),
            "disk_cache": Bool(True, doc="keep built codebooks on disk (always memoised in the process)"),
        },
        "partition": {
            "initial_fraction": Num(0.25, gt=0, le=1, doc="share of elements the first random flip touches"),
        },
        "ue_timeout_s": Num(10.0, gt=0, doc="a UE silent this long mid-adaptation: abort, restore the kept configuration "
                                                 "(time_shared: a UE quiet this long is asked a Hello at its slot)"),
        "state_file": OptStr(None, doc="where the daemon keeps its kept configuration across restarts"),
        **MOBILITY_CONTROLLER,
    },
    "sounder": {
        "samples": Num(16, ge=1, le=1_000_000, integer=True, doc="complex samples averaged per reading"),
        "seed": Num(2, ge=0, integer=True, doc="seed of the sounder noise"),
    },
    "emulator": {
        **MOBILITY_EMULATOR,
        "positioner_speed_m_s": Num(0.0, ge=0, doc="speed of the emulated xy table between stop-and-go points; "
                                                   "0 = instantaneous"),
    },
    "network": {
        "emulator": _address(47810),
        "controller": _address(47811),
        "ue_agent": _address(47812),
        "tool": _address(47813),
        # Where `ris-testbed watch` listens, named by default so that `watch` works with the
        # daemons' own config; until a watch greets them the daemons send it nothing. Null host:
        # no monitor, and no telemetry at all.
        "monitor": {"host": OptHost("127.0.0.1", doc="IP address or host name of the live view's monitor (`ris-testbed watch`); "
                                                 "the daemons send it nothing until a watch greets them; "
                                                 "null = none, no telemetry at all"),
                    "port": Num(47814, ge=0, le=65535, integer=True)},
        "telemetry_interval_s": Num(0.1, ge=0.01, le=10.0,
                                    doc="how often the daemons send a batch of loop events to the monitor"),
        "rto_s": Num(0.05, gt=0, doc="retransmission timeout until a round trip to the peer has been measured"),
        "min_rto_s": Num(0.002, gt=0, doc="floor of the adaptive retransmission timeout (RFC 6298's is 1 s, "
                                         "for the Internet; 2 ms suits loopback and a quiet LAN)"),
        "max_rto_s": Num(1.0, gt=0, doc="ceiling of the retransmission timeout"),
        "max_tries": Num(8, ge=1, integer=True, doc="tries per request before the peer counts as silent"),
        "peer_timeout_s": Num(60.0, gt=0, doc="how long a daemon keeps retrying a silent peer before it gives up"),
        "key_file": OptStr(DEFAULT_KEY_FILE, doc="shared HMAC key (hex) file, mode 0600, written by `ris-testbed "
                                                 "keygen`; relative to the config file"),
        "key_env": OptStr(None, doc="environment variable holding the shared key (wins over key_file when set)"),
        "require_auth": Bool(True, doc="drop datagrams without a valid tag; needs a key unless set to false explicitly"),
        "event_loop": Str("asyncio", choices=("asyncio", "uvloop", "auto"),
                          doc="event loop of the daemons: uvloop (the 'fast' extra) is faster; auto = uvloop if installed"),
    },
    "limits": {
        "max_array_bytes": Num(4 * GIB, gt=0, integer=True,
                               doc="largest array a scan, layout or codebook may need (checked at start, "
                                   "the same on every host)"),
    },
    "drivers": {
        "ris": _driver(),
        "power_sensor": _driver(),
        "positioner": _driver(),
    },
}


# --- several UEs on one RIS (issue 30) ---------------------------------------------------------------
# Optional, and absent from DEFAULTS: a config without `ues:` is exactly today's single UE (its
# sections, run hashes and StartRun digests unchanged). With `ues:` every UE moves on its own path
# (scan.mode continuous) and the controller shares the RIS between them (`controller.sharing`).
MAX_UES = 8
UE_SCHEMA = {
    "id": Str(None, doc="the UE's label (distinct; the ue_id column of every record row)"),
    "offset_m": Vec([0.0, 0.0, 0.0], 3, doc="the scan's serpentine shifted by this much (x, y, z), unless "
                                           "points_m or trajectory_file is given"),
    "points_m": List([], Vec(None, 3), doc="the UE moves along these points at speed_m_s (empty: the serpentine)"),
    "trajectory_file": OptStr(None, doc="CSV t_s,x_m,y_m,z_m as scan.trajectory_file (wins over points_m); "
                                        "relative to the config file"),
    "speed_m_s": OptNum(None, gt=0, le=100, doc="the UE's speed (null: scan.speed_m_s)"),
    "threshold_dbm": OptNum(None, ge=-300.0, le=100.0,
                            doc="the UE's P_TS (null: each of experiment.thresholds_dbm, as one UE)"),
    "sounder_seed": OptNum(None, ge=0, integer=True, doc="seed of this UE's sounder noise (null: sounder.seed "
                                                        "plus the UE's index, so the first UE's is today's)"),
    "host": Host("127.0.0.1", doc="where this UE's ue-agent binds"),
    "port": OptNum(None, ge=0, le=65535, integer=True, doc="its port (null: the first UE's is network.ue_agent.port, "
                                                            "UE i's that port + 8 + i)"),
}
SHARING_SCHEMA = {
    "sharing": Str("joint", choices=("joint", "time_shared"),
                   doc="several UEs: joint = one configuration for all, every UE's bit per trial; time_shared "
                       "= a slot of slot_s per UE, its own kept configuration and adaptation in it"),
    "joint_rule": Str("no_ue_worse", choices=("no_ue_worse", "majority", "weakest_ue"),
                      doc="joint: which bits keep a flip: no UE worse, a majority not worse, or the weakest UE's"),
    "slot_s": Num(0.1, gt=0, le=60, doc="time_shared: each UE's slot of the frame"),
}
# What `simulate` sweeps over a `ues:` list; absent, one experiment of every UE under
# controller.sharing. Not run keys (a point of the sweep is a config of its own: its first N UEs,
# its sharing), so the run hash, which has no experiment section, never sees them.
SWEEP_UE_SCHEMA = {
    "ues_counts": List([], Num(None, ge=1, le=MAX_UES, integer=True), unique=True,
                       doc="several UEs: simulate sweeps N, running the first N UEs of ues: for each N "
                           "(empty: all of them)"),
    "sharing_modes": List([], Str(None, choices=("joint", "time_shared")), unique=True,
                          doc="several UEs: the sharing modes simulate sweeps (empty: controller.sharing only)"),
}
MULTI_UE_SCHEMA = {"ues": List(None, UE_SCHEMA, min_len=1, max_len=MAX_UES,
                               doc=f"several UEs on one RIS (1..{MAX_UES}; absent: the one UE of scan)"),
                   "controller": SHARING_SCHEMA, "experiment": SWEEP_UE_SCHEMA}


def _split_multi_ue(doc: Mapping) -> tuple[dict, dict]:
    """The document without the multi-UE keys, and those keys as given."""
    doc, given = dict(doc), {}
    if "ues" in doc:
        given["ues"] = doc.pop("ues")
    ctl = doc.get("controller")
    if isinstance(ctl, Mapping) and any(k in ctl for k in SHARING_SCHEMA):
        ctl = dict(ctl)
        given["controller"] = {k: ctl.pop(k) for k in list(ctl) if k in SHARING_SCHEMA}
        doc["controller"] = ctl
    exp = doc.get("experiment")
    if isinstance(exp, Mapping) and any(k in exp for k in SWEEP_UE_SCHEMA):
        exp = dict(exp)
        given["experiment"] = {k: exp.pop(k) for k in list(exp) if k in SWEEP_UE_SCHEMA}
        doc["experiment"] = exp
    return doc, given


def _check_multi_ue(cfg: dict, given: Mapping) -> None:
    """Check the multi-UE keys and put them into ``cfg`` (the sharing keys with their defaults,
    once there is a `ues:` list); raises ConfigError naming the key."""
    if "controller" in given:
        cfg["controller"].update(_check_section(SHARING_SCHEMA, given["controller"], "controller"))
    if "ues" not in given:
        if "experiment" in given:
            key = next(iter(given["experiment"]))
            raise ConfigError(f"experiment.{key}: sweeps several UEs, so it needs a ues: list")
        return
    ues = MULTI_UE_SCHEMA["ues"].check(given["ues"], "ues")
    sweep = _check_section(SWEEP_UE_SCHEMA, given.get("experiment", {}), "experiment")
    for n in sweep["ues_counts"]:
        if n > len(ues):
            raise ConfigError(f"experiment.ues_counts: {n} UEs, but ues: lists {len(ues)}")
    cfg["experiment"].update(sweep)
    seen = set()
    for n, ue in enumerate(ues):
        if ue["id"] in seen:
            raise ConfigError(f"ues[{n}].id: {ue['id']!r} names two UEs (ids must be distinct)")
        seen.add(ue["id"])
    if cfg["scan"]["mode"] != "continuous":
        raise ConfigError("ues: several UEs need scan.mode: continuous (each moves on its own path)")
    cfg["ues"] = ues
    net = cfg["network"]
    others = {(net[n]["host"], net[n]["port"]) for n in ("emulator", "controller", "tool")} | {
        (net["monitor"]["host"], net["monitor"]["port"])}
    addresses = [a for a in ue_addresses(cfg) if a[1]]
    for a in addresses:
        if addresses.count(a) > 1 or a in others:
            raise ConfigError(f"ues: two daemons share the address {a[0]}:{a[1]}")
    for key, spec in SHARING_SCHEMA.items():
        cfg["controller"].setdefault(key, spec.default)
    ctl = cfg["controller"]
    frame_s = len(ues) * ctl["slot_s"]
    if ctl["sharing"] == "time_shared" and len(ues) > 1 and ctl["ue_timeout_s"] <= frame_s:
        # a UE told to measure waits up to a frame for its next slot: that is no silence
        raise ConfigError(f"controller.ue_timeout_s: {ctl['ue_timeout_s']:g} s is not longer than a time-shared frame "
                          f"({len(ues)} UEs x controller.slot_s {ctl['slot_s']:g} s): every UE would time out waiting "
                          "for its slot")


def ue_addresses(cfg: Mapping) -> list[tuple[str, int]]:
    """Where each UE of `ues:` listens: its host and port (default: the first UE's is
    network.ue_agent's, UE i's that port plus 8 + i, past the tool's and the monitor's)."""
    base = cfg["network"]["ue_agent"]["port"]

    def port(n: int, given) -> int:
        if given is not None:
            return int(given)
        return 0 if not base else base if n == 0 else base + 8 + n

    return [(ue["host"], port(n, ue["port"])) for n, ue in enumerate(cfg.get("ues") or [])]


def _defaults(schema: dict) -> dict:
    return {k: _defaults(v) if isinstance(v, dict) else copy.deepcopy(v.default) for k, v in schema.items()}


DEFAULTS: dict = _defaults(SCHEMA)


def _check_node(spec, value, where: str):
    if isinstance(spec, dict):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: must be a mapping, got {_show(value)}")
        return _check_section(spec, value, where)
    return spec.check(value, where)


def _check_section(schema: dict, given: Mapping, where: str) -> dict:
    prefix = f"{where}." if where else ""
    for key in given:
        if key not in schema:
            near = ", ".join(sorted(schema))
            raise ConfigError(f"{prefix}{key}: unknown key (expected one of: {near})")
    out = {}
    for key, spec in schema.items():
        path = f"{prefix}{key}"
        if key in given:
            out[key] = _check_node(spec, given[key], path)
        elif isinstance(spec, dict):
            out[key] = _check_section(spec, {}, path)
        elif spec.default is None and not getattr(spec, "nullable", False):
            raise ConfigError(f"{path}: missing")
        else:
            out[key] = copy.deepcopy(spec.default)
    return out


def validate_config(doc: Mapping | None, source: str = "<config>") -> dict:
    """Check ``doc`` against the schema and fill in defaults; errors name ``source`` and the key."""
    if doc is None:
        doc = {}
    if not isinstance(doc, Mapping):
        raise ConfigError(f"{source}: the top level must be a mapping of sections")
    try:
        doc, multi = _split_multi_ue(doc)
        cfg = _check_section(SCHEMA, doc, "")
        _check_multi_ue(cfg, multi)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    _cross_checks(cfg, source)
    return cfg


def require_auth(cfg: Mapping) -> bool:
    """Whether the daemons drop untagged datagrams: yes unless ``network.require_auth: false``."""
    return bool(cfg["network"]["require_auth"])


def key_path(cfg: Mapping) -> str | None:
    """``network.key_file`` as a path: ``~`` expanded, relative to the config file's directory."""
    path = cfg["network"]["key_file"]
    if not path:
        return None
    path = os.path.expanduser(path)
    src = str(cfg.get("_source", "<config>"))
    if not os.path.isabs(path) and not src.startswith("<"):
        path = os.path.join(os.path.dirname(src), path)
    return path


def _cross_checks(cfg: dict, source: str) -> None:
    alphabet = cfg["scenario"]["ris"]["alphabet"]
    if len({(a["amplitude"], a["phase_deg"] % 360.0) for a in alphabet}) != len(alphabet):
        raise ConfigError(f"{source}: scenario.ris.alphabet: states must be distinct")
    if cfg["network"]["min_rto_s"] > cfg["network"]["max_rto_s"]:
        raise ConfigError(f"{source}: network.min_rto_s: must not exceed network.max_rto_s")
    ports = [(cfg["network"][n]["host"], cfg["network"][n]["port"]) for n in ("emulator", "controller", "ue_agent", "tool")]
    if cfg["network"]["monitor"]["host"] is not None:
        ports.append((cfg["network"]["monitor"]["host"], cfg["network"]["monitor"]["port"]))
    fixed = [p for p in ports if p[1] != 0]
    if len(set(fixed)) != len(fixed):
        raise ConfigError(f"{source}: network: two daemons share the address {fixed[0][0]}:{fixed[0][1]}")


def load_config(path: str | Path | None = None) -> dict:
    """Load and validate a YAML config; ``None`` gives the embedded defaults."""
    if path is None:
        return copy.deepcopy(DEFAULTS) | {"_source": "<defaults>"}
    src = str(path)
    doc = load_user_yaml(path, "config file")
    cfg = validate_config(doc, src)
    cfg["_source"] = src
    return cfg


def dump_config(cfg: Mapping) -> str:
    """The config as YAML without private keys (for metadata files)."""
    return yaml.safe_dump({k: v for k, v in cfg.items() if not k.startswith("_")}, sort_keys=False)


def source_of(cfg: Mapping) -> str:
    return str(cfg.get("_source", "<config>"))
