"""Files that are not what they seem (issue 25, parts 3 and 6).

Every file a user names is read bounded (ris_core/userfile.py): a config, grid, layout or
trajectory that is not UTF-8, nested 100 000 deep or swollen by aliases, and a key file that is a
FIFO, a device, someone else's, in a directory everyone can write, or all zeros, are each one line
and exit status 2 from every command that reads them, never a traceback, a hang or a MemoryError.
A daemon running without authentication says so once at start; the shipped configs use the key.
"""

from __future__ import annotations

import importlib
import json
import os
import resource
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from ris_core.config import DEFAULT_KEY_FILE, load_config
from ris_core.userfile import MAX_NESTING, MAX_YAML_NODES
from ris_testbed.cli import main as cli_main
from ris_testbed.procs import DaemonSet, run_config
from daemon_harness import small_config

ROOT = Path(__file__).resolve().parent.parent
CLI = [sys.executable, "-m", "ris_testbed.cli"]
DAEMONS = {"channel-emulator": "channel_emulator.daemon", "ris-controller": "ris_controller.daemon",
           "ue-agent": "ue_agent.daemon"}
PORTS = {n: {"port": 0} for n in ("emulator", "controller", "ue_agent", "tool")}
KEY = "5a" * 32  # a key that is none of the bad ones below


def _config(tmp_path, name="c.yaml", **sections) -> Path:
    doc = {"network": {**PORTS, "require_auth": False, "key_file": None}, "scan": {"points": [2, 2]}}
    for section, values in sections.items():
        doc[section] = {**doc.get(section, {}), **values}
    path = tmp_path / name
    path.write_text(yaml.safe_dump(doc))
    return path


def _one_line(capsys, code, expected_code=2) -> str:
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == expected_code and len(lines) == 1 and "Traceback" not in err, (code, err[-800:])
    return lines[0]


def _every_command(tmp_path, config: Path, *, grid: Path | None = None):
    """(name, exit status) of each command that reads ``config``, run in this process."""
    out = tmp_path / "out"
    yield "config --check", cli_main(["config", "--check", str(config)])
    yield "status", cli_main(["status", "--config", str(config), "--timeout-s", "0.1"])
    yield "simulate", cli_main(["simulate", "--config", str(config), "--out", str(out / "sim"), "--no-plots"])
    yield "campaign", cli_main(["campaign", "--config", str(config), "--grid", str(grid or config),
                                "--out", str(out / "campaign")])
    for name, module in DAEMONS.items():
        extra = ["--out", str(out / "ue")] if name == "ue-agent" else []
        yield name, importlib.import_module(module).main(["--config", str(config), *extra])


# --- text that is not UTF-8 -----------------------------------------------------------------------

def test_a_config_that_is_not_utf8_is_one_line_in_every_command(tmp_path, capsys):
    config = tmp_path / "latin1.yaml"
    text = yaml.safe_dump({"network": {**PORTS, "require_auth": False, "key_file": None}})
    config.write_bytes(text.encode() + "# réglage du banc\n".encode("latin-1"))
    at = f"line {text.count(chr(10)) + 1}: byte {len(text) + 4} (0xe9) is not UTF-8"
    for name, code in _every_command(tmp_path, config):
        line = _one_line(capsys, code)
        assert str(config) in line and at in line, (name, line)
    assert not (tmp_path / "out").exists()  # nothing was started, nothing written


def test_a_grid_that_is_not_utf8_is_one_line(tmp_path, capsys):
    grid = tmp_path / "grid.yaml"
    grid.write_bytes(b"experiment.seed: [1, 2]  # \xff\n")
    code = cli_main(["campaign", "--config", str(_config(tmp_path)), "--grid", str(grid),
                     "--out", str(tmp_path / "c")])
    line = _one_line(capsys, code)
    assert str(grid) in line and "byte 28 (0xff) is not UTF-8" in line


