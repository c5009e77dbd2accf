"""Shared-key authentication (HMAC-SHA256) and anti-replay for the testbed wire protocol.

Three concerns, all stdlib and sans-IO except the key file helpers:

* keys: :func:`load_key`, :func:`generate_key`, :func:`write_key_file`. A loaded key is a
  :class:`SecretKey`, a ``bytes`` whose ``repr``/``str`` never show the key material, so a key that
  ends up in a config dataclass or a log line does not leak.
* tags: :func:`compute_tag` / :func:`verify_tag` over header+payload (constant-time compare).
* replay: :class:`SeqWindow` is an RFC 6479-style sliding bitmap over one sender's ``seq``;
  :class:`ReplayWindow` keeps one per sender (role and instance) and enforces the boot_id rule (a datagram from an
  older boot of a role than the newest seen is rejected). Both are checked only after the tag has
  verified, otherwise a forged datagram could advance the window and lock out the real peer.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import os
import secrets
import stat
from collections.abc import Mapping
from pathlib import Path

from ris_core.errors import ConfigError, RemoteProtocolError
from ris_core.userfile import file_kind

__all__ = [
    "TAG_SIZE",
    "KEY_BYTES",
    "MIN_KEY_BYTES",
    "AuthenticationError",
    "SecretKey",
    "load_key",
    "generate_key",
    "write_key_file",
    "check_key_file",
    "check_key_file_mode",
    "compute_tag",
    "verify_tag",
    "SeqWindow",
    "ReplayVerdict",
    "ReplayWindow",
]

TAG_SIZE = 32  # HMAC-SHA256 output, carried untruncated
KEY_BYTES = 32  # what generate_key() produces
MIN_KEY_BYTES = 16  # shorter keys are refused: 128 bits is the floor for HMAC-SHA256
# HMAC hashes a key longer than SHA-256's 64-byte block down to 32 bytes, so nothing longer adds
# strength: a longer "key" is most likely the wrong file.
MAX_KEY_BYTES = 64
MAX_KEY_FILE_BYTES = 4096  # a key line and comments saying what it is for


class AuthenticationError(RemoteProtocolError):
    """The HMAC tag is wrong, or a tag is missing where one is required, or cannot be checked."""


class SecretKey(bytes):
    """Key material that does not print itself.

    Behaves as ``bytes`` everywhere (``hmac`` accepts it) but ``repr()``, ``str()`` and f-strings
    give ``SecretKey(<redacted>)``.
    """

    __slots__ = ()

    def __repr__(self) -> str:
        return "SecretKey(<redacted>)"

    __str__ = __repr__

    def __format__(self, spec: str) -> str:
        return repr(self)


def _parse_hex_key(text: str, source: str) -> SecretKey:
    # Blank lines and '#' comments are allowed so a key file can say what it is for.
    lines = [ln.strip() for ln in text.splitlines()]
    body = "".join(ln for ln in lines if ln and not ln.startswith("#"))
    if not body:
        raise ConfigError(f"{source}: no key (expected {2 * KEY_BYTES} hex digits)")
    try:
        key = bytes.fromhex(body)
    except ValueError:
        # Never echo the text: it is (almost) a key.
        raise ConfigError(f"{source}: key is not valid hex") from None
    if len(key) < MIN_KEY_BYTES:
        raise ConfigError(
            f"{source}: key too short ({len(key)} bytes, need at least {MIN_KEY_BYTES})"
        )
    if len(key) > MAX_KEY_BYTES:
        raise ConfigError(f"{source}: key too long ({len(key)} bytes, at most {MAX_KEY_BYTES}); is this a key?")
    if not any(key):
        # A zeroed file (a placeholder, a failed copy) is a key everyone knows.
        raise ConfigError(f"{source}: key is all zeros; run `ris-testbed keygen` for a real one")
    return SecretKey(key)


def load_key(
    path: str | os.PathLike[str] | None = None,
    env: str | None = None,
    *,
    environ: Mapping[str, str] | None = None,
) -> SecretKey:
    """Load a shared key written as hex.

    ``path`` names a key file (hex, optional ``#`` comment lines); when it is given it is used.
    Otherwise ``env`` names an environment variable holding the hex key (``environ`` defaults to
    ``os.environ``; tests pass a dict). Raises :class:`ConfigError` naming the file or variable,
    never quoting its content, when the key is missing, unreadable or malformed, or the file is
    not private to its owner (:func:`check_key_file`).
    """
    if path is not None:
        p = Path(path)
        try:
            # Non-blocking: a FIFO named as the key file must not hang the daemon before fstat refuses it.
            fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
        except OSError as exc:
            raise ConfigError(f"cannot read key file {p}: {exc.strerror or exc}") from None
        try:
            check_key_file(p, os.fstat(fd))
            data = os.read(fd, MAX_KEY_FILE_BYTES + 1)
        except OSError as exc:
            raise ConfigError(f"cannot read key file {p}: {exc.strerror or exc}") from None
        finally:
            os.close(fd)
        if len(data) > MAX_KEY_FILE_BYTES:
            raise ConfigError(f"key file {p}: more than a key file has ({MAX_KEY_FILE_BYTES} bytes); is this a key?")
        try:
            text = data.decode("ascii")
        except UnicodeDecodeError:
            raise ConfigError(f"key file {p}: not ASCII hex") from None
        return _parse_hex_key(text, f"key file {p}")
    if env is not None:
        environ = os.environ if environ is None else environ
        value = environ.get(env)
        if value is None:
            raise ConfigError(f"environment variable {env} is not set (expected a hex key)")
        return _parse_hex_key(value, f"environment variable {env}")
    raise ConfigError("no key source: give a key file path or an environment variable name")


def check_key_file(path: str | os.PathLike[str], st: os.stat_result) -> None:
    """Refuse a key file whose content others could read or choose, as sshd's StrictModes
    refuses such a private key: whoever reads the key can forge every datagram of the testbed,
    and whoever can replace it can make the daemons trust a key of their own.

    ``st`` is the ``fstat`` of the opened file. The rules: a regular file (not a FIFO or a device,
    which have no end), at most :data:`MAX_KEY_FILE_BYTES`, owned by the user running the daemon,
    no permission for group or others, in a directory others cannot write (sticky or not: the
    key's directory is the user's), below directories others cannot write unless sticky (as
    /tmp, where others cannot rename what is not theirs)."""
    p = Path(path)
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(f"key file {p}: must be a regular file, this is {file_kind(st.st_mode)}")
    if st.st_size > MAX_KEY_FILE_BYTES:
        raise ConfigError(f"key file {p}: {st.st_size} bytes, more than a key file has ({MAX_KEY_FILE_BYTES}); "
                          "is this a key?")
    if os.name != "posix":
        return
    if st.st_uid != os.geteuid():
        raise ConfigError(f"key file {p}: owned by uid {st.st_uid}, not by this user (uid {os.geteuid()}); "
                          "copy it and chmod 600 the copy")
    if stat.S_IMODE(st.st_mode) & 0o077:
        raise ConfigError(f"key file {p}: permissions {stat.S_IMODE(st.st_mode):04o} are too open (group or others "
                          f"can read it); run chmod 600 {p}")
    parent = Path(os.path.realpath(p)).parent
    for depth, directory in enumerate((parent, *parent.parents)):
        try:
            mode = directory.stat().st_mode
        except OSError:
            continue
        if mode & stat.S_IWOTH and (depth == 0 or not mode & stat.S_ISVTX):
            raise ConfigError(f"key file {p}: {directory} is writable by everyone, so anyone can replace the "
                              "key; keep it in a private directory (e.g. ~/.config/ris-testbed, what keygen makes)")


def check_key_file_mode(path: str | os.PathLike[str]) -> None:
    """:func:`check_key_file` on ``path`` without opening it (a missing file passes: reading it
    reports that)."""
    try:
        st = os.stat(path)
    except OSError:
        return
    check_key_file(path, st)


def generate_key() -> str:
    """Return a fresh key: hex of 32 bytes from the OS CSPRNG."""
    return secrets.token_hex(KEY_BYTES)


def write_key_file(path: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
    """Write a new key (hex, one line) to ``path`` with mode 0600 and return the path.

    Refuses (``ConfigError``) to replace an existing file unless ``overwrite``: replacing a key by
    accident silently cuts every daemon that still has the old one off.
    """
    p = Path(path)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    try:
        fd = os.open(p, flags, 0o600)
    except FileExistsError:
        raise ConfigError(f"key file {p} exists; refusing to overwrite it") from None
    except OSError as exc:
        raise ConfigError(f"cannot create key file {p}: {exc.strerror or exc}") from None
    try:
        # The mode given to os.open only applies to a new file (and is masked by the umask).
        os.fchmod(fd, stat.S_IRUSR | stat.S_IWUSR)
        os.write(fd, (generate_key() + "\n").encode("ascii"))
    finally:
        os.close(fd)
    return p


_KEYED: dict[bytes, "hmac.HMAC"] = {}  # key -> an HMAC already keyed with it (never printed: a SecretKey stays one)
_MAX_KEYED = 16  # keys one process uses: its own, and a test's few


def compute_tag(key: bytes, data: bytes) -> bytes:
    """HMAC-SHA256 of ``data`` under ``key`` (32 bytes).

    The key's padded blocks are hashed once per key, not once per datagram: every tag starts from
    a copy of an HMAC keyed then (the same tag; measured: 9 % of the authenticated loop's CPU per trial)."""
    try:
        mac = _KEYED.get(key)
    except TypeError:  # an unhashable key (a bytearray): keyed afresh
        return hmac.digest(key, data, hashlib.sha256)
    if mac is None:
        if len(_KEYED) >= _MAX_KEYED:
            _KEYED.clear()
        mac = _KEYED[key] = hmac.new(key, digestmod=hashlib.sha256)
    mac = mac.copy()
    mac.update(data)
    return mac.digest()


def verify_tag(key: bytes, data: bytes, tag: bytes) -> bool:
    """True when ``tag`` is the HMAC of ``data``; constant-time comparison."""
    return hmac.compare_digest(compute_tag(key, data), tag)


# ---------------------------------------------------------------------------------------------
# Anti-replay


_BLOCK_BITS = 64
_BLOCK_SHIFT = 6
_BLOCK_MASK = (1 << _BLOCK_BITS) - 1


class SeqWindow:
    """RFC 6479 sliding-window replay check for one sender's sequence numbers.

    The bitmap is a ring of 64-bit blocks; advancing the window clears only the blocks it passes
    over (never shifts the whole bitmap). One block more than the window is allocated so the
    window is exactly ``window_size`` wide: ``seq`` is accepted if it is newer than every seq seen,
    or if it lies in ``(top - window_size, top]`` and has not been seen. ``seq`` does not wrap
    (senders take a new boot_id before exhausting it), so plain integer comparison is right.
    """

    __slots__ = ("window_size", "_n_blocks", "_bitmap", "_top")

    def __init__(self, window_size: int = 2048) -> None:
        if window_size <= 0 or window_size % _BLOCK_BITS:
            raise ValueError(f"window_size must be a positive multiple of {_BLOCK_BITS}")
        self.window_size = window_size
        self._n_blocks = window_size // _BLOCK_BITS + 1
        self._bitmap = [0] * self._n_blocks
        self._top: int | None = None

    @property
    def top(self) -> int | None:
        """Highest seq accepted so far (None before the first)."""
        return self._top

    def _position(self, seq: int) -> tuple[int, int]:
        return (seq >> _BLOCK_SHIFT) % self._n_blocks, seq & (_BLOCK_BITS - 1)

    def check(self, seq: int) -> bool:
        """Would ``seq`` be accepted? Does not change state."""
        return self._classify(seq) is None

    def _classify(self, seq: int) -> ReplayVerdict | None:
        if self._top is None or seq > self._top:
            return None
        if seq <= self._top - self.window_size:
            return ReplayVerdict.TOO_OLD
        block, bit = self._position(seq)
        if (self._bitmap[block] >> bit) & 1:
            return ReplayVerdict.DUPLICATE
        return None

    def update(self, seq: int) -> None:
        """Record ``seq`` as seen (call only after :meth:`check` said yes)."""
        if self._top is None:
            self._top = seq
        elif seq > self._top:
            cur = self._top >> _BLOCK_SHIFT
            new = seq >> _BLOCK_SHIFT
            # Clear the blocks the window slides into; beyond a full turn everything is stale.
            for i in range(1, min(new - cur, self._n_blocks) + 1):
                self._bitmap[(cur + i) % self._n_blocks] = 0
            self._top = seq
        block, bit = self._position(seq)
        self._bitmap[block] = (self._bitmap[block] | (1 << bit)) & _BLOCK_MASK

    def accept(self, seq: int) -> ReplayVerdict:
        """Check and, if accepted, record ``seq``."""
        verdict = self._classify(seq)
        if verdict is not None:
            return verdict
        self.update(seq)
        return ReplayVerdict.OK


class ReplayVerdict(enum.Enum):
    """Outcome of :meth:`ReplayWindow.accept`."""

    NEW_PEER = "new_peer"  # first datagram ever seen from this role: accepted
    RESTARTED = "restarted"  # larger boot_id than before: accepted, window reset
    OK = "ok"  # same boot, fresh seq: accepted
    DUPLICATE = "duplicate"  # seq already seen: rejected
    TOO_OLD = "too_old"  # seq fell out of the window: rejected
    OLD_BOOT = "old_boot"  # boot_id older than the newest seen for the role: rejected

    @property
    def accepted(self) -> bool:
        return self in (ReplayVerdict.NEW_PEER, ReplayVerdict.RESTARTED, ReplayVerdict.OK)


def _peer(role: object) -> object:
    return role if isinstance(role, tuple) else int(role)  # a Role and its int are one sender


class ReplayWindow:
    """Anti-replay state for every sender, keyed by sender: a role, or a (role, instance) pair
    (several UEs are one role, told apart by the header's instance).

    Each sender has one live boot: the newest boot_id seen. A larger boot_id means the peer
    restarted, so its window starts afresh; a smaller one is a replay of a previous life (or a
    second process with the same role and instance, which this protocol does not support) and is
    rejected.
    """

    def __init__(self, window_size: int = 2048) -> None:
        self.window_size = window_size
        self._peers: dict[object, tuple[int, SeqWindow]] = {}

    def newest_boot_id(self, role: int) -> int | None:
        entry = self._peers.get(_peer(role))
        return None if entry is None else entry[0]

    def check(self, role: int, boot_id: int, seq: int) -> ReplayVerdict:
        """Verdict :meth:`accept` would give, without changing state."""
        entry = self._peers.get(_peer(role))
        if entry is None:
            return ReplayVerdict.NEW_PEER
        newest, window = entry
        if boot_id > newest:
            return ReplayVerdict.RESTARTED
        if boot_id < newest:
            return ReplayVerdict.OLD_BOOT
        return window._classify(seq) or ReplayVerdict.OK

    def accept(self, role: int, boot_id: int, seq: int) -> ReplayVerdict:
        """Check a datagram whose tag has verified; record it if accepted."""
        verdict = self.check(role, boot_id, seq)
        if verdict in (ReplayVerdict.NEW_PEER, ReplayVerdict.RESTARTED):
            window = SeqWindow(self.window_size)
            window.update(seq)
            self._peers[_peer(role)] = (boot_id, window)
        elif verdict is ReplayVerdict.OK:
            self._peers[_peer(role)][1].update(seq)
        return verdict
