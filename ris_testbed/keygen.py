"""``ris-testbed keygen``: write a fresh shared HMAC key for ``network.key_file``.

The key (32 random bytes from the OS, as hex) goes to a file created with mode 0600; it is never
printed. By default it is ``~/.config/ris-testbed/testbed.key``, the file ``deploy/testbed.yaml``
names, so a fresh checkout runs authenticated after one command. Copy the same file to every host
of the testbed (mode 0600: a key others can read is refused, as ssh refuses a private key).
Authentication is on by default; ``network.require_auth: false`` turns it off explicitly.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from ris_core.net.auth import write_key_file
from ris_core.config import DEFAULT_KEY_FILE
from ris_core.errors import ConfigError

__all__ = ["register", "cmd_keygen", "DEFAULT_KEY_FILE"]


def cmd_keygen(args: argparse.Namespace) -> int:
    """Write the key file; a ``ConfigError`` (file exists, cannot create) becomes exit status 2."""
    path = Path(os.path.expanduser(args.out))
    if args.out == DEFAULT_KEY_FILE and not path.parent.exists():  # an explicit --out names an existing directory
        try:
            path.parent.mkdir(parents=True, mode=0o700)
        except OSError as exc:
            raise ConfigError(f"cannot create {path.parent}: {exc.strerror}") from None
    path = write_key_file(path, overwrite=args.force)
    print(path)
    hint = ("deploy/testbed.yaml names it" if args.out == DEFAULT_KEY_FILE
            else f"set network.key_file: {path} in the config")
    print(f"wrote a new key to {path} (mode 0600); {hint}; copy it to every host of the testbed",
          file=sys.stderr)
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("keygen", help="write a new shared key file for network.key_file")
    p.add_argument("--out", default=DEFAULT_KEY_FILE, metavar="FILE",
                   help=f"key file to create (default: {DEFAULT_KEY_FILE}); refuses to replace one")
    p.add_argument("--force", action="store_true", help="replace an existing key file")
    p.set_defaults(func=cmd_keygen)
