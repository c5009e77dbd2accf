"""structlog set-up shared by the daemons: console on a terminal, JSON lines otherwise."""

from __future__ import annotations

import logging
import sys


def _import_structlog():
    """structlog, imported without the optional packages it only probes for at import time.

    ``import structlog`` tries rich (which pulls pygments and attrs) for pretty tracebacks in its
    console renderer and greenlet for greenlet-local context: about 0.15 s of CPU in every process
    that logs, and the suite and a demo start hundreds of daemons and ``ris-testbed`` runs. The
    daemons render no traceback (bad input is one line) and use no greenlets, so while structlog
    is imported those two read as absent (structlog then uses its plain traceback formatter);
    afterwards they are importable again for whoever needs them (the progress bar's rich, the
    browser tests' Playwright). In a process that already loaded them, nothing changes.
    """
    if "structlog" in sys.modules:
        return sys.modules["structlog"]
    hidden = [name for name in ("rich", "greenlet") if name not in sys.modules]
    for name in hidden:
        sys.modules[name] = None  # the import system reads None as "not installed"
    try:
        import structlog
    finally:
        for name in hidden:
            if sys.modules.get(name, ...) is None:
                del sys.modules[name]
    return structlog


structlog = _import_structlog()


class _CurrentStderr:
    """Whatever ``sys.stderr`` is when a line is written, not when logging was configured: a
    caller that swaps stderr (a test capturing output, an embedding application) and closes its
    stream afterwards must not leave the loggers writing to a closed file."""

    def write(self, text: str) -> int:
        return sys.stderr.write(text)

    def flush(self) -> None:
        sys.stderr.flush()


def configure_logging(fmt: str | None = None, level: str = "info") -> None:
    """Configure structlog once per process.

    ``fmt`` is ``"console"``, ``"json"`` or ``None`` (console when stderr is a terminal, JSON
    otherwise, so that a daemon under systemd or a test harness writes machine-readable lines).
    """
    if fmt is None:
        fmt = "console" if sys.stderr.isatty() else "json"
    if fmt not in ("console", "json"):
        raise ValueError(f"unknown log format {fmt!r} (console or json)")
    renderer = (
        structlog.dev.ConsoleRenderer(colors=sys.stderr.isatty())
        if fmt == "console"
        else structlog.processors.JSONRenderer()
    )
    structlog.configure(
        processors=[
            structlog.contextvars.merge_contextvars,
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            renderer,
        ],
        wrapper_class=structlog.make_filtering_bound_logger(
            getattr(logging, level.upper(), logging.INFO)
        ),
        logger_factory=structlog.PrintLoggerFactory(file=_CurrentStderr()),
        cache_logger_on_first_use=False,
    )


def get_logger(name: str, **bound):
    """A lazy logger: it picks up ``configure_logging`` even when created at import time."""
    return structlog.get_logger(component=name, **bound)
