"""The three real daemons as OS processes on 127.0.0.1 (ephemeral ports), always cleaned up."""

import importlib
import sys

import pytest

from daemon_harness import rows, small_config, start_all, status
from ris_core.config import load_config
from ris_testbed.procs import run_config
from ris_testbed.simulate import run_simulation


def _daemon_run(tmp_path, event_loop: str):
    """A small scan (at most 30 trials per position) by the three daemons on ``event_loop``: the
    run's config, the emulator's and controller's status once the ue-agent ended, and every exit code."""
    cfg = small_config(controller={"max_trials": 30})
    cfg["network"]["event_loop"] = event_loop
    path, d = start_all(tmp_path, cfg)
    with d:
        assert d.wait("ue_agent", 120) == 0
        st = status(path, ("emulator", "controller"))
        codes = d.stop()
    return path, st, codes


@pytest.fixture(scope="module")
def asyncio_run(tmp_path_factory):
    """One run on the asyncio loop, read by the two tests below (neither writes into it): the
    small scan's checks and its row-for-row equality with simulate are of the same run."""
    tmp = tmp_path_factory.mktemp("daemons")
    return (tmp, *_daemon_run(tmp, "asyncio"))


def test_small_scan_over_udp_and_final_configuration_matches(asyncio_run):
    tmp_path, _, st, codes = asyncio_run
    # what the RIS shows is what the controller kept
    assert st["emulator"]["configuration"] == st["controller"]["kept"]
    assert st["controller"]["state"] == "idle"
    assert st["controller"]["trials"] == st["controller"]["kept_flips"] + st["controller"]["reverted"]
    assert codes == {"emulator": 0, "controller": 0, "ue_agent": 0}
    res = rows(tmp_path / "out" / "results.csv")
    assert len(res) == 12 and {r["strategy"] for r in res} == {"algorithm1"}
    assert all(0 <= int(r["trials"]) <= 30 for r in res)
    trace = rows(tmp_path / "out" / "trace.csv")
    assert len(trace) == sum(int(r["trials"]) for r in res) == st["controller"]["trials"]
    for name in ("emulator", "controller", "ue_agent"):
        log = (tmp_path / "logs" / f"{name}.log").read_text()
        assert "Traceback" not in log and '"event": "started"' in log


@pytest.mark.parametrize("event_loop", ["asyncio", "uvloop"])
def test_lossless_daemon_run_equals_simulate_row_for_row(request, tmp_path, event_loop):
    if event_loop == "uvloop":
        pytest.importorskip("uvloop")
        run_dir = tmp_path
        path, _, codes = _daemon_run(run_dir, event_loop)
    else:
        run_dir, path, _, codes = request.getfixturevalue("asyncio_run")
    assert codes["ue_agent"] == 0
    sim = tmp_path / "sim"
    sim_cfg = load_config(path)
    sim_cfg["experiment"]["algorithms"] = ["algorithm1"]
    run_simulation(sim_cfg, sim, plots=False)
    assert rows(run_dir / "out" / "results.csv") == rows(sim / "results.csv", "algorithm1")
    assert rows(run_dir / "out" / "trace.csv") == rows(sim / "trace.csv", "algorithm1")
    for name in ("emulator", "controller", "ue_agent"):  # each daemon ran on the loop it was told to
        assert f'"event_loop": "{event_loop}"' in (run_dir / "logs" / f"{name}.log").read_text()
    assert any(int(r["trials"]) > 0 for r in rows(sim / "results.csv", "algorithm1"))


def _run_main(module: str, argv: list[str], capsys) -> tuple[int, str]:
    """The daemon's ``main`` in this process (what ``python -m module`` runs): its exit status and
    stderr. Not a process of its own: what is checked is the status and the one line, and a
    traceback here fails the test as surely as one on a child's stderr."""
    capsys.readouterr()
    code = importlib.import_module(module).main(argv)
    return code, capsys.readouterr().err


@pytest.mark.parametrize("module", ["channel_emulator.daemon", "ris_controller.daemon", "ue_agent.daemon"])
def test_bad_config_and_port_in_use_exit_2(tmp_path, module, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("network:\n  controller: {prot: 1}\n")
    code, err = _run_main(module, ["--config", str(bad)], capsys)
    assert code == 2 and "network.controller.prot" in err and "Traceback" not in err
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    try:
        port = s.getsockname()[1]
        name = {"channel_emulator.daemon": "emulator", "ris_controller.daemon": "controller",
                "ue_agent.daemon": "ue_agent"}[module]
        cfg = small_config()
        path = run_config(cfg, tmp_path / "run.yaml")
        text = path.read_text()
        import yaml

        doc = yaml.safe_load(text)
        doc["network"][name]["port"] = port
        path.write_text(yaml.safe_dump(doc))
        code, err = _run_main(module, ["--config", str(path), "--out", str(tmp_path / "o")]
                              if name == "ue_agent" else ["--config", str(path)], capsys)
        assert code == 2, err
        assert "cannot bind" in err and f"network.{name}" in err and "Traceback" not in err
    finally:
        s.close()


def test_event_loop_choice(monkeypatch):
    from ris_core.config import ConfigError
    from ris_core.shell.daemon import event_loop_factory

    cfg = small_config()
    cfg["network"]["event_loop"] = "asyncio"
    assert event_loop_factory(cfg) is None
    uvloop = pytest.importorskip("uvloop")
    for choice in ("uvloop", "auto"):
        cfg["network"]["event_loop"] = choice
        assert event_loop_factory(cfg) is uvloop.new_event_loop
    monkeypatch.setitem(sys.modules, "uvloop", None)  # as if it were not installed
    cfg["network"]["event_loop"] = "auto"
    assert event_loop_factory(cfg) is None
    cfg["network"]["event_loop"] = "uvloop"
    with pytest.raises(ConfigError, match="network.event_loop: uvloop is not installed"):
        event_loop_factory(cfg)


def test_event_loop_must_be_known(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("network:\n  event_loop: trio\n")
    code, err = _run_main("ris_controller.daemon", ["--config", str(bad)], capsys)
    assert code == 2 and "network.event_loop: must be one of asyncio, uvloop, auto" in err