@pytest.mark.parametrize("suffix", [".yaml", ".csv"])
def test_a_layout_or_trajectory_file_that_is_not_utf8_is_one_line(tmp_path, capsys, suffix):
    layout = tmp_path / f"layout{suffix}"
    layout.write_bytes(b"id,y_m,z_m\n0,0.0,0.0\xe9\n" if suffix == ".csv" else b"elements: []  # \xe9t\xe9\n")
    code = cli_main(["config", "--check", str(_config(tmp_path, scenario={"ris": {"layout": str(layout)}}))])
    line = _one_line(capsys, code)
    assert "scenario.ris.layout" in line and str(layout) in line and "is not UTF-8" in line
    path = tmp_path / "path.csv"
    path.write_bytes(b"t_s,x_m,y_m,z_m\n0,0.3,0,0\n1,0.4,0,0 \x80\n")
    code = cli_main(["config", "--check", str(_config(tmp_path, "m.yaml", scan={"mode": "continuous",
                                                                               "trajectory_file": str(path)}))])
    line = _one_line(capsys, code)
    assert "scan.trajectory_file" in line and str(path) in line and "line 3" in line and "is not UTF-8" in line


# --- YAML that is too deep or too big -------------------------------------------------------------

def test_yaml_nested_100000_deep_is_one_line_not_a_recursion_error(tmp_path, capsys):
    deep = "[" * 100_000 + "]" * 100_000
    config = tmp_path / "deep.yaml"
    config.write_text(f"scan:\n  origin_m: {deep}\n")
    grid = tmp_path / "deep-grid.yaml"
    grid.write_text(f"experiment.seed: {deep}\n")
    layout = tmp_path / "deep-layout.yaml"
    layout.write_text(f"elements: {deep}\n")
    for name, code in _every_command(tmp_path, config):
        line = _one_line(capsys, code)
        assert str(config) in line and f"nested more than {MAX_NESTING} deep" in line, (name, line)
    code = cli_main(["campaign", "--config", str(_config(tmp_path)), "--grid", str(grid), "--out", str(tmp_path / "c")])
    assert f"{grid}: line 1: nested more than {MAX_NESTING} deep" in _one_line(capsys, code)
    code = cli_main(["config", "--check", str(_config(tmp_path, scenario={"ris": {"layout": str(layout)}}))])
    assert f"{layout}: line 1: nested more than" in _one_line(capsys, code)
    # as deep as a real file may be: accepted by the reader (and then refused by the schema)
    inner = MAX_NESTING - 2  # the document's mapping and scan's are two levels
    config.write_text("scan:\n  origin_m: " + "[" * inner + "]" * inner + "\n")
    assert "scan.origin_m: must be a list of 3 numbers" in _one_line(capsys, cli_main(["config", "--check", str(config)]))


def test_a_replayed_run_whose_record_is_too_deep_or_not_utf8_is_one_line(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_text("scan:\n  step_m: " + "[" * 100_000 + "]" * 100_000 + "\n")
    code = cli_main(["watch", str(run), "--http", "127.0.0.1:0"])
    assert f"{run / 'config.yaml'}: line 2: nested more than {MAX_NESTING} deep" in _one_line(capsys, code)
    record = b'{"config": {}, "host": "labo-\xe9"}'
    (run / "run.json").write_bytes(record)
    code = cli_main(["watch", str(run), "--http", "127.0.0.1:0"])
    at = record.index(b"\xe9") + 1
    assert f"{run / 'run.json'}: line 1: byte {at} (0xe9) is not UTF-8" in _one_line(capsys, code)


def test_an_alias_bomb_is_one_line_not_hours(tmp_path):
    # nine levels of ten aliases each: 10^9 values in 400 bytes; the schema's message about the
    # wrong type quoted it (repr), which ran for hours before the reader bounded what it builds
    items = ["- &a0 [1, 1, 1, 1, 1, 1, 1, 1, 1, 1]"]
    items += [f"- &a{i} [{', '.join([f'*a{i - 1}'] * 10)}]" for i in range(1, 9)]
    config = tmp_path / "bomb.yaml"
    config.write_text("scan:\n  step_m:\n" + "\n".join("    " + item for item in items) + "\n")
    run = _check(config)
    assert run.returncode == 2 and "Traceback" not in run.stderr, run.stderr[-500:]
    assert run.stderr.strip() == f"ris-testbed: error: {config}: line 8: more than {MAX_YAML_NODES} values (aliases expanded)"


def test_a_config_larger_than_the_bound_is_refused_before_it_is_parsed(tmp_path, capsys):
    config = _config(tmp_path)
    with config.open("a") as f:
        f.write(("#" + "x" * 1023 + "\n") * 5000)  # 5 MB of comments
    line = _one_line(capsys, cli_main(["config", "--check", str(config)]))
    assert str(config) in line and "more than a config file may be (4 MiB)" in line


def test_a_fifo_as_config_is_refused_without_waiting_for_a_writer(tmp_path):
    fifo = tmp_path / "config.yaml"
    os.mkfifo(fifo)
    run = subprocess.run([*CLI, "config", "--check", str(fifo)], capture_output=True, text=True, timeout=60,
                         stdin=subprocess.DEVNULL)
    assert run.returncode == 2 and "Traceback" not in run.stderr
    assert run.stderr.strip() == f"ris-testbed: error: {fifo}: the config file must be a regular file, this is a FIFO"


# --- key files ------------------------------------------------------------------------------------

def _keyed(tmp_path, key_file) -> Path:
    return _config(tmp_path, "keyed.yaml", network={"require_auth": True, "key_file": str(key_file)})


def _check(config: Path) -> subprocess.CompletedProcess:
    """``config --check`` in a child whose address space is bounded: a reader without a size limit
    meets MemoryError (a traceback) within seconds instead of swapping the machine."""
    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (3 * 2**30, 3 * 2**30))

    return subprocess.run([*CLI, "config", "--check", str(config)], capture_output=True, text=True, timeout=60,
                          stdin=subprocess.DEVNULL, preexec_fn=limit)


