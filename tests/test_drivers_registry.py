"""Registry: built-in names, dotted paths to classes outside the project, entry points, and the
one-line ConfigErrors for every kind of mistake."""

from __future__ import annotations

import asyncio
import re
import sys
import textwrap
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import ris_core.drivers as drivers
from ris_core.drivers import (
    BUILTIN,
    ENTRY_POINT_GROUPS,
    Positioner,
    PowerSensor,
    RisDriver,
    create_driver,
    read_back,
)
from ris_core.drivers.opensourceris import OpenSourceRis
from ris_core.drivers.static import StaticPositioner, StaticPowerSensor, StaticRis
from ris_core.errors import ConfigError
from ris_core.model.layout import hexagonal_layout

SRC = "deploy/lab.yaml"
DOCS = Path(__file__).resolve().parents[1] / "docs" / "drivers.md"


def config_error(kind, spec, context=None) -> str:
    with pytest.raises(ConfigError) as info:
        create_driver(kind, spec, source=SRC, context=context)
    msg = str(info.value)
    assert "\n" not in msg, msg
    assert msg.startswith(f"{SRC}: drivers.{kind}"), msg
    return msg


# --- a module outside the project packages -----------------------------------------------------

PLUGIN = textwrap.dedent('''
    class Board:
        """Takes a required host, an optional gain and the layout from the program."""
        def __init__(self, host, gain=1.0, layout=None):
            if gain <= 0:
                raise ValueError("gain must be positive")
            self.host, self.gain, self.layout = host, gain, layout
            self.applied = []
        async def apply(self, states):
            self.applied.append(list(states))
        async def close(self):
            pass

    class NotAnRis:
        def __init__(self):
            pass
        def apply(self, states):  # not a coroutine
            pass
        async def close(self):
            pass

    class Sensor:
        def __init__(self, **options):
            self.options = options
        async def read_dbm(self, n):
            return [-50.0] * n
        async def close(self):
            pass

    def broken_factory(x):
        raise TypeError("x must be a string")
''')


@pytest.fixture
def plugin_dir(tmp_path, monkeypatch):
    pkg = tmp_path / "labplugins_t"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "boards.py").write_text(PLUGIN)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield tmp_path
    for name in [m for m in sys.modules if m.startswith("labplugins_t") or m.startswith("mylab")]:
        del sys.modules[name]


def test_builtin_names_map_to_their_modules():
    assert BUILTIN["ris"]["emulator"] == "ris_core.drivers.emulator:EmulatorRis"
    assert BUILTIN["power_sensor"]["emulator"] == "ris_core.drivers.emulator:EmulatorPowerSensor"
    assert BUILTIN["positioner"]["emulator"] == "ris_core.drivers.emulator:EmulatorPositioner"
    assert set(BUILTIN["ris"]) >= {"opensourceris", "openris", "static"}
    assert "scpi" in BUILTIN["power_sensor"] and "grbl" in BUILTIN["positioner"]
    assert ENTRY_POINT_GROUPS == {
        "ris": "ris_testbed.ris_drivers",
        "power_sensor": "ris_testbed.power_sensors",
        "positioner": "ris_testbed.positioners",
    }


def test_builtin_driver_gets_kwargs_and_layout_from_context():
    layout = hexagonal_layout()
    d = create_driver("ris", {"type": "opensourceris", "port": "/dev/ttyFAKE0", "timeout_s": 0.5,
                              "bit_map": {"rows": 16, "cols": 16}},
                      source=SRC, context={"layout": layout, "config": {}, "unrelated": object()})
    assert isinstance(d, OpenSourceRis) and isinstance(d, RisDriver)
    assert d.timeout_s == 0.5 and d.bit_map.num_elements == 127  # the layout reached the constructor


def test_static_drivers_are_built_and_behave():
    ris = create_driver("ris", {"type": "static"}, source=SRC)
    sensor = create_driver("power_sensor", {"type": "static", "power_dbm": -42.5}, source=SRC)
    table = create_driver("positioner", {"type": "static"}, source=SRC)
    assert isinstance(ris, StaticRis) and isinstance(sensor, StaticPowerSensor)
    assert isinstance(table, StaticPositioner) and isinstance(table, Positioner)
    assert isinstance(sensor, PowerSensor)

    async def go():
        await ris.apply([1, 0, 1])
        assert await read_back(ris) == [1, 0, 1]
        assert await sensor.read_dbm(3) == [-42.5, -42.5, -42.5]
        await table.move_to((0.1, 0.2, 0.3))
        assert table.position_m == (0.1, 0.2, 0.3)
        for d in (ris, sensor, table):
            await d.close()
            await d.close()

    asyncio.run(go())


