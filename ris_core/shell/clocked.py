"""The interpreter of a daemon under the shared virtual clock (several UEs on the emulated clock;
ris_core/node/vclock.py says why and how).

It is :class:`~ris_core.shell.interpreter.Interpreter` with ``now`` the last instant granted, not
the loop's: the node's timers are not armed on the loop but reported in the daemon's
:class:`~ris_core.net.protocol.ClockAsk` when its turn is done (its commands carried out, its
datagrams sent), and the node runs only in the turns the emulator grants. The emulator's own
interpreter keeps the :class:`~ris_core.node.vclock.Schedule` and takes its own turns in process.

A daemon that dies must not hang the others; the wall-clock timers left are watchdogs of
``silent_s`` (``network.peer_timeout_s``). A daemon waiting for its turn may wait long (the others'
turns), so it asks the emulator a ``Hello`` every third of ``silent_s`` (answered by the endpoint):
an emulator silent for ``silent_s`` stops it with one line (exit 1). The emulator counts a UE dead
when the turn it granted is not reported within ``silent_s``, or when it waits without a datagram
(its Hellos) for as long: it is dropped from the schedule and the run goes on (the emulator's node
and the controller take a LOST turn first, which fails their requests to it and discards a
message it sent as it died, and in which the controller counts it out at once); its agent started
again is refused (one line, exit 2). A silent controller,
or a daemon stopped with an error, ends the run: every other daemon is told
(``ClockStep.ABORT``), a UE stops with one line naming it (exit 1), the controller and the
emulator log it and keep serving status. Waiting for the others to join has no deadline while the
emulator answers (a daemon serving a run waits for its peers, as the controller waits for a UE).
"""

from __future__ import annotations

import math

from ris_core.errors import ConfigError, DeviceError
from ris_core.net.endpoint import RequestReceived
from ris_core.net.protocol import ClockAsk, ClockStep, Hello, HelloReply, Role
from ris_core.node.vclock import ClockedLink, Schedule, participant
from ris_core.shell.interpreter import Interpreter
from ris_core.shell.sockets import read_datagram

__all__ = ["ClockedInterpreter", "ClockRefused", "ClockStopped", "NAMES", "clocked_link", "clocked_interpreter"]

NAMES = {0: "the channel-emulator", 1: "the ris-controller"}
REJOIN_S = 0.5  # how often a daemon asks to join again until its first grant
SLOW_TURN_S = 5.0  # a turn not reported this long is said (network.peer_timeout_s later: dead)


class ClockStopped(DeviceError):
    """The shared virtual clock stopped: a daemon of the run fell silent (exit 1)."""


class ClockRefused(ConfigError):
    """A UE's agent started again while the run it was dropped from goes on (exit 2)."""


def _name(index: int, ues=()) -> str:
    if index in NAMES:
        return NAMES[index]
    i = index - 2
    return f"the ue-agent of {ues[i]}" if 0 <= i < len(ues) else f"ue-agent {i}"


