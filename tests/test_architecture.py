"""The shape of the code base the project promises: no file over 700 lines, no import cycle, daemons
that never import each other, and the daemon modules small (their config, their drivers, serve())."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("ris_core", "channel_emulator", "ris_controller", "ue_agent", "ris_testbed")
DAEMONS = ("channel_emulator", "ris_controller", "ue_agent")


def _modules() -> dict[str, Path]:
    mods = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
            mods[name.removesuffix(".__init__")] = path
    return mods


MODULES = _modules()


def _imports(name: str, path: Path) -> set[str]:
    """The project modules ``name`` imports anywhere in its file (a lazy import counts: a cycle
    through a function body is still a cycle)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = package.split(".")[: len(package.split(".")) - node.level + 1] if node.level else []
            module = ".".join(base + ([node.module] if node.module else [])) if node.level else node.module
            targets = [module] + [f"{module}.{a.name}" for a in node.names]
        else:
            continue
        for target in targets:
            while target and target not in MODULES:
                target = target.rpartition(".")[0]
            if target and target != name:
                out.add(target)
    return out


def test_no_file_is_over_700_lines():
    files = [p for p in ROOT.rglob("*.py") if ".venv" not in p.parts and ".git" not in p.parts]
    assert len(files) > 100
    long = {str(p.relative_to(ROOT)): n for p in files if (n := len(p.read_text(encoding="utf-8").splitlines())) > 700}
    assert long == {}


def test_no_import_cycle():
    graph = {name: _imports(name, path) for name, path in MODULES.items()}
    # a package importing its own submodules is how a package re-exports: not a cycle
    edges = {m: {t for t in ts if not (MODULES[m].name == "__init__.py" and t.startswith(m + "."))}
             for m, ts in graph.items()}
    assert any(edges.values())
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in edges:
        if v not in index:
            visit(v)
    assert cycles == []


def test_the_daemons_share_only_ris_core():
    for name, path in MODULES.items():
        top = name.split(".")[0]
        if top in DAEMONS:
            others = {t.split(".")[0] for t in _imports(name, path)} - {top, "ris_core"}
            assert others == set(), name


def test_each_daemon_module_is_its_config_its_drivers_and_serve():
    for daemon in DAEMONS:
        lines = len((ROOT / daemon / "daemon.py").read_text(encoding="utf-8").splitlines())
        assert lines <= 300, daemon
    assert len((ROOT / "ris_core" / "net" / "wire" / "messages.py").read_text(encoding="utf-8").splitlines()) <= 650


def test_simulate_netsim_and_bench_drive_the_daemons_nodes():
    nodes = {"ris_controller.node", "ue_agent.node", "channel_emulator.node"}
    in_process = _imports("ris_testbed.in_process", MODULES["ris_testbed.in_process"])
    assert nodes <= in_process
    assert nodes <= _imports("ris_testbed.netsim", MODULES["ris_testbed.netsim"])
    for user in ("ris_testbed.simulate", "ris_testbed.bench"):
        assert "ris_testbed.in_process" in _imports(user, MODULES[user]) or \
            "ris_testbed.simulate" in _imports(user, MODULES[user]), user
