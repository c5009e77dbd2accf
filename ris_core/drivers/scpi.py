"""SCPI power sensor: a power meter or a spectrum analyser's marker, over a raw TCP socket (port
5025, the usual "SCPI-RAW" port; the shared ``TcpStream`` link) or through PyVISA (``resource=...``, blocking
calls in a worker thread).

Commands used (IEEE 488.2 / SCPI-1999): ``*IDN?`` on connect (``identify``), the ``setup``
commands, then ``*OPC?`` (waits until they are done; answer ``1``) and ``SYST:ERR?`` (answer
``0,"No error"``; anything else is reported) when there are setup commands, and the configurable
``query`` (default ``MEAS:POW?``; ``FETC?``, ``READ?``, ``CALC:MARK:Y?`` ... for other
instruments) once per reading. Messages end in ``\\n``.

Answers are parsed strictly: one decimal number (NR1/NR2/NR3) per answer, optional surrounding
whitespace; anything else is a ``DeviceError`` naming the instrument and quoting the text. SCPI's
NaN (9.91E37) and infinities (+-9.9E37) mean "no valid measurement" and are errors too.
"""

from __future__ import annotations

import asyncio
import re
from collections.abc import Sequence

from ris_core.config import Bool, Host, List, Num, Opt, Str
from ris_core.drivers import (
    RECONNECT_ARGUMENTS,
    Arguments,
    DeviceTimeout,
    DriverArgumentError,
    LinkLost,
    ReconnectingDriver,
    TcpStream,
)
from ris_core.errors import DeviceError
from ris_core.extras import require_extra

__all__ = ["ScpiPowerSensor", "parse_number", "DEFAULT_PORT"]

DEFAULT_PORT = 5025
_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
_SCPI_NAN = 9.9e37  # 9.91E37 is NaN, +-9.9E37 infinity


def parse_number(text: str) -> float:
    """The one number in an answer; ``ValueError`` with the reason otherwise."""
    t = text.strip()
    if not _NUMBER.fullmatch(t):
        raise ValueError("not a number")
    value = float(t)
    if abs(value) >= _SCPI_NAN:
        raise ValueError("the instrument reports no valid measurement (SCPI NaN/infinity)")
    return value


class _TcpChannel:
    """SCPI messages over a byte link (a ``TcpStream``, or a ``MemoryLink`` in tests)."""

    def __init__(self, owner: "ScpiPowerSensor") -> None:
        self.owner = owner

    async def open(self) -> None:
        await self.owner.link.open()

    async def write(self, line: str) -> None:
        await self.owner.link.write(line.encode("ascii") + b"\n")

    async def query(self, line: str) -> str:
        await self.write(line)
        raw = await self.owner.link.readline(self.owner.timeout_s, what=repr(line))
        try:
            return raw.decode("ascii")
        except UnicodeDecodeError:
            raise self.owner._error(f"answer to {line!r} is not text: {raw[:80]!r}") from None

    async def close(self) -> None:
        await self.owner.link.close()


class _VisaLink:
    def __init__(self, owner: "ScpiPowerSensor") -> None:
        self.owner = owner
        self.rm = None
        self.inst = None

    def _map(self, exc: Exception, what: str) -> DeviceError:
        o = self.owner
        try:
            import pyvisa

            if isinstance(exc, pyvisa.errors.VisaIOError) and exc.error_code == pyvisa.constants.StatusCode.error_timeout:
                return o._error(f"no answer to {what} within {o.timeout_s:g} s", DeviceTimeout)
        except ImportError:
            pass
        return o._error(f"{what}: {type(exc).__name__}: {exc}", LinkLost)

    def _open_blocking(self) -> None:
        o = self.owner
        try:
            import pyvisa

            self.rm = pyvisa.ResourceManager(o.visa_library) if o.visa_library else pyvisa.ResourceManager()
            self.inst = self.rm.open_resource(o.resource)
            self.inst.timeout = int(o.timeout_s * 1000)
            self.inst.read_termination = "\n"
            self.inst.write_termination = "\n"
        except Exception as exc:  # no VISA library, unknown resource, instrument off ...
            raise self._map(exc, "opening the resource") from None

    async def open(self) -> None:
        await asyncio.to_thread(self._open_blocking)

    def _write_blocking(self, line: str) -> None:
        try:
            self.inst.write(line)
        except Exception as exc:
            raise self._map(exc, repr(line)) from None

    def _query_blocking(self, line: str) -> str:
        try:
            return str(self.inst.query(line)).rstrip("\r\n")
        except UnicodeDecodeError as exc:
            raise self.owner._error(f"answer to {line!r} is not text: {exc}") from None
        except Exception as exc:
            raise self._map(exc, repr(line)) from None

    async def write(self, line: str) -> None:
        await asyncio.to_thread(self._write_blocking, line)

    async def query(self, line: str) -> str:
        return await asyncio.to_thread(self._query_blocking, line)

    def _close_blocking(self) -> None:
        for obj in (self.inst, self.rm):
            try:
                if obj is not None:
                    obj.close()
            except Exception:
                pass
        self.inst = self.rm = None

    async def close(self) -> None:
        await asyncio.to_thread(self._close_blocking)


def _one_link(host: str | None, resource: str | None) -> None:
    if (host is None) == (resource is None):
        raise DriverArgumentError("host", "give exactly one of host (raw socket) and resource (VISA)")


