"""Driver and network argument values are checked by `config --check` (issue 26, item 4).

Each built-in driver declares its arguments (``ARGUMENTS``: name -> a ris_core.config spec, plus
the checks across them); its constructor and ``config --check`` use that one declaration. So every
value a constructor refuses is refused by ``config --check`` in the same one line, without opening
a port or looking up a host, and a network host is checked as a host.
"""

from __future__ import annotations

import importlib

import pytest
import yaml

from daemon_harness import run_main
from ris_core.config import DEFAULTS, SerialPort, is_host
from ris_core.drivers import create_driver
from ris_core.errors import ConfigError
from ris_core.model.signal_model import layout_from_config
from ris_testbed.cli import main as cli_main

OSR = {"type": "opensourceris", "port": "/dev/ttyUSB0"}
ORIS = {"type": "openris", "host": "192.168.4.1"}
SCPI = {"type": "scpi", "host": "192.168.0.20"}
GRBL = {"type": "grbl", "port": "/dev/ttyACM0"}
CELLS_127 = list(range(127))

# (kind, drivers.<kind>, the fragment of the one line after "drivers.<kind>.")
BAD = [
    # opensourceris
    ("ris", {"type": "opensourceris"}, "port: missing required argument for opensourceris"),
    ("ris", OSR | {"port": ""}, "port: must be a non-empty string"),
    ("ris", OSR | {"port": 5}, "port: must be a non-empty string, got 5"),
    ("ris", OSR | {"port": "/dev/tty USB0"}, "port: must be a device path or a pyserial URL"),
    ("ris", OSR | {"port": "http://lab-pi:80"}, "port: unknown URL scheme 'http'"),
    ("ris", OSR | {"port": "socket://bad_host:7000"}, "port: socket:// needs HOST:PORT"),
    ("ris", OSR | {"port": "socket://127.0.0.1:70000"}, "port: socket:// needs HOST:PORT"),
    ("ris", OSR | {"baudrate": 0}, "baudrate: must be > 0, got 0"),
    ("ris", OSR | {"baudrate": 9600.5}, "baudrate: must be an integer"),
    ("ris", OSR | {"timeout_s": 0}, "timeout_s: must be > 0"),
    ("ris", OSR | {"timeout_s": "fast"}, "timeout_s: must be a number"),
    ("ris", OSR | {"timeout_s": float("nan")}, "timeout_s: must be finite"),
    ("ris", OSR | {"echo_check": "yes"}, "echo_check: must be true or false"),
    ("ris", OSR | {"verify": 1}, "verify: must be true or false"),
    ("ris", OSR | {"echo_check": True, "verify": False}, "verify: is the old name of echo_check"),
    ("ris", OSR | {"reset_on_connect": "no"}, "reset_on_connect: must be true or false"),
    ("ris", OSR | {"state_values": []}, "state_values: needs at least 1 entry"),
    ("ris", OSR | {"state_values": [0, 2]}, "state_values[1]: must be <= 1, got 2"),
    ("ris", OSR | {"state_values": "01"}, "state_values: must be a list"),
    ("ris", OSR | {"bit_map": "diagonal"}, "bit_map: unknown mapping 'diagonal'"),
    ("ris", OSR | {"bit_map": 3}, "bit_map: must be identity, a list of cell indices or a mapping"),
    ("ris", OSR | {"bit_map": [0, 1]}, "bit_map: has 2 entries but the layout has 127 elements"),
    ("ris", OSR | {"bit_map": CELLS_127[:-1] + [0]}, "bit_map[126]: cell 0 is already used by entry 0"),
    ("ris", OSR | {"bit_map": CELLS_127[:-1] + [256]}, "bit_map[126]: cell 256 is out of range 0..255"),
    ("ris", OSR | {"bit_map": {"rows": 16}}, "bit_map.cols: missing"),
    ("ris", OSR | {"bit_map": {"rows": 4, "cols": 4}}, "bit_map: 127 elements do not fit on a 4 x 4 grid"),
    ("ris", OSR | {"bit_map": {"rows": 16, "cols": 16, "order": "diagonal"}}, "bit_map.order: must be"),
    ("ris", OSR | {"bit_map": {"rows": 20, "cols": 20}}, "bit_map: a 20 x 20 grid has more cells than the board"),
    ("ris", OSR | {"reconnect_attempts": 0}, "reconnect_attempts: must be >= 1"),
    ("ris", OSR | {"reconnect_delay_s": -1}, "reconnect_delay_s: must be >= 0"),
    ("ris", OSR | {"baud": 9600}, "baud: unknown argument for opensourceris"),
    ("ris", OSR | {"layout": "hexagonal-127"}, "layout: is supplied by the program"),
    # openris: the two, then the rest
    ("ris", ORIS | {"tiles": [4]}, "tiles[0]: tile 4 is not one the server knows (1, 2, 3;"),
    ("ris", ORIS | {"tile": 4}, "tile: tile 4 is not one the server knows"),
    ("ris", ORIS | {"tile": 0}, "tile: tile 0 is not one the server knows"),
    ("ris", ORIS | {"tile": 1.5}, "tile: must be an integer"),
    ("ris", ORIS | {"tiles": []}, "tiles: needs at least 1 entry"),
    ("ris", ORIS | {"tiles": [1, 1]}, "tiles: entries must be distinct"),
    ("ris", ORIS | {"tiles": 2}, "tiles: must be a list"),
    ("ris", ORIS | {"tiles": [1, 5], "known_tiles": [1, 2, 3, 4]}, "tiles[1]: tile 5 is not one the server knows"),
    ("ris", ORIS | {"known_tiles": []}, "known_tiles: needs at least 1 entry"),
    ("ris", ORIS | {"known_tiles": [1, 100]}, "known_tiles[1]: must be <= 99, got 100"),
    ("ris", {"type": "openris"}, "host: missing required argument for openris"),
    ("ris", ORIS | {"host": "not an ip;rm -rf"}, "host: must be an IP address or a host name"),
    ("ris", ORIS | {"host": "192.168.4.300"}, "host: must be an IP address or a host name"),
    ("ris", ORIS | {"host": 17}, "host: must be an IP address or a host name, got 17"),
    ("ris", ORIS | {"port": 0}, "port: must be >= 1, got 0"),
    ("ris", ORIS | {"port": 70000}, "port: must be <= 65535"),
    ("ris", ORIS | {"timeout_s": -1}, "timeout_s: must be > 0"),
    ("ris", ORIS | {"state_codes": [0, 4]}, "state_codes[1]: must be <= 3, got 4"),
    ("ris", ORIS | {"state_codes": []}, "state_codes: needs at least 1 entry"),
    ("ris", ORIS | {"bit_map": "wire"}, "bit_map: unknown mapping 'wire'"),
    # one tile is 256 cells, two are 512: the bit map is checked on the board the tiles make
    ("ris", ORIS | {"bit_map": CELLS_127[:-1] + [300]}, "bit_map[126]: cell 300 is out of range 0..255"),
    ("ris", ORIS | {"reconnect_attempts": 2.5}, "reconnect_attempts: must be an integer"),
    # scpi
    ("power_sensor", {"type": "scpi"}, "host: give exactly one of host (raw socket) and resource (VISA)"),
    ("power_sensor", SCPI | {"resource": "USB0::1::INSTR"}, "host: give exactly one of host"),
    ("power_sensor", SCPI | {"host": "bad host!"}, "host: must be an IP address or a host name"),
    ("power_sensor", SCPI | {"port": 0}, "port: must be >= 1"),
    ("power_sensor", {"type": "scpi", "resource": ""}, "resource: must be a non-empty string"),
    ("power_sensor", SCPI | {"query": "MEAS:POW"}, "query: must be one SCPI query ending in '?'"),
    ("power_sensor", SCPI | {"query": "*RST\nMEAS:POW?"}, "query: must be one SCPI query ending in '?'"),
    ("power_sensor", SCPI | {"query": ""}, "query: must be a non-empty string"),
    ("power_sensor", SCPI | {"setup": "*RST"}, "setup: must be a list"),
    ("power_sensor", SCPI | {"setup": ["*RST\nSYST:PRES"]}, "setup[0]: must be one command, without newlines"),
    ("power_sensor", SCPI | {"setup": ["*RST", 3]}, "setup[1]: must be a non-empty string"),
    ("power_sensor", SCPI | {"timeout_s": 0}, "timeout_s: must be > 0"),
    ("power_sensor", SCPI | {"identify": "yes"}, "identify: must be true or false"),
    ("power_sensor", SCPI | {"check_errors": 0}, "check_errors: must be true or false"),
    ("power_sensor", SCPI | {"visa_library": 3}, "visa_library: must be a string"),
    ("power_sensor", SCPI | {"reconnect_delay_s": "soon"}, "reconnect_delay_s: must be a number"),
    # static power sensor
    ("power_sensor", {"type": "static", "power_dbm": "loud"}, "power_dbm: must be a number"),
    ("power_sensor", {"type": "static", "power_dbm": float("inf")}, "power_dbm: must be finite"),
    # grbl
    ("positioner", {"type": "grbl"}, "port: missing required argument for grbl"),
    ("positioner", GRBL | {"port": ""}, "port: must be a non-empty string"),
    ("positioner", GRBL | {"port": "rfc2217://:2217"}, "port: rfc2217:// needs HOST:PORT"),
    ("positioner", GRBL | {"baudrate": -1}, "baudrate: must be > 0"),
    ("positioner", GRBL | {"timeout_s": 0}, "timeout_s: must be > 0"),
    ("positioner", GRBL | {"origin_m": [0, 0]}, "origin_m: must be a list of 3 numbers"),
    ("positioner", GRBL | {"origin_m": [0, "a", 0]}, "origin_m[1]: must be a number"),
    ("positioner", GRBL | {"feed_mm_min": 0}, "feed_mm_min: must be > 0"),
    ("positioner", GRBL | {"axes": "XZ"}, "axes: must be one of XY, XYZ, got 'XZ'"),
    ("positioner", GRBL | {"travel_mm": [300]}, "travel_mm: must list 2 lengths in mm for axes XY"),
    ("positioner", GRBL | {"axes": "XYZ", "travel_mm": [300, 300]}, "travel_mm: must list 3 lengths"),
    ("positioner", GRBL | {"travel_mm": [300, -1]}, "travel_mm[1]: must be > 0"),
    ("positioner", GRBL | {"travel_mm": 300}, "travel_mm: must be a list"),
    ("positioner", GRBL | {"tolerance_mm": 0}, "tolerance_mm: must be > 0"),
    ("positioner", GRBL | {"move_timeout_s": 0}, "move_timeout_s: must be > 0"),
    ("positioner", GRBL | {"poll_interval_s": 0}, "poll_interval_s: must be > 0"),
    ("positioner", GRBL | {"boot_s": -1}, "boot_s: must be >= 0"),
    ("positioner", GRBL | {"unlock": "yes"}, "unlock: must be true or false"),
    ("positioner", GRBL | {"read_settings": 1}, "read_settings: must be true or false"),
    ("positioner", GRBL | {"max_feed_mm_min": 0}, "max_feed_mm_min: must be > 0"),
    ("positioner", GRBL | {"accel_mm_s2": -5}, "accel_mm_s2: must be > 0"),
    ("positioner", GRBL | {"junction_deviation_mm": 0}, "junction_deviation_mm: must be > 0"),
    ("positioner", GRBL | {"reconnect_attempts": 0}, "reconnect_attempts: must be >= 1"),
    # static positioner and RIS, emulator drivers (these take no YAML arguments)
    ("positioner", {"type": "static", "prompt": "yes"}, "prompt: must be true or false"),
    ("ris", {"type": "static", "states": [0]}, "states: unknown argument for static (expected one of: none)"),
    ("ris", {"type": "emulator", "port": 1}, "port: unknown argument for emulator"),
    ("positioner", {"type": "emulator", "endpoint": 1}, "endpoint: is supplied by the program"),
]


