"""A fake GRBL 1.1 xy table on a pty.

Real-time characters are acted on wherever they appear: ``?`` answers a status report
``<Idle|MPos:x,y,z|FS:f,0>`` (state ``Idle``, ``Run``, ``Hold:0`` or ``Alarm``; ``f`` the speed of
that instant in mm/min; ``WPos`` instead of ``MPos`` with ``$10=0``), with ``|WCO:x,y,z`` (the work
offset, ``work_offset_mm``: the active G54's) in the first report after a reset and then every
10th report (every 30th while moving), as Grbl 1.1's report.c; with ``$13=1`` every reported
position (and ``$#``) is in inches, feeds in inch/min. Ctrl-X soft-resets (banner, planned motion and received bytes flushed),
``!`` holds (see below), ``~`` resumes. Lines end at ``\\n`` or ``\\r``; each is answered ``ok`` or
``error:N`` (an empty line gets ``ok``). Supported: ``G0``/``G1`` with ``X Y Z F`` words (``G1``
needs a feed rate, error 22 otherwise; X Y Z are work coordinates: machine = work + offset),
``G21``, ``G90``/``G91``, ``$X`` (unlock), ``$H`` (home to machine 0), ``$$`` (the settings $10,
$11, $13, $110-$112, $120-$122), ``$N=value`` for those, ``$#`` (``[G54:x,y,z]`` .. ``[G59:...]``,
``[G28:...]``, ``[G30:...]``, ``[G92:...]``, ``[TLO:z]``), other ``$`` commands (``ok``).
``reset_on_open`` (default True) models a board that resets when its port opens (an Arduino's
DTR): banner, and a WCO in the next report; False, one that keeps running. While in Alarm every G-code line gets ``error:9``.

Motion follows GRBL's planner model (``ris_core.drivers.grbl.plan_profile``): straight blocks with
trapezoidal speed profiles at ``accel_mm_s2`` per axis (``None``: speed changes instantly, the
behaviour before acceleration was modelled), feeds clamped to ``max_rate_mm_min`` per axis as GRBL
clamps them, corner speeds from junction deviation ($11), the last planned block ending at rest.
A block added while another runs re-plans from the speed and place of that instant, as GRBL's
planner re-plans its buffer. At most ``planner_blocks`` (15, GRBL's 16-slot ring on an ATmega328p)
moves are planned: the next motion line then waits, unanswered, until a block finishes, and bytes
behind it wait in a 128-byte receive buffer; what does not fit is dropped and counted in
``rx_overflows``, as the real serial interrupt drops it. Time is the event loop's clock unless
``clock`` (a callable returning seconds) is given. A move planned while ``stall`` is set never
progresses (state Run), as a table whose motor is blocked.

Simplified on purpose: the feed hold ``!`` stops the table where it is at once (GRBL brakes at the
acceleration along the path) and forgets what was planned (GRBL keeps it for ``~``); the
step-level details of GRBL (step rate quantisation, AMASS) are not modelled.
"""

from __future__ import annotations

import collections
import math
import os
import re
from collections.abc import Callable

import numpy as np

from ris_core.drivers.grbl import RX_BUFFER_BYTES, MotionBlock, axis_limited, plan_profile
from ris_testbed.fakes.base import GARBAGE_LINE, PtyFake, Session

__all__ = ["FakeGrbl", "BANNER"]

BANNER = b"\r\nGrbl 1.1h ['$' for help]\r\n"
_WORD = re.compile(r"([A-Z])([-+]?(?:\d+\.?\d*|\.\d+))")
_SET = re.compile(r"\$(\d+)=([-+]?(?:\d+\.?\d*|\.\d+))")
# what $120-$122 report when acceleration is not modelled (instant speed changes)
UNLIMITED_ACCEL_MM_S2 = 1.0e6