def test_a_fifo_or_a_device_as_key_file_is_one_line(tmp_path):
    fifo = tmp_path / "keys" / "testbed.key"
    fifo.parent.mkdir(mode=0o700)
    os.mkfifo(fifo, 0o600)
    for key_file, kind in ((fifo, "a FIFO"), ("/dev/zero", "a character device"),
                           ("/dev/urandom", "a character device")):
        config = _keyed(tmp_path, key_file)
        run = _check(config)
        assert run.returncode == 2 and "Traceback" not in run.stderr, (key_file, run.stderr[-500:])
        assert run.stderr.strip() == (f"ris-testbed: error: {config}: network.key_file: key file {key_file}: "
                                      f"must be a regular file, this is {kind}")


def _key(directory: Path, text: str = KEY + "\n", mode: int = 0o600) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / "testbed.key"
    path.write_text(text)
    path.chmod(mode)
    return path


def test_a_key_file_in_a_directory_everyone_can_write_is_refused(tmp_path, capsys):
    private = tmp_path / "private"
    private.mkdir(mode=0o700)
    for mode in (0o777, 0o1777):  # sticky or not: the key's own directory must be the user's
        shared = private / f"shared-{mode:o}"
        key = _key(shared)
        shared.chmod(mode)
        line = _one_line(capsys, cli_main(["config", "--check", str(_keyed(tmp_path, key))]))
        assert f"{shared} is writable by everyone" in line and "private directory" in line
    # above it, a directory everyone can write lets them rename ours away and put theirs in place,
    # unless it is sticky (as /tmp is)
    for mode, refused in ((0o777, True), (0o1777, False)):
        above = private / f"above-{mode:o}"
        key = _key(above / "mine")
        (above / "mine").chmod(0o700)
        above.chmod(mode)
        code = cli_main(["config", "--check", str(_keyed(tmp_path, key))])
        if refused:
            assert f"{above} is writable by everyone" in _one_line(capsys, code)
        else:
            assert code == 0, capsys.readouterr().err


@pytest.mark.skipif(os.geteuid() != 0, reason="making a file owned by another user needs root")
def test_a_key_file_owned_by_another_user_is_refused(tmp_path, capsys):
    key = _key(tmp_path / "keys")
    os.chown(key, 65534, 65534)  # nobody
    line = _one_line(capsys, cli_main(["config", "--check", str(_keyed(tmp_path, key))]))
    assert f"key file {key}: owned by uid 65534, not by this user (uid 0)" in line


