"""A fake SCPI power meter on a raw TCP socket (5025-style): lines end in ``\\n``, several
commands may share a line separated by ``;``.

It answers ``*IDN?``, ``*OPC?`` (``1``), ``SYST:ERR?`` (the error queue, then ``0,"No error"``)
and the power queries in ``power_queries`` with ``power_dbm()`` in NR3 format. Commands without
``?`` are recorded in ``commands``; an unknown query queues ``-113,"Undefined header"`` and gets
no answer, as on a real instrument.
"""

from __future__ import annotations

from collections.abc import Callable

from ris_core.drivers.scpi import DEFAULT_PORT
from ris_testbed.fakes.base import Session, TcpFake

__all__ = ["FakeScpiInstrument", "DEFAULT_PORT", "POWER_QUERIES"]

POWER_QUERIES = frozenset({
    "MEAS:POW?", "MEASURE:POWER?", "MEAS?", "MEASURE?", "READ?", "FETC?", "FETCH?", "FETC:POW?",
    "CALC:MARK:Y?", "CALC:MARK1:Y?", "CALCULATE:MARKER:Y?",
})


class _Parser(Session):
    def __init__(self, device: "FakeScpiInstrument") -> None:
        self.device = device
        self.buffer = bytearray()

    def feed(self, data: bytes, now: float) -> bytes:
        self.buffer += data
        out = bytearray()
        while b"\n" in self.buffer:
            line, _, rest = bytes(self.buffer).partition(b"\n")
            self.buffer = bytearray(rest)
            answers = [self.device.execute(part.strip()) for part in line.decode("latin-1").strip("\r").split(";")]
            answers = [a for a in answers if a is not None]
            if answers:
                out += (";".join(answers) + "\n").encode("ascii")
        return bytes(out)


class FakeScpiInstrument(TcpFake):
    """``power_dbm`` is called once per power query (the lab wires it to the signal model)."""

    kind = "scpi"

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        power_dbm: Callable[[], float] | None = None,
        idn: str = "RIS-Testbed,FakePowerMeter,0,1.0",
        power_queries: frozenset[str] = POWER_QUERIES,
        reject_headers: frozenset[str] = frozenset(),
    ) -> None:
        super().__init__(host, port)
        self.power_dbm = power_dbm or (lambda: -60.0)
        self.idn = idn
        self.power_queries = frozenset(q.upper() for q in power_queries)
        self.reject_headers = frozenset(h.upper() for h in reject_headers)  # commands it does not know
        self.commands: list[str] = []
        self.queries: list[str] = []
        self.errors: list[str] = []

    def new_session(self) -> Session:
        return _Parser(self)

    def garbage(self, answer: bytes) -> bytes:
        return b"-6.5E+01 dBm?\n"  # text, but not a number: exercises the strict parser

    def execute(self, text: str) -> str | None:
        """The answer to one command, or ``None`` for commands and unknown queries."""
        if not text:
            return None
        head = text.upper()
        if not head.endswith("?"):
            self.commands.append(text)
            if head.split()[0] in self.reject_headers:
                self.errors.append('-113,"Undefined header"')
            elif head in ("*CLS", "*RST"):
                self.errors.clear()
            return None
        self.queries.append(text)
        if head == "*IDN?":
            return self.idn
        if head == "*OPC?":
            return "1"
        if head in ("SYST:ERR?", "SYSTEM:ERROR?", "SYST:ERR:NEXT?"):
            return self.errors.pop(0) if self.errors else '0,"No error"'
        if head in self.power_queries:
            return f"{float(self.power_dbm()):.8E}"
        self.errors.append('-113,"Undefined header"')
        return None