class _Controller(Session):
    def __init__(self, device: "FakeGrbl") -> None:
        self.device = device

    def feed(self, data: bytes, now: float) -> bytes:
        dev = self.device
        out = bytearray(dev.advance(now))
        for c in data:
            if c == ord("?"):
                out += dev.consume(now)  # lines complete before the '?' are planned first
                out += dev.status_report(now)
            elif c == 0x18:
                out += dev.soft_reset(now)
            elif c == ord("!"):
                dev.feed_hold(now)
            elif c == ord("~"):
                dev.cycle_start(now)
            else:
                dev.receive(c)
        out += dev.consume(now)
        return bytes(out)


class FakeGrbl(PtyFake):
    """Table state: ``position_mm(now)`` (now or later: the past is forgotten as blocks finish),
    ``alarm``, ``hold``, ``moves`` (every motion line planned), ``lines`` (every line executed),
    ``reports`` ((time, position mm) of every status report), ``rx_overflows``, ``rx_peak`` (most
    bytes waiting in the receive buffer), ``planner_peak`` (most moves planned at once)."""

    kind = "grbl"

    def __init__(
        self,
        link_path: str | os.PathLike | None = None,
        *,
        rapid_mm_s: float = 2000.0,
        alarm: bool = False,
        max_rate_mm_min: float | None = None,
        accel_mm_s2: float | None = None,
        junction_deviation_mm: float = 0.01,
        planner_blocks: int = 15,
        clock: Callable[[], float] | None = None,
        work_offset_mm: tuple[float, float, float] = (0.0, 0.0, 0.0),
        report_inches: bool = False,
        reset_on_open: bool = True,
    ) -> None:
        super().__init__(link_path)
        self.rapid_mm_s = rapid_mm_s
        self.alarm = alarm
        self.stall = False
        self.hold = False
        self.absolute = True
        self.feed_mm_min: float | None = None
        rate = rapid_mm_s * 60.0 if max_rate_mm_min is None else max_rate_mm_min
        self.max_rate_mm_min = np.full(3, float(rate))
        self.accel_mm_s2 = np.full(3, math.inf if accel_mm_s2 is None else float(accel_mm_s2))
        self.junction_deviation_mm = float(junction_deviation_mm)
        self.planner_blocks = int(planner_blocks)
        self._clock = clock
        self._timer = None
        self.moves: list[str] = []
        self.lines: list[str] = []
        self.rx_overflows = 0
        self.rx_peak = 0
        self.planner_peak = 0
        self.reports: collections.deque[tuple[float, np.ndarray]] = collections.deque(maxlen=100_000)
        self._rx = bytearray()
        self._blocked_bytes = 0  # the waiting line, out of the receive buffer, in GRBL's line buffer
        # planned moves, oldest first: (target mm, nominal speed mm/s, frozen); the planned
        # (non-frozen) prefix has its profile in _blocks, in this device's clock
        self._specs: list[tuple[np.ndarray, float, bool]] = []
        self._blocks: list[MotionBlock] = []
        self._rest = np.zeros(3)  # where the table is when nothing is planned (machine mm)
        self.work_offset_mm = np.array(work_offset_mm, dtype=float)  # G54, the active system
        self.report_inches = bool(report_inches)  # $13
        self.report_mpos = True  # $10 bit 0 (Grbl's default $10=1)
        self.reset_on_open = bool(reset_on_open)
        self.wco_counter = 0  # reports until the next WCO (0: this one), as sys.report_wco_counter

    # --- clock and link ----------------------------------------------------------------------------

    def now(self) -> float:
        if self._clock is not None:
            return float(self._clock())
        return self._loop.time() if self._loop is not None else 0.0

    def new_session(self) -> Session:
        return _Controller(self)

    def on_link_up(self) -> None:
        self._rx.clear()
        self._blocked_bytes = 0
        if self.reset_on_open:
            self.wco_counter = 0
            self.send(BANNER + (b"[MSG:'$H'|'$X' to unlock]\r\n" if self.alarm else b""))

    def _process(self, session: Session, data: bytes, now: float) -> tuple[bytes, bool]:
        out = super()._process(session, data, self.now() if self._clock is not None else now)
        self._arm_timer()
        return out

    def _arm_timer(self) -> None:
        """With a line waiting for a planner slot, answer it when the oldest block finishes (the
        driver may be waiting for that ``ok`` without sending anything)."""
        if self._loop is None or not self._blocked_bytes or self._timer is not None:
            return
        ends = [b.t_end_s for b in self._blocks]
        if not ends:
            return
        delay = max(0.0, ends[0] - self.now()) + 1e-4
        if self._clock is not None:
            delay = min(delay, 0.01)  # an injected clock may jump: look again soon
        self._timer = self._loop.call_later(delay, self._on_timer)

    def _on_timer(self) -> None:
        self._timer = None
        out = self.advance(self.now())
        if out and self.mode == "normal":
            self.send(out)
        elif out and self.mode == "garbage":
            self.send(GARBAGE_LINE)
        self._arm_timer()

    async def stop(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        await super().stop()

    # --- motion ----------------------------------------------------------------------------------

    def planned_mm(self) -> np.ndarray:
        """Where the table ends up once every planned move is done (relative moves start here)."""
        return (self._specs[-1][0] if self._specs else self._rest).copy()

    def _retire(self, now: float) -> None:
        """Forget blocks finished by ``now``, so that a long scan stays cheap."""
        while self._blocks and self._blocks[0].t_end_s <= now:
            self._rest = self._blocks[0].end_mm.copy()
            self._blocks.pop(0)
            self._specs.pop(0)

    def _evaluate(self, now: float) -> tuple[np.ndarray, float]:
        """(position, speed) at ``now``."""
        for block in self._blocks:
            if now < block.t_end_s:
                return block.at(now)
        pos = self._blocks[-1].end_mm if self._blocks else self._rest
        if len(self._specs) > len(self._blocks):  # a frozen move: commanded, not moving
            return pos.copy(), self._specs[len(self._blocks)][1]
        return pos.copy(), 0.0

    def position_mm(self, now: float) -> np.ndarray:
        return self._evaluate(now)[0]

    def speed_mm_s(self, now: float) -> float:
        return float(self._evaluate(now)[1])

    def moving(self, now: float) -> bool:
        if len(self._specs) > len(self._blocks):
            return True
        return bool(self._blocks) and now < self._blocks[-1].t_end_s

    def _replan(self, now: float) -> None:
        self._retire(now)
        if self._blocks and self._blocks[0].t_start_s <= now:  # re-plan from this instant
            start, entry = self._blocks[0].at(now)
            if float(np.linalg.norm(self._specs[0][0] - start)) < 1e-9:
                self._rest = self._specs[0][0].copy()
                self._blocks.pop(0)
                self._specs.pop(0)
                start, entry = self._rest.copy(), 0.0
            t0 = now
        elif self._blocks:
            start, entry, t0 = self._blocks[0].start_mm, self._blocks[0].entry_mm_s, self._blocks[0].t_start_s
        else:
            start, entry, t0 = self._rest.copy(), 0.0, now
        movable = []
        for spec in self._specs:
            if spec[2]:
                break
            movable.append(spec)
        if not movable:
            self._blocks = []
            return
        self._blocks = plan_profile(start, np.array([s[0] for s in movable]), [s[1] for s in movable],
                                    accel_mm_s2=self.accel_mm_s2, junction_deviation_mm=self.junction_deviation_mm,
                                    entry_mm_s=entry, t0_s=t0)

    def _plan(self, goal: np.ndarray, speed_mm_s: float, now: float) -> None:
        start = self.planned_mm()
        length = float(np.linalg.norm(goal - start))
        if length < 1e-9:
            return  # GRBL drops a zero-length move (and still answers ok)
        cap = axis_limited(self.max_rate_mm_min / 60.0, (goal - start) / length)
        frozen = self.stall or self.hold or (bool(self._specs) and self._specs[-1][2])
        self._specs.append((goal.copy(), min(speed_mm_s, cap), frozen))
        self._replan(now)
        self.planner_peak = max(self.planner_peak, len(self._specs))

    def _halt(self, now: float) -> None:
        self._rest = self.position_mm(now)
        self._specs.clear()
        self._blocks.clear()

    def planner_full(self, now: float) -> bool:
        self._retire(now)
        return len(self._specs) >= self.planner_blocks

    def advance(self, now: float) -> bytes:
        """Answers that time has released: lines that were waiting for a planner slot."""
        if not self._blocked_bytes:
            return b""
        return self.consume(now)

    # --- bytes in --------------------------------------------------------------------------------

    def receive(self, c: int) -> None:
        """One byte into the receive buffer (dropped if it is full)."""
        if len(self._rx) - self._blocked_bytes >= RX_BUFFER_BYTES - 1:
            self.rx_overflows += 1
            return
        self._rx.append(c)
        self.rx_peak = max(self.rx_peak, len(self._rx) - self._blocked_bytes)

    def consume(self, now: float) -> bytes:
        """Execute the complete lines received, in order, until one waits for a planner slot."""
        out = bytearray()
        while True:
            ends = [i for i in (self._rx.find(b"\n"), self._rx.find(b"\r")) if i >= 0]
            if not ends:
                self._blocked_bytes = 0
                return bytes(out)
            end = min(ends)
            text = self._rx[:end].decode("latin-1")
            answer = self.execute(text, now)
            if answer is None:  # the planner is full: GRBL holds this line until a block ends
                self._blocked_bytes = end + 1
                return bytes(out)
            del self._rx[: end + 1]
            self._blocked_bytes = 0
            out += answer

    # --- real-time commands ----------------------------------------------------------------------

    def status_report(self, now: float) -> bytes:
        if self.alarm:
            state = "Alarm"
        elif self.hold:
            state = "Hold:0"
        else:
            state = "Run" if self.moving(now) else "Idle"
        machine, speed = self._evaluate(now)
        self.reports.append((now, machine.copy()))
        feed = 0 if state != "Run" else speed * 60 / (25.4 if self.report_inches else 1.0)
        where = machine if self.report_mpos else machine - self.work_offset_mm
        text = f"<{state}|{'MPos' if self.report_mpos else 'WPos'}:{self._coords(where)}|FS:{feed:.0f},0"
        if self.wco_counter > 0:
            self.wco_counter -= 1
        else:
            self.wco_counter = (30 if state in ("Run", "Hold:0") else 10) - 1
            text += f"|WCO:{self._coords(self.work_offset_mm)}"
        return (text + ">\r\n").encode("ascii")

    def _coords(self, mm) -> str:
        """Coordinates as Grbl prints them: mm to 3 decimals, or inches to 4 with $13=1."""
        if self.report_inches:
            return ",".join(f"{v / 25.4:.4f}" for v in mm)
        return ",".join(f"{v:.3f}" for v in mm)

    def work_position_mm(self, now: float) -> np.ndarray:
        return self.position_mm(now) - self.work_offset_mm

    def soft_reset(self, now: float) -> bytes:
        # A reset during motion loses position in real GRBL; here the table just stops where it is.
        self._halt(now)
        self.hold = False
        self._rx.clear()
        self._blocked_bytes = 0
        self.wco_counter = 0
        return BANNER

    def feed_hold(self, now: float) -> None:
        if not self.alarm:
            self._halt(now)
            self.hold = True

    def cycle_start(self, now: float) -> None:
        if self.hold:
            self.hold = False
            self._specs = [(t, v, False) for t, v, _ in self._specs]
            self._replan(now)

    # --- lines -----------------------------------------------------------------------------------

    def _settings_report(self) -> bytes:
        accel = [UNLIMITED_ACCEL_MM_S2 if math.isinf(a) else a for a in self.accel_mm_s2]
        rows = [f"$10={int(self.report_mpos)}", f"$11={self.junction_deviation_mm:.3f}",
                f"$13={int(self.report_inches)}"]
        rows += [f"${110 + i}={v:.3f}" for i, v in enumerate(self.max_rate_mm_min)]
        rows += [f"${120 + i}={v:.3f}" for i, v in enumerate(accel)]
        return "".join(f"{r}\r\n" for r in rows).encode("ascii") + b"ok\r\n"

    def _set(self, number: int, value: float) -> bytes:
        if number == 10:
            self.report_mpos = bool(int(value) & 1)
        elif number == 11:
            self.junction_deviation_mm = value
        elif number == 13:
            self.report_inches = bool(value)
        elif 110 <= number <= 112:
            self.max_rate_mm_min[number - 110] = value
        elif 120 <= number <= 122:
            self.accel_mm_s2[number - 120] = value
        return b"ok\r\n"

    def execute(self, text: str, now: float) -> bytes | None:
        """Answer one line (without its terminator); ``None`` if it must wait for a planner slot
        (nothing is changed then)."""
        line = text.strip().upper().replace(" ", "")
        if not line:
            return b"ok\r\n"
        if line.startswith("$"):
            self.lines.append(text.strip())
            if line == "$X":
                self.alarm = False
                return b"[MSG:Caution: Unlocked]\r\nok\r\n"
            if line == "$H":
                self.alarm = False
                self._specs.clear()
                self._blocks.clear()
                self._rest = np.zeros(3)
                return b"ok\r\n"
            if line == "$$":
                return self._settings_report()
            if line == "$#":
                rows = [f"[G54:{self._coords(self.work_offset_mm)}]"]
                rows += [f"[G{n}:{self._coords(np.zeros(3))}]" for n in (55, 56, 57, 58, 59, 28, 30, 92)]
                rows.append(f"[TLO:{self._coords([0.0])}]")
                return "".join(f"{r}\r\n" for r in rows).encode("ascii") + b"ok\r\n"
            m = _SET.fullmatch(line)
            if m:
                return self._set(int(m.group(1)), float(m.group(2)))
            return b"ok\r\n"
        answer = self._gcode(line, text, now)
        if answer is not None:
            self.lines.append(text.strip())
        return answer

    def _gcode(self, line: str, text: str, now: float) -> bytes | None:
        if self.alarm:
            return b"error:9\r\n"
        words = _WORD.findall(line)
        if "".join(a + b for a, b in words) != line:
            return b"error:1\r\n"
        motion = None
        absolute = self.absolute
        target = {}
        feed = None
        for letter, value in words:
            if letter == "G":
                g = float(value)
                if g in (0.0, 1.0):
                    motion = int(g)
                elif g == 21.0:
                    pass
                elif g == 90.0:
                    absolute = True
                elif g == 91.0:
                    absolute = False
                else:
                    return b"error:20\r\n"  # unsupported command (G20 inches included)
            elif letter in "XYZ":
                target["XYZ".index(letter)] = float(value)
            elif letter == "F":
                feed = float(value)
                if feed <= 0:
                    return b"error:4\r\n"
            elif letter == "N":
                continue
            else:
                return b"error:20\r\n"
        feed_mm_min = feed if feed is not None else self.feed_mm_min
        if target:
            if motion is None:
                return b"error:20\r\n"  # no modal motion state kept by this fake
            if motion == 1 and feed_mm_min is None:
                return b"error:22\r\n"  # feed rate undefined
            if self.planner_full(now):
                return None
        self.absolute = absolute
        self.feed_mm_min = feed_mm_min
        if target:
            goal = self.planned_mm()
            for axis, v in target.items():  # work coordinates: the machine's, less the offset
                goal[axis] = v + self.work_offset_mm[axis] if absolute else goal[axis] + v
            self.moves.append(text.strip())
            self._plan(goal, self.rapid_mm_s if motion == 0 else feed_mm_min / 60.0, now)
        return b"ok\r\n"