def test_dotted_path_to_a_class_outside_the_project(plugin_dir):
    layout = hexagonal_layout()
    d = create_driver("ris", {"type": "labplugins_t.boards:Board", "host": "10.0.0.1", "gain": 2},
                      source=SRC, context={"layout": layout})
    assert type(d).__module__ == "labplugins_t.boards"
    assert d.host == "10.0.0.1" and d.gain == 2 and d.layout is layout
    asyncio.run(d.apply([0, 1]))
    assert d.applied == [[0, 1]]


def test_var_keyword_constructor_takes_any_key(plugin_dir):
    d = create_driver("power_sensor", {"type": "labplugins_t.boards:Sensor", "anything": 3}, source=SRC)
    assert d.options == {"anything": 3}


def test_unknown_type_lists_the_choices():
    msg = config_error("ris", {"type": "opensouceris", "port": "/dev/x"})
    assert msg.startswith(f"{SRC}: drivers.ris.type: unknown ris driver 'opensouceris'")
    assert "opensourceris" in msg and "package.module:Class" in msg


def test_type_of_another_kind_is_pointed_out():
    msg = config_error("positioner", {"type": "scpi", "host": "x"})
    assert "scpi is a power_sensor driver" in msg


def test_missing_type():
    assert config_error("ris", {"port": "/dev/x"}).startswith(f"{SRC}: drivers.ris.type: missing")


def test_unknown_argument_names_the_key_and_the_expected_ones():
    msg = config_error("ris", {"type": "opensourceris", "port": "/dev/x", "baudrat": 9600},
                       context={"layout": hexagonal_layout()})
    assert msg.startswith(f"{SRC}: drivers.ris.baudrat: unknown argument for opensourceris (expected one of: "
                          "port, baudrate, timeout_s, bit_map")
    assert "layout" not in msg.split("expected one of:")[1]  # supplied by the program, not settable


def test_missing_required_argument():
    msg = config_error("ris", {"type": "opensourceris"})
    assert msg == f"{SRC}: drivers.ris.port: missing required argument for opensourceris"


def test_context_names_cannot_be_set_from_yaml():
    msg = config_error("ris", {"type": "opensourceris", "port": "/dev/x", "layout": "hexagonal-127"})
    assert msg.startswith(f"{SRC}: drivers.ris.layout: is supplied by the program")


def test_constructor_value_error_becomes_config_error(plugin_dir):
    msg = config_error("ris", {"type": "labplugins_t.boards:Board", "host": "h", "gain": -1})
    assert msg == f"{SRC}: drivers.ris: labplugins_t.boards:Board: gain must be positive"


def test_constructor_type_error_becomes_config_error(plugin_dir):
    msg = config_error("ris", {"type": "labplugins_t.boards:broken_factory", "x": 1})
    assert "x must be a string" in msg


def test_argument_error_names_the_offending_key():
    msg = config_error("ris", {"type": "opensourceris", "port": "/dev/x", "bit_map": [3, 5, 3]})
    assert msg == f"{SRC}: drivers.ris.bit_map[2]: cell 3 is already used by entry 0 (opensourceris)"
    msg = config_error("power_sensor", {"type": "scpi", "host": "h", "timeout_s": 0})
    assert msg == f"{SRC}: drivers.power_sensor.timeout_s: must be > 0, got 0 (scpi)"


def test_import_failure_is_reported(plugin_dir):
    msg = config_error("ris", {"type": "labplugins_t.nosuch:Board"})
    assert msg.startswith(f"{SRC}: drivers.ris.type: cannot load labplugins_t.nosuch:Board: ModuleNotFoundError")
    msg = config_error("ris", {"type": "labplugins_t.boards:Nope"})
    assert "AttributeError" in msg


def test_object_without_the_protocol_is_refused(plugin_dir):
    msg = config_error("ris", {"type": "labplugins_t.boards:NotAnRis"})
    assert msg.startswith(f"{SRC}: drivers.ris.type: labplugins_t.boards:NotAnRis does not implement RisDriver")
    msg = config_error("positioner", {"type": "labplugins_t.boards:Board", "host": "h"})
    assert "does not implement Positioner" in msg


def test_spec_must_be_a_mapping():
    assert "must be a mapping" in config_error("ris", ["opensourceris"])


