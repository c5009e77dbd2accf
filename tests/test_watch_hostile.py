"""The live view treats telemetry and HTTP clients as hostile (issue 25): a malformed batch is
dropped and counted, a daemon cannot speak for another, the page is served only under its own
name with a strict Content-Security-Policy, and a slow client holds a socket for a bounded time.
(The page's side, markup shown as text in a real browser: tests/test_watch_browser.py.)"""

import http.client
import json
import select
import socket
import time
import urllib.parse

import pytest
from prometheus_client.parser import text_string_to_metric_families

from ris_core.net.protocol import Role
from ris_core.net.telemetry import TelemetryBatcher
from ris_testbed.procs import run_config
from ris_testbed.watch.server import CSP, HTTP_IDLE_S, allowed_hosts
from ris_testbed.watch.state import WatchState
from watch_harness import Watch, monitored_config, posing_as, wait_for


def _batch(source: str, state: dict, events=(), t: float = 100.0) -> dict:
    b = TelemetryBatcher(source)
    for ev in events:
        b.add(list(ev))
    (msg,) = b.flush(t, state)
    return msg.json


def _metrics(watch) -> dict[str, float]:
    return {s.name: s.value for f in text_string_to_metric_families(watch.get("metrics").decode())
            for s in f.samples if set(s.labels) <= {"run"}}  # the run's series and the watch's own


@pytest.fixture
def watched(tmp_path):
    """A live watch on a config no daemon runs: (watch, config path)."""
    path = run_config(monitored_config(points=(3, 4)), tmp_path / "run.yaml")
    with Watch("--config", str(path), log=tmp_path / "watch.log") as watch:
        yield watch, path


def test_state_drops_and_counts_a_batch_with_values_out_of_the_schema():
    st = WatchState(4, 6)
    good = {"phase": "ready", "counters": {"retransmissions": 3, "drops": 1}}
    assert st.apply(_batch("emulator", good), 1.0)
    for bad in ("1e309", [1], -1, 1.5, True, None):
        assert not st.apply(_batch("emulator", {"phase": "ready", "counters": {"retransmissions": bad}}), 1.0)
    for key, bad in (("step", "x" * 65), ("step", "a\nb"), ("trials", "7"), ("threshold_dbm", "-60"),
                     ("shown", "01z2"), ("position_m", [0.0, "1", 2.0])):
        assert not st.apply(_batch("ue_agent", {key: bad}), 1.0), (key, bad)
    assert not st.apply(_batch("ue_agent", {}, [["trial", 0, 1, "G1_1", 2, -60.0, -61.0]]), 1.0)  # worse: 2
    c = st.counters()
    assert c["telemetry_unreadable"] == 13 and c["retransmissions"] == 3 and c["drops"] == 1
    json.dumps(st.snapshot(2.0), allow_nan=False)  # what /api/state sends: still serialisable
    # the sender's role must be the daemon the batch names (the server passes it)
    assert not st.apply(_batch("ue_agent", {"step": "moving"}), 1.0, sender="emulator")
    assert not st.apply(_batch("emulator", {"phase": "ready"}), 1.0, sender="")  # a role not served
    assert st.counters()["telemetry_refused"] == 2 and st.step == "unknown"
    assert st.apply(_batch("ue_agent", {"step": "moving"}), 1.0, sender="ue_agent") and st.step == "moving"


async def test_a_malformed_batch_is_dropped_and_counted_and_the_api_keeps_answering(watched):
    watch, path = watched
    async with posing_as(path, "emulator") as send:
        for bad in ("1e309", [1]):
            send(_batch("emulator", {"phase": "ready", "counters": {"retransmissions": bad}}))
        wait_for(lambda: watch.state()["counters"]["telemetry_unreadable"] == 2, "the two bad batches counted")
        metrics = _metrics(watch)  # /metrics answers (it raised, HTTP 500, before)
        assert metrics["ris_watch_telemetry_unreadable_total"] == 2 and metrics["ris_watch_retransmissions_total"] == 0
        send(_batch("emulator", {"phase": "ready", "counters": {"retransmissions": 5}}))
        st = wait_for(lambda: (s := watch.state())["counters"]["retransmissions"] == 5 and s, "the good batch")
    assert st["peers"]["emulator"]["state"] == "ready" and st["counters"]["telemetry_batches"] == 1