def test_a_key_of_zeros_or_the_wrong_size_is_refused(tmp_path, capsys):
    for text, message in (("00" * 32 + "\n", "key is all zeros"),
                          ("# what it is for\n" + "00" * 16 + "\n", "key is all zeros"),
                          ("ab" * 65 + "\n", "key too long (65 bytes, at most 64)"),
                          ("#" * 5000 + "\n" + KEY + "\n", "5066 bytes, more than a key file has (4096)")):
        key = _key(tmp_path / "keys", text)
        line = _one_line(capsys, cli_main(["config", "--check", str(_keyed(tmp_path, key))]))
        assert f"network.key_file: key file {key}: {message}" in line and "abab" not in line
        key.unlink()


def test_keygen_and_the_documented_key_format_still_pass_every_rule(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cli_main(["keygen"]) == 0
    made = Path(os.path.expanduser(DEFAULT_KEY_FILE))
    assert made.stat().st_size == 65  # 64 hex digits and a newline
    capsys.readouterr()
    assert cli_main(["config", "--check", str(_keyed(tmp_path, made))]) == 0, capsys.readouterr().err
    commented = _key(tmp_path / "keys", f"# the lab's testbed key\n{KEY[:32]}\n")  # 16 bytes: the floor
    assert cli_main(["config", "--check", str(_keyed(tmp_path, commented))]) == 0, capsys.readouterr().err


# --- running unauthenticated ----------------------------------------------------------------------

def _start_lines(tmp_path, name, **network) -> list[dict]:
    cfg = small_config(network=network)
    path = run_config(cfg, tmp_path / f"{name}.yaml")
    with DaemonSet(path, tmp_path / f"logs-{name}") as d:
        d.start("emulator")  # returns once it logged "listening on"
    return [json.loads(ln) for ln in (tmp_path / f"logs-{name}" / "emulator.log").read_text().splitlines()
            if ln.startswith("{")]


def test_a_daemon_without_authentication_warns_once_at_start(tmp_path):
    lines = _start_lines(tmp_path, "open", require_auth=False, key_file=None)
    warned = [ln for ln in lines if ln.get("event") == "unauthenticated"]
    assert len(warned) == 1 and warned[0]["level"] == "warning", lines
    assert warned[0]["setting"] == "network.require_auth: false"
    assert "anyone who can send UDP to 127.0.0.1:" in warned[0]["exposes"] and "keygen" in warned[0]["fix"]
    started = next(i for i, ln in enumerate(lines) if ln.get("event") == "started")
    assert lines.index(warned[0]) < started  # at start, before it serves anything
    # authenticated (the local key run_config makes): no such line
    assert not [ln for ln in _start_lines(tmp_path, "keyed") if ln.get("event") == "unauthenticated"]


@pytest.mark.parametrize("name", ["mobility.yaml", "mobility-tracking.yaml"])
def test_the_shipped_mobility_configs_use_the_key_and_simulate_needs_none(tmp_path, capsys, monkeypatch, name):
    monkeypatch.setenv("HOME", str(tmp_path / "home"))  # no key yet
    shipped = load_config(ROOT / "deploy" / name)
    assert shipped["network"]["require_auth"] is True and shipped["network"]["key_file"] == DEFAULT_KEY_FILE
    # the daemons' check asks for `ris-testbed keygen`, as for deploy/testbed.yaml; after it, it passes
    assert "ris-testbed keygen" in _one_line(capsys, cli_main(["config", "--check", str(ROOT / "deploy" / name)]))
    assert cli_main(["keygen"]) == 0
    capsys.readouterr()
    assert cli_main(["config", "--check", str(ROOT / "deploy" / name)]) == 0, capsys.readouterr().err
    # simulate never needs a key: the shipped file, cut down to a few seconds, without one
    os.unlink(os.path.expanduser(DEFAULT_KEY_FILE))
    doc = yaml.safe_load((ROOT / "deploy" / name).read_text())
    doc["scan"]["points"] = [3, 2]
    doc["experiment"].update(speeds_m_s=[0.5], algorithms=["algorithm1"])
    small = tmp_path / name
    small.write_text(yaml.safe_dump(doc))
    assert cli_main(["simulate", "--config", str(small), "--out", str(tmp_path / "sim"), "--no-plots"]) == 0, \
        capsys.readouterr().err
