"""Optional parts of the install (pyproject's extras) and the one line a command gives without them.

The base distribution is what the three daemons need (numpy, pyyaml, structlog, pyserial, rich),
so a Raspberry Pi that only runs a daemon does not carry a plotting stack or Dask. Every import of
an optional package goes through :func:`require_extra` where a command or a config first needs
it; without the package it raises :class:`MissingExtra`, which every shell reports as one line
naming the extra (exit status 2), never an ``ImportError`` traceback.
"""

from __future__ import annotations

import importlib

from ris_core.errors import ConfigError

__all__ = ["MissingExtra", "require_extra", "EXTRAS"]

#: The importable modules each extra brings (pyproject.toml's optional-dependencies).
EXTRAS: dict[str, tuple[str, ...]] = {
    "plots": ("matplotlib",),
    "visa": ("pyvisa",),
    "watch": ("aiohttp", "prometheus_client"),
    "campaign": ("dask.distributed", "bokeh", "pyarrow", "cryptography"),
}


class MissingExtra(ConfigError):
    """The install lacks an optional part that a command or a config asks for. A ``ConfigError``,
    so the shells report it as a user error: one line, exit status 2."""

    def __init__(self, feature: str, extra: str, reason: str) -> None:
        super().__init__(f"{feature} needs the [{extra}] extra: pip install 'ris-testbed[{extra}]' ({reason})")
        self.feature, self.extra = feature, extra


def require_extra(*modules: str, extra: str, feature: str) -> None:
    """Import ``modules`` (or each module of ``extra`` when none are named), or raise
    ``MissingExtra`` saying that ``feature`` needs ``extra``. The caller then imports them as
    usual (a cached lookup)."""
    for name in modules or EXTRAS[extra]:
        try:
            importlib.import_module(name)
        except ImportError as exc:  # absent, or present but broken (one of its own dependencies)
            missing = getattr(exc, "name", None)
            reason = (f"{missing} is not installed" if isinstance(exc, ModuleNotFoundError) and missing
                      else " ".join(f"cannot import {name}: {exc}".split()))
            raise MissingExtra(feature, extra, reason) from None
