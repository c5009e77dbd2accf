"""A fake GRBL 1.1 xy table on a pty.

Real-time characters are acted on wherever they appear: ``?`` answers a status report
``<Idle|MPos:x,y,z|FS:f,0>``, Ctrl-X soft-resets (banner), ``~``/``!`` are ignored. Lines end at
``\\n`` or ``\\r``; each is answered ``ok`` or ``error:N`` (an empty line gets ``ok``). Supported:
``G0``/``G1`` with ``X Y Z F`` words (``G1`` needs a feed rate, error 22 otherwise), ``G21``,
``G90``/``G91``, ``$X`` (unlock), ``$H`` (home to 0), other ``$`` commands (``ok``). While in
Alarm every G-code line gets ``error:9``. Moves are planned back to back (a relative move starts
where the previous one ends) and run in straight lines at ``rapid_mm_s`` (G0) or the feed rate
(G1), timed by the event loop's clock; a move planned while ``stall`` is set never progresses
(state Run), as a table whose motor is blocked.
"""

from __future__ import annotations

import math
import os
import re

import numpy as np

from ris_testbed.fakes import PtyFake, Session

__all__ = ["FakeGrbl", "BANNER"]

BANNER = b"\r\nGrbl 1.1h ['$' for help]\r\n"
_WORD = re.compile(r"([A-Z])([-+]?(?:\d+\.?\d*|\.\d+))")


class _Controller(Session):
    def __init__(self, device: "FakeGrbl") -> None:
        self.device = device
        self.line = bytearray()

    def feed(self, data: bytes, now: float) -> bytes:
        out = bytearray()
        for c in data:
            if c == ord("?"):
                out += self.device.status_report(now)
            elif c == 0x18:
                self.line.clear()
                out += self.device.soft_reset(now)
            elif c in b"~!":
                continue
            elif c in b"\r\n":
                text = self.line.decode("latin-1")
                self.line.clear()
                out += self.device.execute(text, now)
            else:
                self.line.append(c)
        return bytes(out)


class FakeGrbl(PtyFake):
    """Table state: ``position_mm(now)``, ``alarm``, ``moves`` (every motion line received)."""

    kind = "grbl"

    def __init__(
        self,
        link_path: str | os.PathLike | None = None,
        *,
        rapid_mm_s: float = 2000.0,
        alarm: bool = False,
    ) -> None:
        super().__init__(link_path)
        self.rapid_mm_s = rapid_mm_s
        self.alarm = alarm
        self.stall = False
        self.absolute = True
        self.feed_mm_min: float | None = None
        self.moves: list[str] = []
        self.lines: list[str] = []
        # planned motion: segments (start time, from, to, speed mm/s, frozen), run back to back
        self._segments: list[tuple[float, np.ndarray, np.ndarray, float, bool]] = []
        self._rest = np.zeros(3)  # where the table is when no segment is left

    def new_session(self) -> Session:
        return _Controller(self)

    def on_link_up(self) -> None:
        self.send(BANNER + (b"[MSG:'$H'|'$X' to unlock]\r\n" if self.alarm else b""))

    def planned_mm(self) -> np.ndarray:
        """Where the table ends up once every planned move is done (relative moves start here)."""
        return (self._segments[-1][2] if self._segments else self._rest).copy()

    def _evaluate(self, now: float) -> tuple[np.ndarray, float]:
        """(position, speed) at ``now``."""
        pos = self._rest
        for t0, p0, p1, speed, frozen in self._segments:
            if now < t0 or frozen:
                return p0.copy(), speed if frozen else 0.0
            dist = float(np.linalg.norm(p1 - p0))
            if dist > 0 and now < t0 + dist / speed:
                return p0 + (p1 - p0) * ((now - t0) * speed / dist), speed
            pos = p1
        return pos.copy(), 0.0

    def position_mm(self, now: float) -> np.ndarray:
        return self._evaluate(now)[0]

    def moving(self, now: float) -> bool:
        return not np.allclose(self.position_mm(now), self.planned_mm(), atol=1e-9)

    def _plan(self, goal: np.ndarray, speed: float, now: float) -> None:
        while self._segments:  # forget finished segments, so that a long scan stays cheap
            t0, p0, p1, v, frozen = self._segments[0]
            if frozen or now < t0 + float(np.linalg.norm(p1 - p0)) / v:
                break
            self._rest = p1
            self._segments.pop(0)
        if self._segments:
            t0, p0, p1, v, frozen = self._segments[-1]
            start = math.inf if frozen else max(now, t0 + float(np.linalg.norm(p1 - p0)) / v)
        else:
            start = now
        self._segments.append((start, self.planned_mm(), goal, speed, self.stall))

    def _halt(self, now: float) -> None:
        self._rest = self.position_mm(now)
        self._segments.clear()

    def status_report(self, now: float) -> bytes:
        state = "Alarm" if self.alarm else ("Run" if self.moving(now) else "Idle")
        (x, y, z), speed = self._evaluate(now)
        feed = 0 if state != "Run" else int(round(speed * 60))
        return f"<{state}|MPos:{x:.3f},{y:.3f},{z:.3f}|FS:{feed},0>\r\n".encode("ascii")

    def soft_reset(self, now: float) -> bytes:
        # A reset during motion loses position in real GRBL; here the table just stops where it is.
        self._halt(now)
        return BANNER

    def execute(self, text: str, now: float) -> bytes:
        """Answer one line (without its terminator)."""
        line = text.strip().upper().replace(" ", "")
        if text.strip():
            self.lines.append(text.strip())
        if not line:
            return b"ok\r\n"
        if line == "$X":
            self.alarm = False
            return b"[MSG:Caution: Unlocked]\r\nok\r\n"
        if line == "$H":
            self.alarm = False
            self._segments.clear()
            self._rest = np.zeros(3)
            return b"ok\r\n"
        if line.startswith("$"):
            return b"ok\r\n"
        if self.alarm:
            return b"error:9\r\n"
        words = _WORD.findall(line)
        if "".join(a + b for a, b in words) != line:
            return b"error:1\r\n"
        motion = None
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
                    self.absolute = True
                elif g == 91.0:
                    self.absolute = False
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
        if feed is not None:
            self.feed_mm_min = feed
        if target:
            if motion is None:
                return b"error:20\r\n"  # no modal motion state kept by this fake
            if motion == 1 and self.feed_mm_min is None:
                return b"error:22\r\n"  # feed rate undefined
            goal = self.planned_mm()
            for axis, v in target.items():
                goal[axis] = v if self.absolute else goal[axis] + v
            self.moves.append(text.strip())
            self._plan(goal, self.rapid_mm_s if motion == 0 else self.feed_mm_min / 60.0, now)
        return b"ok\r\n"