def test_entry_point_registration(tmp_path, plugin_dir, monkeypatch):
    dist = tmp_path / "labplugins_t-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: labplugins-t\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text(
        "[ris_testbed.ris_drivers]\nmyboard = labplugins_t.boards:Board\n"
        "static = labplugins_t.boards:Board\n")
    d = create_driver("ris", {"type": "myboard", "host": "h"}, source=SRC)
    assert type(d).__name__ == "Board"
    # a built-in name wins over an entry point of the same name
    assert isinstance(create_driver("ris", {"type": "static"}, source=SRC), StaticRis)
    # and the registered name shows up among the choices
    assert "myboard" in config_error("ris", {"type": "nope"})


def test_emulator_module_is_imported_lazily():
    code = ("import sys, ris_core.drivers; "
            "assert 'ris_core.drivers.emulator' not in sys.modules; "
            "assert 'ris_core.drivers.opensourceris' not in sys.modules; "
            "assert 'serial' not in sys.modules")
    import subprocess

    subprocess.run([sys.executable, "-c", code], check=True, timeout=30)


def test_docs_custom_driver_example_works(tmp_path, monkeypatch, plugin_dir):
    """The custom driver in docs/drivers.md, copied verbatim into mylab/ris.py, runs."""
    text = DOCS.read_text()
    block = re.search(r"```python\n(# mylab/ris\.py\n.*?)```", text, re.S)
    assert block, "docs/drivers.md lost its custom driver example"
    pkg = tmp_path / "mylab"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "ris.py").write_text(block.group(1))
    assert 'type: "mylab.ris:MyBoard"' in text

    async def go():
        lines = []

        async def board(reader, writer):
            while line := await reader.readline():
                lines.append(line)
                writer.write(b"OK\n")
            writer.close()

        server = await asyncio.start_server(board, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        try:
            layout = hexagonal_layout(rings=1)  # 7 elements
            d = create_driver("ris", {"type": "mylab.ris:MyBoard", "host": "127.0.0.1", "port": port},
                              source=SRC, context={"layout": layout})
            await d.apply([1, 0, 0, 1, 1, 0, 1])
            await d.close()
            await d.close()
        finally:
            server.close()
            await server.wait_closed()
        return lines

    assert asyncio.run(go()) == [b"1001101\n"]
    assert config_error("ris", {"type": "mylab.ris:MyBoard", "host": "h", "port": 0}).endswith(
        "mylab.ris:MyBoard: port must be 1..65535, got 0")


def test_kinds_are_checked():
    with pytest.raises(ValueError):
        create_driver("camera", {"type": "static"}, source=SRC)
    assert set(drivers.KINDS) == {"ris", "power_sensor", "positioner"}


# --- nothing but DeviceError comes out of a driver ---------------------------------------------

JUNK = st.one_of(
    st.none(), st.integers(), st.floats(allow_nan=True), st.text(max_size=5), st.binary(max_size=5),
    st.lists(st.one_of(st.integers(-3, 300), st.floats(allow_nan=True), st.text(max_size=2), st.none()), max_size=6),
    st.lists(st.lists(st.integers(0, 1), max_size=2), max_size=3),
    st.tuples(st.floats(allow_nan=True), st.floats(allow_infinity=True), st.floats()),
)


@settings(max_examples=60, deadline=None)
@given(JUNK)
def test_only_device_error_escapes_for_any_input(value):
    from ris_core.drivers.grbl import GrblPositioner
    from ris_core.drivers.openris import OpenRis
    from ris_core.drivers.scpi import ScpiPowerSensor
    from ris_core.errors import DeviceError

    # nothing listens on these, so every input either fails validation or fails to connect
    common = {"timeout_s": 0.05, "reconnect_attempts": 1, "reconnect_delay_s": 0.0}
    calls = [
        (OpenSourceRis(port="/nonexistent/ttyRIS", **common), "apply"),
        (OpenRis(host="127.0.0.1", port=9, **common), "apply"),
        (ScpiPowerSensor(host="127.0.0.1", port=9, **common), "read_dbm"),
        (GrblPositioner(port="/nonexistent/ttyGRBL", boot_s=0, **common), "move_to"),
        (StaticRis(), "apply"),
        (StaticPowerSensor(), "read_dbm"),
        (StaticPositioner(), "move_to"),
    ]

    async def go():
        for driver, method in calls:
            try:
                await getattr(driver, method)(value)
            except DeviceError:
                pass
            finally:
                await driver.close()

    asyncio.run(go())
