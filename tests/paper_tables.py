"""Tables I and II read straight from the paper's LaTeX source, so tests compare against the spec itself.

The paper is looked up in ../shared/paper (beside the checkout, as in CI); tests/data/paper.tex is a
verbatim copy for checkouts without it.
"""

from __future__ import annotations

import re
from pathlib import Path

_NAME = "adaptive-ris-single-bit-feedback.tex"


def paper_path() -> Path:
    here = Path(__file__).resolve()
    for parent in here.parents:
        candidate = parent / "shared" / "paper" / _NAME
        if candidate.exists():
            return candidate
    return here.parent / "data" / "paper.tex"


def paper_table(label: str) -> list[list[int]]:
    src = paper_path().read_text()
    sec = src[src.index("label{tab:" + label + "}") :]
    sec = sec[: sec.index("end{tabular}")]
    rows = re.findall(r"_\{(\d+)\}\$\s*&\s*([0-9, ]+?)\s*\\\\", sec)
    assert [int(n) for n, _ in rows] == list(range(1, len(rows) + 1))
    return [[int(x) for x in ids.split(",")] for _, ids in rows]