class ClockedInterpreter(Interpreter):
    """See the module docstring. ``index``: this node's place in the schedule (0 the emulator,
    which passes ``schedule``; the others ``emulator_address``); ``ues``: the UE ids, for lines."""

    def __init__(self, node, sock, handlers, *, name: str, index: int, silent_s: float,
                 schedule: Schedule | None = None, emulator_address=None, ues=()) -> None:
        assert isinstance(node.link, ClockedLink)
        super().__init__(node, sock, handlers, name=name)
        self.index, self.silent_s, self.schedule = index, float(silent_s), schedule
        self.emulator_address, self.ues = emulator_address, tuple(ues)
        self.virtual_s = 0.0
        self._grant = None  # the grant whose messages have not all arrived yet
        self._turn = 0
        self._in_turn = False
        self._ended = False
        self._start = None
        self._asks: dict[int, RequestReceived] = {}  # at the emulator: each node's held ClockAsk
        self._watchdog = None
        self._heard = 0.0  # loop time of the emulator's last answer (a grant, a HelloReply)
        self._waiting = False  # for a grant, from the emulator
        self._outbox: list = []  # a turn's datagrams, sent with its ClockAsk (below)
        self._seen: dict[int, float] = {}  # at the emulator: loop time each node was last heard
        self._census = None  # ... and the timer that drops a UE silent for silent_s
        self._join_boots: dict[int, int] = {}  # at the emulator: the boot each node joined with
        self._rejoin = None  # the timer that asks to join again until the first grant comes

    def now(self) -> float:
        return self.virtual_s

    def begin(self, start) -> None:
        """Under the shared clock the run starts as in simulate: each UE's ``start`` is its first
        turn; the emulator and the controller have no start of their own (the UEs' StartRun shows
        the run's configuration)."""
        self.join(start if self.index >= 2 else None)

    def join(self, start=None) -> None:
        """Ask for the first turn; ``start(now)`` is the node's START step (a UE's)."""
        self._start = start
        self._report(ClockAsk(0, math.nan, 0, ()))

    # --- datagrams ------------------------------------------------------------------------------

    def _readable(self) -> None:
        sock = self._sock
        if self._closed or sock is None:
            return
        link = self.node.link
        if self.schedule is None:
            self.send_errors += read_datagram(sock, link.receive_datagram, self.virtual_s)
        else:
            self.send_errors += read_datagram(sock, self._heard_from, self.virtual_s)
        link.pull()
        if self._ended:
            link.release_all()
            self.node.process(self.virtual_s)
        elif link.outside:  # a tool's request: answered at once, the run's messages stay held
            link.outside = False
            self.node.process(self.virtual_s)
        while link.clock:
            ev = link.clock.popleft()
            if type(ev) is RequestReceived:
                self._on_ask(ev)
                continue
            self._heard = self._loop.time()
            if type(ev.message) is not HelloReply:
                self._grant = ev.message
                self._waiting = False
        self._try_turn()
        self.pump()

    def _heard_from(self, data: bytes, addr, now: float) -> None:
        """The emulator: any datagram of a node (its Hello probes while it waits) says it is alive."""
        link = self.node.link
        index = link.addresses.get(addr)
        if index is not None:
            self._seen[index] = self._loop.time()
        link.receive_datagram(data, addr, now)

    def _send(self, datagrams) -> None:
        # A daemon's turn's datagrams go out with its ClockAsk, not before: nothing reads them
        # before the next turn anyway (one turn at a time), and a daemon killed mid-turn (during a
        # record's fsync) then leaves no message the schedule does not know of, which would be
        # handed to its receiver in place of one it owes it.
        if self._in_turn and self.schedule is None:
            self._outbox.extend(datagrams)
        else:
            super()._send(datagrams)

    # --- turns ----------------------------------------------------------------------------------

    def _try_turn(self) -> None:
        grant = self._grant
        if grant is None or self._in_turn or self._closed:
            return
        if grant.step in (ClockStep.END, ClockStep.ABORT):
            self._grant = None
            self._stop_clock(grant)
            return
        if grant.step is not ClockStep.LOST and not self.node.link.release(grant.expect, grant.order):
            return  # a message of the run is still on its way here
        self._grant = None
        self._disarm()
        self.virtual_s, self._turn, self._in_turn = grant.now_s, grant.turn, True
        node, now = self.node, grant.now_s
        if grant.step is ClockStep.START:
            if self._start is not None:
                self._start(now)
        elif grant.step is ClockStep.TIMER:
            node.handle_timer(now)
        elif grant.step is ClockStep.LOST:  # a UE left the run: its requests fail, its last message goes
            node.link.lose(grant.peer, grant.expect)
            self._log.info("virtual_clock_lost", ue=_name(grant.peer, self.ues), now_s=round(now, 6))
            node.process(now)
        else:
            node.process(now)
        self.pump()

    def _may_end(self) -> bool:
        # a node that ended its run still answers its turns until the clock ends; an error ends it at once
        return self._ended or self.node.stopped[1] is not None

    def _pumped(self) -> None:
        # the node's timers are the schedule's: reported with the turn, not armed on the loop
        if self._in_turn and not self._tasks:
            self._finish_turn()

    def _finish_turn(self) -> None:
        node = self.node
        if node.link.released:  # a request to a lost UE failed outside the node's process(): its turn still
            node.process(self.virtual_s)
            self.pump()
            return
        self._in_turn = False
        when = node.get_timer()
        stopped = 0 if node.stopped is None else 1 if node.stopped[1] is None else 2
        self._report(ClockAsk(self._turn, math.nan if when is None else when, stopped, node.link.take_sent()))

    def _report(self, ask: ClockAsk) -> None:
        if self.schedule is not None:  # the emulator: its own turns are in process
            self._deliver(self.schedule.report(self.index, ask))
            return
        inner = self.node.link._inner
        inner.send_request(self.emulator_address, ask, self.virtual_s, peer_role=Role.EMULATOR)
        out, self._outbox = self._outbox, []
        out.extend(inner.datagrams_to_send(self.virtual_s))
        self._send(out)
        if not ask.turn:
            self._log.info("virtual_clock_join", emulator=f"{self.emulator_address[0]}:{self.emulator_address[1]}",
                           waiting_for=f"the channel-emulator, the ris-controller and {len(self.ues)} ue-agents")
            self._rejoin = self._loop.call_later(REJOIN_S, self._join_again)
        self._heard, self._waiting = self._loop.time(), True
        if self._watchdog is None:
            self._watchdog = self._loop.call_later(self.silent_s / 3, self._probe)

    def _join_again(self) -> None:
        """Until its first grant: the join sent again. Nothing is resent under the clock, and a
        daemon started before the emulator (three terminals, in any order) sent its first join to
        a port nobody had bound yet. Every join is a request of its own (the emulator answers the
        last it holds), none cancelled: a grant may be on its way to an earlier one."""
        self._rejoin = None
        if self._turn or self._grant is not None or self._ended or self._closed:
            return
        inner = self.node.link._inner
        inner.send_request(self.emulator_address, ClockAsk(0, math.nan, 0, ()), self.virtual_s, peer_role=Role.EMULATOR)
        self._send(inner.datagrams_to_send(self.virtual_s))
        self._rejoin = self._loop.call_later(REJOIN_S, self._join_again)

    def _probe(self) -> None:
        """While it waits for its turn: the emulator still answers (a Hello), or one line, exit 1."""
        self._watchdog = None
        if not self._waiting or self._ended or self._closed:
            return
        if self._loop.time() - self._heard > self.silent_s:
            addr = self.emulator_address
            self._fatal(ClockStopped(f"the virtual clock stopped: no answer from the channel-emulator at "
                                     f"{addr[0]}:{addr[1]} for {self.silent_s:g} s"))
            return
        inner = self.node.link._inner
        inner.send_request(self.emulator_address, Hello(), self.virtual_s, peer_role=Role.EMULATOR)
        self._send(inner.datagrams_to_send(self.virtual_s))
        self._watchdog = self._loop.call_later(self.silent_s / 3, self._probe)

    # --- the emulator: the schedule's grants --------------------------------------------------

    def _on_ask(self, request: RequestReceived) -> None:
        index = participant(request.peer_role, request.instance)
        if self.schedule is None or index is None:
            return
        self._seen[index] = self._loop.time()
        if request.message.turn == 0:
            if self._join_boots.get(index) == request.boot_id:  # the same process's join, sent again
                if index in self._asks:  # the grant answers the last one; the one it replaces is let go
                    self.node.link._inner.decline(self._asks[index])
                    self._asks[index] = request
                return
            self._join_boots[index] = request.boot_id
        self._asks[index] = request
        if index == self.schedule.active:
            self._disarm()
        if self._census is None and not self._ended:
            self._census = self._loop.call_later(self.silent_s / 3, self._check_alive)
        self._deliver(self.schedule.report(index, request.message))

    def _deliver(self, grants) -> None:
        inner = self.node.link._inner
        for index, grant in grants:
            if index == self.index:
                self._grant = grant
                self._loop.call_soon(self._local_turn)  # not from inside the turn that just ended
                continue
            request = self._asks.pop(index, None)
            if request is not None:
                inner.send_reply(request, grant, self.virtual_s)
        self._send(inner.datagrams_to_send(self.virtual_s))
        active = self.schedule.active
        if active is not None and active != self.index and self.schedule.ended is None:
            self._disarm()  # the node granted a turn must ask again within silent_s
            self._watchdog = self._loop.call_later(self.silent_s, self._on_silent, active)
            # the others' terminals show their progress stand still: say early on whom they wait
            self._loop.call_later(min(SLOW_TURN_S, self.silent_s / 3), self._slow_turn, active, self.schedule.turn)

    def _local_turn(self) -> None:
        self._try_turn()
        self.pump()

    # --- the end, and the watchdog ------------------------------------------------------------

    def _stop_clock(self, grant) -> None:
        self._ended = True
        self._disarm()
        if grant.step is ClockStep.ABORT and grant.expect == self.index and self._turn == 0:
            self._fatal(ClockRefused("the run under the shared virtual clock is under way without this UE (dropped "
                                     "as dead, or still held by its previous process); a UE cannot rejoin it: "
                                     "restart the channel-emulator and the ris-controller for a new run"))
            return
        if grant.step is ClockStep.ABORT and grant.expect == self.index:  # this one was dropped as dead
            self._fatal(ClockStopped(f"the virtual clock went on without this ue-agent: it did not report its turn "
                                     f"for {self.silent_s:g} s (network.peer_timeout_s)"))
            return
        if grant.step is ClockStep.ABORT:
            who = "no daemon had a timer or a message before the clock's horizon (stuck)" \
                if grant.expect >= 2 + len(self.ues) else \
                f"{_name(grant.expect, self.ues)} fell silent or stopped with an error"
            if self.index >= 2:  # a UE's scan cannot go on: one line, exit 1
                self._fatal(ClockStopped(f"the virtual clock stopped the run: {who}"))
                return
            self._log.warning("virtual_clock_stopped", reason=who)
        if self.schedule is not None:
            self._log.info("virtual_clock_end", now_s=round(self.virtual_s, 6), turns=self.schedule.turns)
        if self.index >= 2 and self.node.stopped is None:  # a UE joining a run that is over
            self._fatal(ClockStopped("the virtual clock of the run has ended (a UE joined after it): restart the "
                                     "channel-emulator and the ris-controller for a new run"))
            return
        self.node.link.release_all()
        self.node.process(self.virtual_s)
        self.pump()

    def _disarm(self) -> None:
        if self._watchdog is not None:
            self._watchdog.cancel()
            self._watchdog = None

    def _slow_turn(self, index: int, turn: int) -> None:
        schedule = self.schedule
        if schedule.active == index and schedule.turn == turn and schedule.ended is None and not self._closed:
            self._log.warning("virtual_clock_waiting", daemon=_name(index, self.ues),
                              waited_s=round(min(SLOW_TURN_S, self.silent_s / 3), 3), dead_after_s=self.silent_s)

    def _on_silent(self, silent: int) -> None:
        """The emulator: the node it granted a turn did not ask again. A UE is dropped, the run goes
        on; without the controller it cannot, and every other daemon is told."""
        self._watchdog = None
        if silent >= 2:
            self._drop(silent)
            return
        self._log.warning("virtual_clock_silent", daemon=_name(silent, self.ues), after_s=self.silent_s)
        self._deliver(self.schedule.abort(silent))

    def _drop(self, silent: int) -> None:
        self._log.warning("virtual_clock_dropped", daemon=_name(silent, self.ues), after_s=self.silent_s,
                          now_s=round(self.schedule.now, 6))
        self._deliver(self.schedule.drop(silent))

    def _check_alive(self) -> None:
        """The emulator, every third of silent_s: a UE waiting for a turn probes it with a Hello; one
        not heard for silent_s is dead (the one holding the turn is the turn watchdog's)."""
        self._census = None
        schedule = self.schedule
        if self._ended or self._closed or schedule.ended is not None:
            return
        if schedule.turns:
            limit = self._loop.time() - self.silent_s
            for i in sorted(schedule.joined - schedule.dead):
                if i >= 2 and i != schedule.active and not schedule.stopped[i] and self._seen.get(i, 0.0) < limit:
                    self._drop(i)
        self._census = self._loop.call_later(self.silent_s / 3, self._check_alive)

    async def close(self) -> None:
        self._disarm()
        if self._rejoin is not None:
            self._rejoin.cancel()
            self._rejoin = None
        if self._census is not None:
            self._census.cancel()
            self._census = None
        await super().close()