@pytest.fixture
def key(tmp_path):
    path = tmp_path / "ok.key"
    path.write_text("ab" * 32 + "\n")
    path.chmod(0o600)
    return str(path)


def _write(tmp_path, doc, name="lab.yaml"):
    path = tmp_path / name
    path.write_text(yaml.safe_dump(doc))
    return path


def _check(path, capsys) -> tuple[int, list[str], str]:
    code = cli_main(["config", "--check", str(path)])
    out, err = capsys.readouterr()
    return code, err.strip().splitlines(), out


@pytest.mark.parametrize("kind, spec, fragment", BAD, ids=[f"{k}-{s['type']}-{f.split(':')[0]}" for k, s, f in BAD])
def test_config_check_refuses_what_the_constructor_refuses_in_one_line(tmp_path, capsys, key, kind, spec, fragment):
    path = _write(tmp_path, {"network": {"key_file": key}, "drivers": {kind: spec}})
    code, lines, out = _check(path, capsys)
    assert code == 2 and len(lines) == 1, lines
    assert f"{path}: drivers.{kind}.{fragment}" in lines[0], lines[0]
    assert "ok" not in out
    if spec["type"] == "emulator":
        return  # built by the daemons only, with their socket
    # The constructor refuses the same value with the same line: the rule is written once.
    context = {"layout": layout_from_config(DEFAULTS)} if kind == "ris" else {}
    with pytest.raises(ConfigError) as info:
        create_driver(kind, spec, source=str(path), context=context)
    assert lines[0] == f"ris-testbed: error: {info.value}"


