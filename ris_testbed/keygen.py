"""``ris-testbed keygen``: write a fresh shared HMAC key for ``network.key_file``.

The key (32 random bytes from the OS, as hex) goes to a file created with mode 0600; it is never
printed. Copy the same file to every host of the testbed and name it in the config::

    network:
      key_file: /etc/ris-testbed/testbed.key
      require_auth: true
"""

from __future__ import annotations

import argparse
import sys

from ris_core.auth import write_key_file

__all__ = ["register", "cmd_keygen", "DEFAULT_KEY_FILE"]

DEFAULT_KEY_FILE = "testbed.key"


def cmd_keygen(args: argparse.Namespace) -> int:
    """Write the key file; a ``ConfigError`` (file exists, cannot create) becomes exit status 2."""
    path = write_key_file(args.out, overwrite=args.force)
    print(path)
    print(f"wrote a new key to {path} (mode 0600); set network.key_file to it on every daemon",
          file=sys.stderr)
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("keygen", help="write a new shared key file for network.key_file")
    p.add_argument("--out", default=DEFAULT_KEY_FILE, metavar="FILE",
                   help=f"key file to create (default: {DEFAULT_KEY_FILE}); refuses to replace one")
    p.add_argument("--force", action="store_true", help="replace an existing key file")
    p.set_defaults(func=cmd_keygen)
