"""A bad configuration stops every daemon at start: exit status 2 and one line naming the file and
the key (unknown key and port in use are in tests/test_daemons.py, the loader's messages in
tests/test_config.py). The daemons share one file, so each of them checks all of it."""

from __future__ import annotations

import json
import subprocess
import sys

import yaml

MODULES = {"emulator": "channel_emulator.daemon", "controller": "ris_controller.daemon", "ue_agent": "ue_agent.daemon"}

# Ports 0 everywhere: a config wrongly accepted must not take the well-known ports.
_PORTS = {n: {"port": 0} for n in ("emulator", "controller", "ue_agent", "tool")}
# One hex digit short of a key: the message must not quote it (it is almost a secret).
SECRET = "ab" * 31 + "a"


def _cases(tmp_path) -> dict[str, tuple[dict, str]]:
    almost = tmp_path / "almost.key"
    almost.write_text(SECRET + "\n")
    almost.chmod(0o600)
    shared = tmp_path / "shared.key"
    shared.write_text("ab" * 32 + "\n")
    shared.chmod(0o644)
    return {
        "wrong type": ({"scan": {"repeats": "many"}}, "scan.repeats: must be an integer"),
        "negative step": ({"scan": {"step_m": -0.02}}, "scan.step_m: must be > 0"),
        "empty thresholds": ({"experiment": {"thresholds_dbm": []}}, "experiment.thresholds_dbm: needs at least 1"),
        "unknown layout": ({"scenario": {"ris": {"layout": "triangle-9"}}}, "scenario.ris.layout: triangle-9"),
        "unknown driver": ({"drivers": {"positioner": {"type": "warp-drive"}}},
                           "drivers.positioner.type: unknown positioner driver 'warp-drive'"),
        "tile the server lacks": ({"drivers": {"ris": {"type": "openris", "host": "127.0.0.1", "tiles": [4]}}},
                                  "drivers.ris.tiles[0]: tile 4 is not one the server knows"),
        "bad host": ({"network": {"emulator": {"host": "not an ip;rm -rf", "port": 0}}},
                     "network.emulator.host: must be an IP address or a host name"),
        "key file is a directory": ({"network": {"key_file": str(tmp_path)}}, "must be a regular file, this is a directory"),
        "key file not hex": ({"network": {"key_file": str(almost)}}, "network.key_file: key file"),
        "key variable unset": ({"network": {"key_env": "RIS_TESTBED_NO_SUCH_VARIABLE"}},
                               "network.key_env: environment variable RIS_TESTBED_NO_SUCH_VARIABLE is not set"),
        "auth without key": ({"network": {"key_file": None}}, "network.key_file: authentication is on and no key"),
        "missing key file": ({"network": {"key_file": str(tmp_path / "none.key")}},
                             "network.key_file: no key at"),
        "key readable by others": ({"network": {"key_file": str(shared)}}, "permissions 0644 are too open"),
    }


# Run in one child process per daemon (starting 27 interpreters would dominate the test): the
# daemon's real main() for each config, its stderr captured per case. A config wrongly accepted
# makes the child run the daemon instead; the parent's timeout then fails the test.
_CHILD = """
import contextlib, io, json, sys
import importlib
main = importlib.import_module(sys.argv[1]).main
out = []
for path, extra in json.loads(sys.argv[2]):
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = main(["--config", path, *extra])
    out.append([code, err.getvalue()])
print(json.dumps(out))
"""


def test_every_daemon_refuses_a_bad_config_in_one_line_with_status_2(tmp_path):
    cases = []
    for i, (case, (doc, message)) in enumerate(_cases(tmp_path).items()):
        doc = {**doc, "network": {**_PORTS, **doc.get("network", {})}}
        path = tmp_path / f"bad-{i}.yaml"
        path.write_text(yaml.safe_dump(doc))
        cases.append((case, str(path), message))
    procs = {}
    try:
        for name, module in MODULES.items():
            argv = [[path, ["--out", str(tmp_path / f"out-{name}")] if name == "ue_agent" else []]
                    for _, path, _ in cases]
            procs[name] = subprocess.Popen([sys.executable, "-c", _CHILD, module, json.dumps(argv)],
                                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                           stdin=subprocess.DEVNULL)
        failures = []
        for name, proc in procs.items():
            stdout, stderr = proc.communicate(timeout=60)
            assert proc.returncode == 0, stderr[-500:]
            for (case, path, message), (code, err) in zip(cases, json.loads(stdout)):
                lines = err.strip().splitlines()
                ok = (code == 2 and len(lines) == 1 and path in lines[0] and message in lines[0]
                      and "Traceback" not in err and SECRET[:16] not in err)
                if not ok:
                    failures.append((case, name, code, err[-300:]))
        assert not failures, failures
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