class ScpiPowerSensor(ReconnectingDriver):
    """Power readings from a SCPI instrument.

    Give either ``host`` (raw socket, ``port`` 5025) or ``resource`` (a VISA resource string such
    as ``TCPIP0::192.168.0.20::inst0::INSTR`` or ``USB0::...``; ``visa_library`` picks the
    backend, e.g. ``@py``). ``query``: the measurement query; ``setup``: commands sent on
    every (re)connection; ``identify``: ask ``*IDN?`` on connect (kept in ``idn``);
    ``check_errors``: after ``setup``, fail on anything in the error queue; ``timeout_s``;
    ``reconnect_attempts``/``reconnect_delay_s``.
    """

    name = "scpi"
    ARGUMENTS = Arguments({
        "host": Opt(Host(), doc="the instrument, raw SCPI socket"),
        "port": Num(integer=True, ge=1, le=65535, doc="its TCP port"),
        "resource": Opt(Str(), doc="a VISA resource string (instead of host)"),
        "query": Str(match=(re.compile(r"[^\r\n]*\?"), "one SCPI query ending in '?'"),
                     doc="the measurement query"),
        "setup": List(None, Str(match=(re.compile(r"[^\r\n]+"), "one command, without newlines")),
                      doc="commands sent on every (re)connection"),
        "timeout_s": Num(gt=0, doc="longest wait for an answer"),
        "identify": Bool(doc="ask *IDN? on connect"),
        "check_errors": Bool(doc="after setup, fail on anything in the error queue"),
        "visa_library": Str(empty=True, doc="the PyVISA backend, e.g. @py ('' = PyVISA's default)"),
        **RECONNECT_ARGUMENTS,
    }, across=lambda a, given: _one_link(a["host"], a["resource"]))

    @staticmethod
    def check_install(spec) -> None:
        """A VISA resource needs pyvisa (the [visa] extra): said in one line at config --check and
        at start, not as an ImportError when the sensor first connects."""
        if spec.get("resource") is not None:
            require_extra(extra="visa", feature="a VISA resource (scpi)")

    def __init__(
        self,
        host: str | None = None,
        port: int = DEFAULT_PORT,
        resource: str | None = None,
        query: str = "MEAS:POW?",
        setup: Sequence[str] = (),
        timeout_s: float = 2.0,
        identify: bool = True,
        check_errors: bool = True,
        visa_library: str = "",
        reconnect_attempts: int = 3,
        reconnect_delay_s: float = 0.2,
    ) -> None:
        a = self.ARGUMENTS.check(locals())  # the parameters, by the one declaration config --check uses
        super().__init__(reconnect_attempts=a["reconnect_attempts"], reconnect_delay_s=a["reconnect_delay_s"])
        self.host, self.port, self.resource = a["host"], a["port"], a["resource"]
        self.query, self.setup, self.timeout_s = a["query"], a["setup"], a["timeout_s"]
        self.identify, self.check_errors, self.visa_library = a["identify"], a["check_errors"], a["visa_library"]
        self.where = (f"{self.name} at {self.host}:{self.port}" if self.host is not None
                      else f"{self.name} at {self.resource}")
        # the byte link of a raw socket (public: a test may put a MemoryLink there before the first call)
        self.link = TcpStream(self.host, self.port, self.where, self.timeout_s) if self.host is not None else None
        self._channel: _TcpChannel | _VisaLink = _TcpChannel(self) if self.host is not None else _VisaLink(self)
        self.idn: str | None = None

    async def _connect(self) -> None:
        await self._channel.open()
        if self.identify:
            idn = (await self._channel.query("*IDN?")).strip()
            if not idn or not idn.isprintable():
                raise self._error(f"unexpected answer to '*IDN?': {idn[:80]!r}")
            self.idn = idn
        if self.setup:
            for command in self.setup:
                await self._channel.write(command)
            opc = (await self._channel.query("*OPC?")).strip()
            if opc not in ("1", "+1"):
                raise self._error(f"unexpected answer to '*OPC?' after setup: {opc[:80]!r}")
            if self.check_errors:
                err = (await self._channel.query("SYST:ERR?")).strip()
                code = err.split(",", 1)[0].strip()
                if not re.fullmatch(r"[+-]?\d+", code):
                    raise self._error(f"unexpected answer to 'SYST:ERR?': {err[:80]!r}")
                if int(code) != 0:
                    raise self._error(f"setup commands left an error: {err[:120]}")

    async def _disconnect(self) -> None:
        await self._channel.close()

    async def read_dbm(self, n: int) -> list[float]:
        """``n`` readings, one ``query`` each, in dBm."""
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= 100_000:
            raise self._error(f"read_dbm needs 1 <= n <= 100000, got {n!r}")

        async def op() -> list[float]:
            out = []
            for _ in range(n):
                text = await self._channel.query(self.query)
                try:
                    out.append(parse_number(text))
                except ValueError as exc:
                    raise self._error(f"answer to {self.query!r} is not a power reading ({exc}): {text[:80]!r}") from None
            return out

        return await self._call(op)

    async def ask(self, command: str) -> str:
        """Send any query and return the answer (for set-up scripts and diagnostics)."""
        return await self._call(lambda: self._channel.query(command))