GOOD = [
    ("ris", OSR | {"port": "socket://127.0.0.1:7000", "echo_check": True, "state_values": [1, 0],
                   "bit_map": {"rows": 16, "cols": 16}}),
    ("ris", OSR | {"port": "rfc2217://lab-pi.local:2217", "verify": True, "bit_map": CELLS_127[::-1]}),
    ("ris", OSR | {"port": "/dev/serial/by-id/usb-FTDI_FT232R-if00-port0"}),
    ("ris", ORIS | {"host": "lab-pi.example.org", "tiles": [3, 1]}),
    ("ris", ORIS | {"host": "fe80::1", "tiles": [4, 7], "known_tiles": [4, 7], "state_codes": [0, 2]}),
    ("power_sensor", {"type": "scpi", "resource": "TCPIP0::192.168.0.20::inst0::INSTR", "setup": ["*RST"]}),
    ("positioner", GRBL | {"axes": "XYZ", "travel_mm": [300, 300, 50], "feed_mm_min": 1200}),
    ("positioner", {"type": "static", "prompt": True}),
]


@pytest.mark.parametrize("kind, spec", GOOD)
def test_config_check_accepts_good_values_without_opening_or_looking_up(tmp_path, capsys, key, kind, spec):
    # none of these devices or names exists here: config --check must not try to reach them
    path = _write(tmp_path, {"network": {"key_file": key}, "drivers": {kind: spec}})
    code, lines, out = _check(path, capsys)
    assert code == 0 and out.strip() == f"{path}: ok", (lines, out)