# --- what a daemon calls ----------------------------------------------------------------------------


def clocked_link(cfg, net, link):
    """``link`` under the shared virtual clock when the config runs on it
    (``ris_core.model.ues.shared_clock``), else ``link`` itself."""
    from ris_core.model.ues import shared_clock, ue_specs

    if not shared_clock(cfg):
        return link
    own = {"emulator": 0, "controller": 1}
    addresses = {tuple(net.peers[n]): i for n, i in own.items() if n in net.peers}
    for s in ue_specs(cfg):
        addresses[tuple(s["address"])] = 2 + s["instance"]
    return ClockedLink(link, addresses)


def clocked_interpreter(cfg, net, node, sock, handlers, *, name: str, index: int) -> Interpreter:
    """The daemon's interpreter: a :class:`ClockedInterpreter` when its node's link is clocked."""
    if not isinstance(node.link, ClockedLink):
        return Interpreter(node, sock, handlers, name=name)
    from ris_core.model.ues import ue_specs

    ids = [str(u["id"]) for u in cfg["ues"]]
    # ten times the longest path, and ten minutes more: far past any run's end (a time-shared
    # UE's last adaptation can outlast its path by N frames of max_trials trials), reached only
    # by a run that does not end
    longest_s = max(s["trajectory"].duration_s for s in ue_specs(cfg))
    schedule = Schedule(2 + len(ids), [2 + i for i in range(len(ids))], horizon_s=10.0 * longest_s + 600.0) \
        if index == 0 else None
    emulator = None if index == 0 else tuple(net.peers["emulator"])
    node.link.schedule = schedule
    return ClockedInterpreter(node, sock, handlers, name=name, index=index, silent_s=net.peer_timeout_s,
                              schedule=schedule, emulator_address=emulator, ues=ids)
