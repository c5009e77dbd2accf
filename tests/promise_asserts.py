"""How many checks (assert statements, ``pytest.raises``) test each promise of docs/reliability.md.

The table's Test column names files (`tests/test_x.py`: every check in it), tests
(`tests/test_x.py::test_y`, `::test_z` or `test_z` after a file; a name ending in `...` is a
prefix). A test's count includes the checks of the module's own functions it calls, so moving a
check into a helper keeps it counted. Run on two checkouts and diff, to show that a change to the
suite dropped nothing:

    python tests/promise_asserts.py [--root CHECKOUT]
"""

from __future__ import annotations

import argparse
import ast
import re
import sys
from pathlib import Path

TOKEN = re.compile(r"`([^`]+)`")


def promises(doc: str) -> list[tuple[str, str]]:
    """(promise, test cell) of each row of the first Promise | Test table."""
    out, inside = [], False
    for line in doc.splitlines():
        if line.startswith("| Promise | Test"):
            inside = True
            continue
        if inside:
            if not line.startswith("|"):
                break
            if line.startswith("|---"):
                continue
            cells = [c.strip() for c in line.strip().strip("|").split(" | ")]
            out.append((cells[0], cells[-1]))
    return out


def references(cell: str) -> list[tuple[str, str | None]]:
    """(file, test name or prefix ending in '...', or None for the whole file) named in a cell."""
    refs: list[tuple[str, str | None]] = []
    current, named = None, False
    for token in TOKEN.findall(cell):
        if token.startswith("tests/"):
            if current is not None and not named:
                refs.append((current, None))
            current, _, name = token.partition("::")
            named = bool(name)
            if name:
                refs.append((current, name))
        elif current is not None and (token.startswith("::") or token.startswith("test_")):
            refs.append((current, token.removeprefix("::")))
            named = True
    if current is not None and not named:
        refs.append((current, None))
    return refs


class Module:
    def __init__(self, path: Path) -> None:
        tree = ast.parse(path.read_text(), str(path))
        self.tree = tree
        self.functions = {n.name: n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))}

    def asserts(self, name: str) -> int:
        """Checks in ``name`` and in the module's functions it calls, each function once."""
        seen, todo, total = set(), [name], 0
        while todo:
            fn = self.functions.get(todo.pop())
            if fn is None or fn.name in seen:
                continue
            seen.add(fn.name)
            for node in ast.walk(fn):
                if _is_check(node):
                    total += 1
                if isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
                    todo.append(node.func.id)
        return total

    def matching(self, name: str) -> list[str]:
        if name.endswith("..."):
            prefix = name.removesuffix("...")
            return sorted(n for n in self.functions if n.startswith(prefix) and n.startswith("test_"))
        return [name] if name in self.functions else []


def _is_check(node: ast.AST) -> bool:
    """An assert statement or a ``pytest.raises(...)``: both fail the test when the promise breaks."""
    return isinstance(node, ast.Assert) or (
        isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "raises")


def count(root: Path) -> tuple[list[tuple[str, int, list[str]]], int]:
    modules: dict[str, Module] = {}
    rows = []
    for promise, cell in promises((root / "docs" / "reliability.md").read_text()):
        total, missing, seen = 0, [], set()
        for file, name in references(cell):
            path = root / file
            if not path.exists():
                missing.append(file)
                continue
            module = modules.setdefault(file, Module(path))
            if name is None:
                if (file, None) not in seen:
                    seen.add((file, None))
                    total += sum(_is_check(n) for n in ast.walk(module.tree))
                continue
            found = module.matching(name)
            if not found:
                missing.append(f"{file}::{name}")
            for fn in found:
                if (file, fn) not in seen and (file, None) not in seen:
                    seen.add((file, fn))
                    total += module.asserts(fn)
        rows.append((promise, total, missing))
    return rows, sum(r[1] for r in rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=Path(__file__).resolve().parent.parent)
    args = parser.parse_args(argv)
    rows, total = count(args.root)
    for i, (promise, n, missing) in enumerate(rows, 1):
        short = promise if len(promise) <= 70 else promise[:67] + "..."
        print(f"{i:3d} {n:5d}  {short}" + (f"  [not found: {', '.join(missing)}]" if missing else ""))
    print(f"total {total} checks over {len(rows)} promises")
    return 0


if __name__ == "__main__":
    sys.exit(main())