@pytest.mark.parametrize("section, host", [
    ("emulator", "not an ip;rm -rf"),
    ("controller", "300.1.1.1"),
    ("ue_agent", ""),
    ("tool", "-lab.example.org"),
    ("monitor", "two words"),
])
def test_a_network_host_is_checked_as_a_host(tmp_path, capsys, key, section, host):
    path = _write(tmp_path, {"network": {"key_file": key, section: {"host": host}}})
    code, lines, _ = _check(path, capsys)
    assert code == 2 and len(lines) == 1, lines
    assert f"{path}: network.{section}.host: must be an IP address or a host name" in lines[0]


@pytest.mark.parametrize("text, ok", [
    ("127.0.0.1", True), ("0.0.0.0", True), ("::", True), ("::1", True), ("localhost", True),
    ("lab-pi.local", True), ("ris-1.lab.example.org.", True), ("3com.net", True),
    ("not an ip;rm -rf", False), ("192.168.0.300", False), ("1.2.3", False), ("-a.org", False),
    ("a-.org", False), ("a..org", False), ("host_name", False), ("a" * 64 + ".org", False),
    (".".join(["a" * 60] * 5), False), ("", False),
])
def test_host_syntax_is_rfc_1123_or_an_ip_literal(text, ok):
    assert is_host(text) is ok


def test_a_serial_port_spec_never_opens_the_port():
    spec = SerialPort()
    for port in ("/dev/ttyUSB9", "COM7", "loop://", "socket://[::1]:7000", "spy://"):
        assert spec.check(port, "port") == port


_MODULES = {"emulator": "channel_emulator.daemon", "controller": "ris_controller.daemon",
            "ue_agent": "ue_agent.daemon"}


@pytest.mark.parametrize("name", list(_MODULES))
def test_a_bind_host_that_does_not_resolve_is_one_line_at_daemon_start(tmp_path, key, name, capsys):
    # RFC 6761: names under .invalid never resolve, so the syntax check passes and the lookup fails
    ports = {n: {"port": 0} for n in ("emulator", "controller", "ue_agent", "tool")}
    ports[name] = {"host": "no-such-host.invalid", "port": 0}
    path = _write(tmp_path, {"network": {"key_file": key, **ports}})
    extra = ["--out", str(tmp_path / "out")] if name == "ue_agent" else []
    # the daemon's main in process (tests/daemon_harness.py: run_main): it refuses before binding
    run = run_main(importlib.import_module(_MODULES[name]).main, ["--config", str(path), *extra], capsys)
    lines = run.stderr.strip().splitlines()
    assert run.returncode == 2 and len(lines) == 1, run.stderr[-800:]
    assert f"{path}: network.{name}.host: cannot resolve 'no-such-host.invalid'" in lines[0]
    assert "Traceback" not in run.stderr


@pytest.mark.parametrize("text, ok", [
    ("controller=127.0.0.1:47811", True), ("ue_agent=[::1]:47812", True), ("emulator=lab-pi.local:47810", True),
    ("emulator=not an ip;rm -rf:47810", False), ("controller=192.168.0.300:47811", False), ("tool=:47813", False),
])
def test_a_peer_override_host_is_checked_as_a_host(text, ok):
    import argparse

    from ris_core.shell.daemon import parse_peer

    if ok:
        name, (host, port) = parse_peer(text)
        assert f"{name}=" in text and host in text and str(port) in text
    else:
        with pytest.raises(argparse.ArgumentTypeError, match="expected NAME=HOST:PORT"):
            parse_peer(text)
