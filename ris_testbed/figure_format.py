"""The file format of the figures a command writes: ``--format png|pdf|svg``.

PNG for a quick look; PDF and SVG are vector, for a paper (maps stay sharp, text stays text).
Figure builders name their files ``<name>.png``; :func:`figure_path` swaps the suffix for the
format in effect, set for a block of drawing with :func:`figure_format` (a context variable, so
a command's choice never leaks into another drawing in the same process).
"""

from __future__ import annotations

import contextlib
import contextvars
from pathlib import Path

__all__ = ["FORMATS", "add_format_argument", "current_format", "figure_format", "figure_path", "save_figure"]

FORMATS = ("png", "pdf", "svg")
_FORMAT: contextvars.ContextVar[str] = contextvars.ContextVar("figure_format", default="png")


def current_format() -> str:
    return _FORMAT.get()


@contextlib.contextmanager
def figure_format(fmt: str | None):
    """Draw the figures of the block as ``fmt`` (None: PNG)."""
    fmt = (fmt or "png").lower()
    if fmt not in FORMATS:
        raise ValueError(f"figure format {fmt!r}: one of {', '.join(FORMATS)}")
    token = _FORMAT.set(fmt)
    try:
        yield fmt
    finally:
        _FORMAT.reset(token)


def figure_path(path: Path) -> Path:
    """``path`` with the suffix of the format in effect."""
    path = Path(path)
    return path.with_suffix(f".{current_format()}")


# Vector files keep their text as text: an SVG's labels can be edited, a PDF embeds TrueType
# (Type 42) fonts, which journals accept where matplotlib's default Type 3 is refused.
_VECTOR_RC = {"svg.fonttype": "none", "pdf.fonttype": 42}


def save_figure(fig, path: Path, **kwargs) -> Path:
    """Write ``fig`` to ``path`` in the format in effect; the path written."""
    import matplotlib

    path = figure_path(path)
    with matplotlib.rc_context(_VECTOR_RC):
        fig.savefig(path, **kwargs)
    return path


def add_format_argument(parser) -> None:
    parser.add_argument("--format", choices=FORMATS, default="png", dest="figure_format",
                        help="figure file format: png, or pdf / svg (vector, for a paper); default png")
