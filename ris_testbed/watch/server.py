"""``ris-testbed watch``: the monitor endpoint and the web server of the live view (asyncio shell).

Live: a UDP endpoint of role MONITOR bound at ``network.monitor`` takes the daemons' Telemetry
(authenticated with the testbed's key like every datagram) into a :class:`~.state.WatchState`, and
greets each daemon with ``Hello`` (four times a second until it answers, then once a second): the
reply says it is up, and the Hello tells the daemon the monitor's boot, which its telemetry must
name (a daemon holds its telemetry until then). Replay: the state is loaded once from a run
directory. Either way an aiohttp server (sharing the one event loop) serves the page and its
assets from the package (no CDN: lab machines are often offline), ``/api/layout``, ``/api/state``
and ``/metrics`` (Prometheus text, prometheus_client). Only GET routes: the view steers nothing.

What it serves is built from what the network sent, so the server treats it as hostile
(docs/watch.md, "What the server checks"): telemetry is taken only from the configured daemons'
roles, each naming itself, and through the schema (ris_core.net.telemetry); every response carries a
strict Content-Security-Policy; a request whose ``Host`` is not the bound address is refused (DNS
rebinding); a connection that sends no complete request within ``HTTP_IDLE_S`` is closed.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import functools
import importlib.resources
import ipaddress
import math
import os
import socket
import sys
from collections.abc import Mapping

import numpy as np
from aiohttp import web
from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

from ris_core.config import source_of, ue_addresses
from ris_core.shell.daemon import load_network_key
from ris_core.errors import ConfigError
from ris_core.log import get_logger
from ris_core.net.protocol import Hello, Role, Telemetry
from ris_core.model.mobility import Trajectory, is_continuous
from ris_core.model.scan import scan_positions
from ris_core.model.signal_model import layout_from_config
from ris_core.shell.udp import EndpointClosed, UdpEndpoint

from .state import SOURCES, WatchState

__all__ = ["layout_document", "new_state", "build_app", "serve_watch", "allowed_hosts", "metrics_registry",
           "PING_S", "HTTP_IDLE_S", "CSP"]

log = get_logger("watch")
PING_S = 0.25  # greeting a daemon that has not answered yet
PING_UP_S = 1.0  # greeting one that has
# Telemetry is never resent: while the watch is starved of CPU, the daemons' batches (up to 8 KiB
# each, ~30/s) wait in its socket; the default buffer (~200 KiB) overflows within a second or two
# and the view loses positions for good. 4 MiB holds tens of seconds (the kernel caps it at rmem_max).
RECEIVE_BUFFER_BYTES = 4 << 20
_ROLE = {"ue_agent": Role.UE, "controller": Role.CONTROLLER, "emulator": Role.EMULATOR}
_STATIC = importlib.resources.files("ris_testbed.watch") / "static"
# A connection is closed when it has not sent a complete request this long after it opened or
# after its last response (aiohttp's keep-alive timer, armed at connect): a slow or silent client
# holds a socket at most this long. The page asks every 80 ms, so it never waits that long.
HTTP_IDLE_S = 5.0
# The page's own files only: no inline script or style, nothing from elsewhere, never framed.
CSP = ("default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self'; connect-src 'self'; "
       "object-src 'none'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'")
_HEADERS = {"Content-Security-Policy": CSP, "X-Content-Type-Options": "nosniff", "Referrer-Policy": "no-referrer",
            "X-Frame-Options": "DENY", "Cache-Control": "no-store"}
_TYPES = {".html": "text/html", ".js": "application/javascript", ".css": "text/css", ".svg": "image/svg+xml"}


def _spacing_m(positions_yz: np.ndarray, configured_m: float) -> float:
    """Nearest-neighbour distance of the elements (the drawn cell size)."""
    n = len(positions_yz)
    if n < 2 or n > 3000:
        return configured_m
    d = np.sqrt(((positions_yz[:, None, :] - positions_yz[None, :, :]) ** 2).sum(-1))
    d[np.diag_indices(n)] = np.inf
    return float(d.min())


def layout_document(cfg: Mapping, *, mode: str) -> dict:
    """``/api/layout``: what the page draws once (the RIS in its geometry, the scan grid)."""
    layout = layout_from_config(cfg)
    yz = layout.positions_m[:, 1:3]
    positions = scan_positions(cfg)
    shape = {"hexagonal": "hexagon", "rectangular": "square"}.get(layout.lattice, "circle")
    return {
        "mode": mode,
        "layout": layout.name,
        "lattice": layout.lattice,
        "shape": shape,
        "num_states": len(cfg["scenario"]["ris"]["alphabet"]),
        # each state's reflection coefficient (amplitude, phase in degrees): the legend names them so
        "alphabet": [[float(a["amplitude"]), float(a["phase_deg"])] for a in cfg["scenario"]["ris"]["alphabet"]],
        "element_ids": list(layout.element_ids),
        "y_m": np.round(yz[:, 0], 6).tolist(),
        "z_m": np.round(yz[:, 1], 6).tolist(),
        "spacing_m": _spacing_m(yz, cfg["scenario"]["ris"]["element_spacing_m"]),
        "positions_m": np.round(positions[:, :2], 6).tolist(),
        "step_m": cfg["scan"]["step_m"],
        "config": source_of(cfg),
    } | _path_document(cfg)


def _path_document(cfg: Mapping) -> dict:
    """A continuous scan's path (x, y of the trajectory's points, at most ~2000 drawn) and duration."""
    if not is_continuous(cfg):
        return {"scan_mode": "stop_and_go", "path_m": None, "path_duration_s": None}
    try:
        trajectory = Trajectory.from_config(cfg)
    except ConfigError as exc:  # a trajectory file gone since the run: the view shows the rest
        log.warning("trajectory_unusable", error=str(exc))
        return {"scan_mode": "continuous", "path_m": None, "path_duration_s": None}
    points = trajectory.points_m[:, :2]
    points = points[:: max(1, len(points) // 2000)]
    return {"scan_mode": "continuous", "path_m": np.round(points, 6).tolist(),
            "path_duration_s": trajectory.duration_s}


def new_state(cfg: Mapping, *, mode: str = "live", history: int = 4000) -> WatchState:
    """An empty :class:`WatchState` for a configuration (a continuous scan's: its grid and path)."""
    layout = layout_from_config(cfg)
    positions = scan_positions(cfg)
    path = _path_document(cfg)
    return WatchState(layout.num_elements, len(positions), threshold_dbm=cfg["experiment"]["thresholds_dbm"][0],
                      mode=mode, history=history, positions_xy_m=positions if is_continuous(cfg) else None,
                      scan_mode=path["scan_mode"], path_duration_s=path["path_duration_s"])


class _Metrics:
    """The state's numbers as Prometheus metrics, read at each scrape (nothing kept twice)."""

    def __init__(self, state_of, clock) -> None:
        self.state_of = state_of
        self.clock = clock

    def collect(self):
        st: WatchState = self.state_of()
        now = self.clock()

        # the run's series carry its ``run`` label (a new run is a new series: each only goes up);
        # the watch's own telemetry counters carry none (a batch that cannot be read has no run)
        run = st.run_identity()
        label = [run["id"]]

        def gauge(name, doc, value):
            g = GaugeMetricFamily(name, doc, labels=["run"])
            g.add_metric(label, float(value))
            return g

        def counter(name, doc, value, labelled=True):
            c = CounterMetricFamily(name, doc, labels=["run"] if labelled else None)
            c.add_metric(label if labelled else [], float(value))
            return c

        info = GaugeMetricFamily("ris_watch_run_info", "the run shown (always 1): its identity in the labels",
                                 labels=["run", "run_hash", "out_dir", "algorithm", "mode"])
        info.add_metric([run["id"], run["run_hash"] or "", run["out_dir"] or "", run["algorithm"] or "",
                         run["mode"]], 1.0)
        yield info
        yield gauge("ris_watch_run_finished", "1 once the ue-agent has ended the run", run["status"] == "finished")
        yield gauge("ris_watch_position_index", "index of the position being measured",
                    min(st.position_index, st.positions_total))
        yield gauge("ris_watch_positions_total", "positions in the scan", st.positions_total)
        yield gauge("ris_watch_positions_recorded", "positions recorded so far", st.positions_recorded())
        yield counter("ris_watch_trials", "trials run (UE)", st.trials_count())
        yield counter("ris_watch_adaptations", "adaptations triggered (UE)", st.adaptations)
        kept, reverted = st.kept_reverted()
        yield counter("ris_watch_kept_flips", "trials whose candidate was kept", kept)
        yield counter("ris_watch_reverted", "trials whose candidate was reverted", reverted)
        yield gauge("ris_watch_trials_per_second", "trial rate over the last seconds", st.trials_per_s())
        eta = st.eta_s()
        if eta is not None:
            yield gauge("ris_watch_eta_seconds", "estimated time to the end of the scan", eta)
        for name, doc, value in (("ris_watch_last_power_dbm", "last measured power", st.last_power_dbm),
                                 ("ris_watch_threshold_dbm", "the UE's threshold P_TS", st.threshold_dbm)):
            if value is not None and math.isfinite(value):
                yield gauge(name, doc, value)
        c = st.counters()
        for key, doc in (("retransmissions", "requests sent again after a timeout with no Ack, summed over the daemons"),
                         ("drops", "datagrams the daemons refused on arrival"),
                         ("timeouts", "requests that failed"),
                         ("acks_sent", "Acks sent for requests still being served"),
                         ("acks_received", "Acks accepted: requests not resent while served"),
                         ("ack_waits", "requests acknowledged at least once"),
                         ("reasks", "acknowledged requests asked again after the announced time"),
                         ("bad_acks", "Acks refused: for no request, from no server, or beyond the bound"),
                         ("spurious_retransmissions", "resends the server's answer showed needless (a stalled host)")):
            yield counter(f"ris_watch_{key}", doc, c[key])
        for key, doc in (("telemetry_batches", "telemetry batches received"),
                         ("telemetry_lost", "telemetry batches lost on the way (gaps in seq)"),
                         ("telemetry_unreadable", "telemetry batches dropped: not as the telemetry schema says"),
                         ("telemetry_refused", "telemetry batches dropped: from a role that is not the source named"),
                         ("telemetry_stale", "telemetry batches dropped: from an earlier ue-agent than the run's")):
            yield counter(f"ris_watch_{key}", doc, c[key], labelled=False)
        yield from _ue_series(st.ues(now))
        up = GaugeMetricFamily("ris_watch_peer_up", "1 if the daemon was heard in the last seconds", labels=["peer"])
        for name, p in st.peer_states(now).items():
            up.add_metric([name], 0.0 if p["state"] in ("unknown", "silent") else 1.0)
        yield up


_UE_COUNTERS = (("trials", "trials this UE took part in"), ("adaptations", "adaptations this UE triggered"),
                ("kept_flips", "this UE's trials whose candidate was kept"),
                ("reverted", "this UE's trials whose candidate was reverted"))


def _ue_series(ues: list[dict]):
    """Several UEs (`ues:`): each UE's own series, labelled by its id and instance and by its run
    as this view shows it (a restarted ue-agent is a new series: each only goes up). One UE: none,
    its numbers are the run's series above."""
    if len(ues) < 2:
        return
    labels = ["run", "ue", "instance"]
    counters = {key: CounterMetricFamily(f"ris_watch_ue_{key}", doc, labels=labels) for key, doc in _UE_COUNTERS}
    power = GaugeMetricFamily("ris_watch_ue_last_power_dbm", "each UE's last measured power", labels=labels)
    up = GaugeMetricFamily("ris_watch_ue_up", "1 if the UE is holding or adapting (0: silent or finished)",
                           labels=labels)
    rate = GaugeMetricFamily("ris_watch_ue_trials_per_second", "each UE's trial rate over the last seconds",
                             labels=labels)
    eta = GaugeMetricFamily("ris_watch_ue_eta_seconds", "each UE's estimated time to the end of its path or scan",
                            labels=labels)
    for u in ues:
        label = [u["run"], u["id"] or f"UE {u['instance']}", str(u["instance"])]
        for key, family in counters.items():
            family.add_metric(label, float(u[key]))
        if u["last_power_dbm"] is not None and math.isfinite(u["last_power_dbm"]):
            power.add_metric(label, float(u["last_power_dbm"]))
        up.add_metric(label, 1.0 if u["state"] in ("holding", "adapting") else 0.0)
        rate.add_metric(label, float(u["trials_per_s"]))
        if u["eta_s"] is not None:  # (as the run's: no series while it is not known)
            eta.add_metric(label, float(u["eta_s"]))
    yield from counters.values()
    yield power
    yield up
    yield rate
    yield eta


def metrics_registry(state_of, clock) -> CollectorRegistry:
    """What ``/metrics`` serves (``generate_latest`` of it): the state's numbers at each scrape."""
    registry = CollectorRegistry(auto_describe=False)
    registry.register(_Metrics(state_of, clock))
    return registry


def _host_name(header: str) -> str:
    """The host of a ``Host`` header (no port, no IPv6 brackets), lower case."""
    header = header.strip().lower()
    if header.startswith("["):
        return header[1:header.find("]")] if "]" in header else ""
    name = header.rpartition(":")[0] if header.count(":") == 1 else header
    return name.rstrip(".")


def _is_ip(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


def allowed_hosts(bind_host: str):
    """Whether a request's ``Host`` names this server, for a server bound at ``bind_host``.

    A DNS-rebinding page reaches us under its own name, so a name is accepted only where it is
    ours: the bound address itself, ``localhost`` when that is a loopback address, and for a
    wildcard bind (all interfaces) any address literal and this machine's names. The port is not
    compared: an SSH tunnel (``ssh -L 9000:127.0.0.1:8642``) brings the page under another one."""
    bound = bind_host.strip("[]").lower()
    names = {bound}
    wildcard = bound in ("", "0.0.0.0", "::")
    try:
        loopback = bound == "localhost" or ipaddress.ip_address(bound).is_loopback
    except ValueError:
        loopback = False
    if loopback or wildcard:
        names |= {"localhost", "127.0.0.1", "::1"} if loopback else {"localhost"}
    if wildcard:
        names |= {socket.gethostname().lower(), socket.getfqdn().lower()}

    def allowed(header: str | None) -> bool:
        name = _host_name(header or "")
        return name in names or (wildcard and _is_ip(name))

    return allowed


def build_app(state_of, layout_of, clock, generation_of=lambda: 1, *, host_allowed=None) -> web.Application:
    """The read-only web application. ``state_of()`` gives the current :class:`WatchState`,
    ``layout_of()`` its ``/api/layout``; a new ``generation_of()`` (another run) reloads the page.
    ``host_allowed(Host header)`` (:func:`allowed_hosts`) refuses a request for another name (403)."""

    @web.middleware
    async def guard(request, handler):
        if host_allowed is not None and not host_allowed(request.headers.get("Host")):
            raise web.HTTPForbidden(text="watch: this Host is not the address the view is served at",
                                    headers=_HEADERS)
        try:
            response = await handler(request)
        except web.HTTPException as exc:
            exc.headers.update(_HEADERS)
            raise
        response.headers.update(_HEADERS)
        return response

    registry = metrics_registry(state_of, clock)

    async def index(_request):
        return web.Response(body=(_STATIC / "index.html").read_bytes(), content_type="text/html")

    async def static(request):
        name = request.match_info["name"]
        suffix = name[name.rfind("."):] if "." in name else ""
        if "/" in name or name.startswith(".") or suffix not in _TYPES:
            raise web.HTTPNotFound()
        path = _STATIC / name
        if not path.is_file():
            raise web.HTTPNotFound()
        return web.Response(body=path.read_bytes(), content_type=_TYPES[suffix])

    async def layout(_request):
        return web.json_response(layout_of())

    async def state(request):
        try:
            since = int(request.query.get("since", "0"))
        except ValueError:
            raise web.HTTPBadRequest(text="since: expected an integer") from None
        return web.json_response(state_of().snapshot(clock(), max(since, 0)) | {"generation": generation_of()})

    async def metrics(_request):
        return web.Response(body=generate_latest(registry), headers={"Content-Type": "text/plain; version=0.0.4"})

    app = web.Application(middlewares=[guard])
    app.router.add_get("/", index)
    app.router.add_get("/static/{name}", static)
    app.router.add_get("/api/layout", layout)
    app.router.add_get("/api/state", state)
    app.router.add_get("/metrics", metrics)
    return app


def _peers(cfg: Mapping) -> dict[str, tuple[str, int]]:
    from ris_testbed.status import targets

    net = cfg["network"]
    peers = {n: (net[n]["host"], net[n]["port"]) for n in targets(dict(cfg)) if n in SOURCES}
    if cfg.get("ues") and "ue_agent" in peers:  # several UEs: the first's ue-agent is where ues[0] says
        peers["ue_agent"] = ue_addresses(cfg)[0]
    return peers


def _other_ues(cfg: Mapping) -> dict[int, tuple[str, int]]:
    """Several UEs (`ues:`): each UE's ue-agent beyond the first, by instance (its index in ``ues:``)."""
    return {i: addr for i, addr in enumerate(ue_addresses(cfg)) if i}


class _Live:
    """The live side: the monitor endpoint, what it knows, and the config file it follows.

    ``make demo`` writes its run config afresh, with new ports, for every run: a watch started on
    that file follows it (checked at every greeting), greeting the new daemons and starting a new view
    (the page reloads), so one watch serves demo after demo."""

    def __init__(self, cfg: Mapping, ep: UdpEndpoint) -> None:
        self.ep = ep
        self.generation = 0
        self.source = source_of(cfg)
        self._mtime = self._stat()
        self.monitor = (cfg["network"]["monitor"]["host"], cfg["network"]["monitor"]["port"])
        self.use(cfg)

    def _stat(self) -> int | None:
        try:
            return os.stat(self.source).st_mtime_ns if not self.source.startswith("<") else None
        except OSError:
            return None

    def use(self, cfg: Mapping) -> None:
        layout_from_config(cfg)  # a config whose layout cannot be built is refused before anything changes
        self.cfg = cfg
        self.generation += 1
        self.state = new_state(cfg)
        self.layout_doc = layout_document(cfg, mode="live") | {"generation": self.generation}
        self.peers = _peers(cfg)
        self.other_ues = _other_ues(cfg)
        # The daemons' Hello is answered (by the endpoint core) at their configured addresses: it
        # tells them our boot, which their telemetry must name. Nothing else is served.
        self.ep.serve(lambda request: None, {_ROLE[n]: a for n, a in self.peers.items()}
                      | {(Role.UE, i): a for i, a in self.other_ues.items()})

    def follow(self) -> None:
        mtime = self._stat()
        if mtime is None or mtime == self._mtime:
            return
        self._mtime = mtime
        from ris_core.config import load_config

        try:
            cfg = load_config(self.source)
            layout_from_config(cfg)
        except ConfigError as exc:
            log.warning("config_unusable", error=str(exc))
            return
        if (cfg["network"]["monitor"]["host"], cfg["network"]["monitor"]["port"]) != self.monitor:
            log.warning("monitor_moved", detail="network.monitor changed: restart watch to listen there")
        self.use(cfg)
        log.info("config_reloaded", source=self.source, generation=self.generation)

    def on_notification(self, ev) -> None:
        if type(ev.message) is Telemetry:
            # the sender's role (authenticated with the key) must be a configured daemon's, the
            # one the batch names as its source: one daemon cannot speak for another
            sender = next((n for n in self.peers if _ROLE[n] is ev.peer_role), "")
            self.state.apply(ev.message.json, asyncio.get_running_loop().time(), sender=sender, boot=ev.boot_id,
                             instance=ev.instance)

    async def ping(self) -> None:
        """Greet each daemon (one Hello in flight per daemon at most): every ``PING_S`` until it
        answers, since a daemon holds its telemetry until it has heard from us and a short scan
        must be greeted soon; then every ``PING_UP_S`` (a daemon that restarts holds its events
        until the next greeting). Fewer wake-ups on a machine the loop shares."""
        loop = asyncio.get_running_loop()
        in_flight: dict[str, asyncio.Future] = {}
        last_ok: dict[str, float] = {}
        generation = self.generation

        def answered(name, state, fut) -> None:
            ok = not fut.cancelled() and fut.exception() is None
            state.peer_answered(name, loop.time(), ok)
            if ok:
                last_ok[name] = loop.time()
            else:
                last_ok.pop(name, None)

        while True:
            self.follow()
            if generation != self.generation:  # new daemons: greet them at once
                generation = self.generation
                last_ok.clear()
            # every UE's ue-agent is greeted: each holds its telemetry until it has heard from us
            for name, addr in (self.peers | {f"ue_agent:{i}": a for i, a in self.other_ues.items()}).items():
                fut = in_flight.get(name)
                if fut is not None and not fut.done():
                    continue
                if name in last_ok and loop.time() - last_ok[name] < PING_UP_S:
                    continue
                try:
                    fut = self.ep.request(addr, Hello(), max_tries=3, timeout_s=2.0)
                except EndpointClosed:
                    return
                fut.add_done_callback(functools.partial(answered, name, self.state))
                in_flight[name] = fut
            await asyncio.sleep(PING_S)


async def serve_watch(cfg: Mapping, http: tuple[str, int], stop: asyncio.Event, *,
                      replay: WatchState | None = None, ready=None) -> int:
    """Run until ``stop`` is set. ``ready(url)`` is called once the page can be loaded."""
    loop = asyncio.get_running_loop()
    mode = "live" if replay is None else "replay"
    ep = pinger = live = None
    if replay is None:
        net = cfg["network"]
        if net["monitor"]["host"] is None:
            raise ConfigError(f"{source_of(cfg)}: network.monitor: not set, so the daemons send no telemetry; "
                              "add `monitor: {host: 127.0.0.1, port: 47814}` under network in the config "
                              "every daemon runs with")
        key = load_network_key(cfg)
        try:
            ep = await UdpEndpoint.create(net["monitor"]["host"], net["monitor"]["port"], Role.MONITOR, key=key,
                                          require_auth=net["require_auth"] and key is not None,
                                          receive_buffer_bytes=RECEIVE_BUFFER_BYTES)
        except OSError as exc:
            raise ConfigError(f"{source_of(cfg)}: network.monitor: cannot bind {net['monitor']['host']}:"
                              f"{net['monitor']['port']}: {exc.strerror or exc}") from None
        live = _Live(cfg, ep)
        ep.on_notification = live.on_notification
        pinger = asyncio.ensure_future(live.ping())
        app = build_app(lambda: live.state, lambda: live.layout_doc, loop.time, lambda: live.generation,
                        host_allowed=allowed_hosts(http[0]))
    else:
        doc = layout_document(cfg, mode=mode) | {"generation": 1}
        app = build_app(lambda: replay, lambda: doc, loop.time, lambda: 1, host_allowed=allowed_hosts(http[0]))
    runner = web.AppRunner(app, access_log=None, keepalive_timeout=HTTP_IDLE_S)
    await runner.setup()
    try:
        site = web.TCPSite(runner, http[0], http[1])
        try:
            await site.start()
        except OSError as exc:
            code = exc.errno if exc.errno in (errno.EADDRINUSE, errno.EADDRNOTAVAIL, errno.EACCES) else None
            raise ConfigError(f"--http: cannot listen on {http[0]}:{http[1]}: {exc.strerror or exc}"
                              + (" (is another watch running?)" if code == errno.EADDRINUSE else "")) from None
        addresses = runner.addresses  # the bound (host, port, ...): port 0 asks for any free one
        port = addresses[0][1] if addresses else http[1]
        host = http[0] if ":" not in http[0] else f"[{http[0]}]"
        url = f"http://{host}:{port}/"
        where = "" if ep is None else f", telemetry on udp {ep.local_address[0]}:{ep.local_address[1]}"
        print(f"watch: live view at {url} ({mode}{where}; Ctrl-C stops)", file=sys.stderr, flush=True)
        if ready is not None:
            ready(url)
        await stop.wait()
    finally:
        if pinger is not None:
            pinger.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await pinger
        if ep is not None:
            await ep.close()
        await runner.cleanup()
    return 0
