"""Exceptions shared by every daemon.

Each is a user-facing condition with a one-line message; the command-line shells turn them into
exit status 2 (config) or a logged, counted drop (protocol) instead of a traceback.
"""


class RisTestbedError(Exception):
    """Base of every error this project raises on purpose."""


class ConfigError(RisTestbedError):
    """A configuration file or option is wrong. The message names the file and the key."""


class WrongExperiment(ConfigError):
    """A peer daemon refused the run: its config differs from this one in a section the run
    depends on (StartRun's digests). A usage error like any config error: one line, exit 2."""


class ProtocolError(RisTestbedError):
    """A datagram is malformed, truncated, oversized, of an unknown type or fails authentication.
    The common base of the two directions below (h11's split): ``except ProtocolError`` takes both."""


class LocalProtocolError(ProtocolError, ValueError, TypeError):
    """We were asked to build something the protocol cannot carry (a message field out of range, a
    datagram over the size limit): a bug or a bad argument on our side, raised by constructors and
    the encoder. Also a ValueError/TypeError, what such constructors raised before."""


class RemoteProtocolError(ProtocolError):
    """A peer sent bytes that are not a well-formed datagram, raised by the decoder only. An
    endpoint drops and counts these; it never fails on one."""


class DeviceError(RisTestbedError):
    """A device did not answer, answered garbage or went away."""