async def test_telemetry_from_a_role_not_served_or_naming_another_daemon_is_refused(watched):
    watch, path = watched
    # the case: a datagram with the key, header role TOOL, claiming to be the emulator; a
    # TOOL may not send Telemetry at all (protocol SENDERS): the watch's endpoint drops it unseen
    async with posing_as(path, "emulator", role=Role.TOOL) as send:
        send(_batch("emulator", {"phase": "owned"}))
    async with posing_as(path, "emulator") as send:  # the emulator speaking for the UE
        send(_batch("ue_agent", {"step": "owned"}))
        wait_for(lambda: watch.state()["counters"]["telemetry_refused"] == 1, "the emulator's UE batch refused")
        send(_batch("emulator", {"phase": "ready"}))  # and its own is taken
        st = wait_for(lambda: (s := watch.state())["counters"]["telemetry_batches"] == 1 and s, "its own batch")
    assert st["step"] == "unknown" and st["peers"]["emulator"]["state"] == "ready"
    assert st["peers"]["ue_agent"]["state"] != "owned"
    assert _metrics(watch)["ris_watch_telemetry_refused_total"] == 1  # the TOOL's never reached the state


def _get(url: str, path: str, host: str | None) -> http.client.HTTPResponse:
    u = urllib.parse.urlsplit(url)
    conn = http.client.HTTPConnection(u.hostname, u.port, timeout=10)
    conn.putrequest("GET", path, skip_host=host is not None)
    if host is not None:
        conn.putheader("Host", host)
    conn.endheaders()
    response = conn.getresponse()
    response.read()
    conn.close()
    return response


def test_the_page_is_served_only_under_its_own_name_with_a_strict_policy(watched):
    watch, _ = watched
    port = urllib.parse.urlsplit(watch.url).port
    for host in ("evil.example", f"evil.example:{port}", f"127.0.0.1.evil.example:{port}", f"10.0.0.1:{port}"):
        for path in ("/", "/api/state", "/metrics", "/static/app.js"):
            r = _get(watch.url, path, host)
            assert r.status == 403, (host, path)  # a DNS-rebinding page reaches us under its own name
    for host in (None, f"127.0.0.1:{port}", f"localhost:{port}", "LOCALHOST:9000"):  # 9000: an SSH tunnel
        r = _get(watch.url, "/", host)
        assert r.status == 200, host
        policy = r.getheader("Content-Security-Policy")
        assert policy == CSP and "default-src 'self'" in policy and "unsafe" not in policy
        assert r.getheader("X-Content-Type-Options") == "nosniff"
    missing = _get(watch.url, "/static/nope.js", None)
    assert missing.status == 404 and missing.getheader("Content-Security-Policy") == CSP


def test_allowed_hosts_by_bound_address():
    loop = allowed_hosts("127.0.0.1")
    assert loop("localhost:1") and loop("127.0.0.1") and loop("[::1]:80") and not loop("example.org")
    lan = allowed_hosts("192.168.1.20")
    assert lan("192.168.1.20:8642") and not lan("localhost:8642") and not lan("192.168.1.21")
    assert not lan(None) and not lan("192.168.1.20.nip.io")
    six = allowed_hosts("::1")
    assert six("[::1]:8642") and six("localhost") and not six("[::2]:8642")
    anywhere = allowed_hosts("0.0.0.0")
    assert anywhere("10.1.2.3:8642") and anywhere(socket.gethostname()) and not anywhere("evil.example")


def test_slow_clients_are_closed_within_the_idle_bound(watched):
    watch, _ = watched
    u = urllib.parse.urlsplit(watch.url)
    n = 100
    socks = []
    for _ in range(n):
        s = socket.create_connection((u.hostname, u.port), timeout=10)
        s.sendall(b"GET /api/state HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ")  # half a header, then nothing
        socks.append(s)
    opened = time.monotonic()
    deadline = opened + HTTP_IDLE_S + 3.0  # aiohttp's timer, plus a loaded machine's slack
    open_ = {s.fileno(): s for s in socks}
    closed_at = []
    while open_ and time.monotonic() < deadline:
        ready, _, _ = select.select(list(open_), [], [], max(0.0, deadline - time.monotonic()))
        for fd in ready:
            try:
                data = open_[fd].recv(4096)
            except ConnectionResetError:
                data = b""
            if not data:  # closed by the server (it sends nothing for a request it never got)
                closed_at.append(time.monotonic() - opened)
                open_.pop(fd).close()
    still = len(open_)
    for s in open_.values():
        s.close()
    assert still == 0, f"{still} of {n} half-sent requests still open after {deadline - opened:.1f} s"
    print(f"{n} slow clients closed after {min(closed_at):.2f} to {max(closed_at):.2f} s (bound {HTTP_IDLE_S} s)")
    assert max(closed_at) >= HTTP_IDLE_S - 1.0  # the idle bound, not something that closes them at once
    assert json.loads(watch.get("api/state"))["mode"] == "live"  # and it serves the next client
