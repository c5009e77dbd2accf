"""Reading a file a user named (a config, grid, layout, trajectory, key or run record), bounded.

Whatever the path turns out to be, the reader gives the text or one ``ConfigError`` line naming
the file and what is wrong with it, never a traceback or a hang: a FIFO or a device is refused
before a byte is read (opened non-blocking, checked with ``fstat``), at most ``max_bytes`` are
read, the bytes must be UTF-8, and a YAML or JSON document may nest at most
:data:`MAX_NESTING` deep and expand (aliases followed) to at most :data:`MAX_YAML_NODES` nodes.
"""

from __future__ import annotations

import errno
import json
import os
import stat
from typing import Any

import yaml

from ris_core.errors import ConfigError

__all__ = ["read_user_bytes", "read_user_text", "load_user_yaml", "load_user_json", "parse_user_yaml",
           "open_regular", "MAX_CONFIG_BYTES", "MAX_DATA_BYTES", "MAX_NESTING", "MAX_YAML_NODES", "file_kind"]

MIB = 2**20
# A config or grid is a page or two of YAML; 4 MiB is ample and reads in milliseconds.
MAX_CONFIG_BYTES = 4 * MIB
# Layouts and trajectories are data: a 100 000-element layout or an hour of 1 kHz positions.
MAX_DATA_BYTES = 256 * MIB
# The schema nests 4 deep and a layout's group_sets 3; 64 leaves room for any hand-written file
# and stays far below Python's recursion limit (the YAML composer recurses once per level).
MAX_NESTING = 64
# Aliases let a 1 kB file stand for 10^9 nodes ("billion laughs"); every check that walks the
# document would then run for hours. A million nodes is beyond any config or layout.
MAX_YAML_NODES = 1_000_000


def file_kind(mode: int) -> str:
    """What a non-regular file is, in words ('a FIFO', 'a directory', ...)."""
    for test, name in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a regular file"


def _size(n: int) -> str:
    return f"{n / MIB:g} MiB" if n >= MIB else f"{n} bytes"


def open_regular(path: str | os.PathLike[str], what: str = "file") -> tuple[int, os.stat_result]:
    """(fd, fstat) of ``path`` opened read-only, or ``ConfigError``. Opened with O_NONBLOCK so a
    FIFO with no writer cannot hang the caller; anything but a regular file is then refused."""
    src = str(path)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise ConfigError(f"{src}: no such file") from None
    except OSError as exc:
        if exc.errno == errno.ENXIO:  # a socket, or a FIFO on a system that refuses O_NONBLOCK opens of it
            raise ConfigError(f"{src}: the {what} must be a regular file, this is not one") from None
        raise ConfigError(f"{src}: cannot read: {exc.strerror}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(f"{src}: the {what} must be a regular file, this is {file_kind(st.st_mode)}")
    except BaseException:
        os.close(fd)
        raise
    return fd, st


def read_user_bytes(path: str | os.PathLike[str], what: str = "file", max_bytes: int = MAX_CONFIG_BYTES) -> bytes:
    """At most ``max_bytes`` of a regular file; a larger one is refused, not truncated."""
    src = str(path)
    fd, st = open_regular(path, what)
    try:
        if st.st_size > max_bytes:
            raise ConfigError(f"{src}: {_size(st.st_size)}, more than a {what} may be ({_size(max_bytes)})")
        chunks, total = [], 0
        while total <= max_bytes:  # the size can change under us: read one byte more than allowed at most
            chunk = os.read(fd, min(max_bytes + 1 - total, MIB))
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
    except OSError as exc:
        raise ConfigError(f"{src}: cannot read: {exc.strerror}") from None
    finally:
        os.close(fd)
    if total > max_bytes:
        raise ConfigError(f"{src}: more than a {what} may be ({_size(max_bytes)})")
    return b"".join(chunks)


def read_user_text(path: str | os.PathLike[str], what: str = "file", max_bytes: int = MAX_CONFIG_BYTES) -> str:
    """The file as text (UTF-8, strict; a BOM is dropped); one line naming the first bad byte."""
    data = read_user_bytes(path, what, max_bytes)
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        # byte counted from 1, as cmp(1) does
        raise ConfigError(f"{path}: line {line}: byte {exc.start + 1} (0x{data[exc.start]:02x}) is not UTF-8; "
                          f"the {what} must be UTF-8 text") from None


class _BoundedLoader(yaml.SafeLoader):
    """SafeLoader whose composer counts nesting depth and nodes (aliases followed) as it builds."""

    def __init__(self, stream) -> None:
        super().__init__(stream)
        self._depth = 0
        self._nodes = 0
        self._expanded: dict[int, int] = {}  # id(anchored node) -> nodes it stands for

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            node = super().compose_node(parent, index)
            self._count(self._expanded.get(id(node), 1), event.start_mark)
            return node
        self._depth += 1
        if self._depth > MAX_NESTING:
            mark = self.peek_event().start_mark
            raise _Bounded(f"line {mark.line + 1}: nested more than {MAX_NESTING} deep")
        before = self._nodes
        try:
            node = super().compose_node(parent, index)
        finally:
            self._depth -= 1
        self._count(1, node.start_mark)
        self._expanded[id(node)] = self._nodes - before
        return node

    def fetch_flow_collection_start(self, TokenClass) -> None:
        # The scanner runs ahead of the composer, and in a flow collection every "[" or "{" is a
        # possible simple key it keeps and walks again for each token: "[[[[..." costs time
        # quadratic in how far it ran ahead (0.3 s of CPU for each file 100000 deep) before the
        # composer's bound above is reached. Bounded here too, at the same depth, as it reads.
        if self.flow_level >= MAX_NESTING:
            raise _Bounded(f"line {self.line + 1}: nested more than {MAX_NESTING} deep")
        super().fetch_flow_collection_start(TokenClass)

    def _count(self, n: int, mark) -> None:
        self._nodes += n
        if self._nodes > MAX_YAML_NODES:
            raise _Bounded(f"line {mark.line + 1}: more than {MAX_YAML_NODES} values (aliases expanded)")


class _Bounded(Exception):
    pass


def parse_user_yaml(text: str, src: str) -> Any:
    """YAML text as Python data (safe types only), bounded as the module says; errors name ``src``."""
    loader = _BoundedLoader(text)
    try:
        return loader.get_single_data()
    except _Bounded as exc:
        raise ConfigError(f"{src}: {exc}") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{src}: not valid YAML{at}: {getattr(exc, 'problem', None) or exc}") from None
    except RecursionError:  # the depth bound is far below the limit; this is a last resort
        raise ConfigError(f"{src}: nested too deep") from None
    finally:
        loader.dispose()


def load_user_yaml(path: str | os.PathLike[str], what: str = "config file", max_bytes: int = MAX_CONFIG_BYTES) -> Any:
    """A YAML file as Python data: :func:`read_user_text` then :func:`parse_user_yaml`."""
    return parse_user_yaml(read_user_text(path, what, max_bytes), str(path))


def load_user_json(path: str | os.PathLike[str], what: str = "file", max_bytes: int = MAX_CONFIG_BYTES) -> Any:
    """A JSON file as Python data; malformed or nested too deep is one ``ConfigError`` line."""
    text = read_user_text(path, what, max_bytes)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: line {exc.lineno}: not valid JSON: {exc.msg}") from None
    except RecursionError:  # json's C scanner checks the depth itself and raises this cleanly
        raise ConfigError(f"{path}: nested too deep") from None

