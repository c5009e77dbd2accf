"""Exceptions shared by every daemon.

Each is a user-facing condition with a one-line message; the command-line shells turn them into
exit status 2 (config) or a logged, counted drop (protocol) instead of a traceback.
"""


class RisTestbedError(Exception):
    """Base of every error this project raises on purpose."""


class ConfigError(RisTestbedError):
    """A configuration file or option is wrong. The message names the file and the key."""


class ProtocolError(RisTestbedError):
    """A datagram is malformed, truncated, oversized, of an unknown type or fails authentication."""


class DeviceError(RisTestbedError):
    """A device did not answer, answered garbage or went away."""
