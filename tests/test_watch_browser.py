"""The live view in a real browser: headless Chromium (Debian's `chromium`) driven by Playwright.

Locally, without Chromium or Playwright, these tests skip and say how to install them; in CI
(CI=true) they are required: a missing browser fails them (.ci/run installs it).

The screenshot of the live view goes into the test's tmp directory, so a test run leaves the
repository as it was; with ``RIS_TESTBED_SCREENSHOTS=DIR`` (relative to the repository, e.g.
``docs/figures``) it is written there as ``live-view.png`` (docs/watch.md: refreshing the README's).
"""

import contextlib
import json
import os
import shutil
import time
from pathlib import Path

import pytest

from watch_harness import Watch, live_scan, monitored_config, wait_for

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = os.environ.get("RIS_TESTBED_CHROMIUM", "/usr/bin/chromium")
SCREENSHOTS_ENV = "RIS_TESTBED_SCREENSHOTS"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def _screenshot_path(tmp_path: Path, name: str = "live-view.png") -> Path:
    """Where a screenshot goes: the test's tmp dir, or ``$RIS_TESTBED_SCREENSHOTS`` when set."""
    where = os.environ.get(SCREENSHOTS_ENV)
    folder = (ROOT / where) if where else tmp_path
    folder.mkdir(parents=True, exist_ok=True)
    return folder / name


def _require_browser():
    missing = []
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        missing.append("pip install playwright")
    if not (os.path.exists(CHROMIUM) or shutil.which("chromium")):
        missing.append("apt-get install chromium")
    if missing:
        why = f"the browser tests need Chromium and Playwright for Python: {' and '.join(missing)}"
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail(f"required in CI: {why}")
        pytest.skip(why)
    return CHROMIUM if os.path.exists(CHROMIUM) else shutil.which("chromium")


@pytest.fixture(scope="module")
def _browser():
    """One headless Chromium for the module's tests (a launch is a second or two of CPU); each test
    gets a context of its own (browser_page), so no test sees another's pages, storage or cookies."""
    executable = _require_browser()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=executable, headless=True, args=ARGS)
        try:
            yield browser
        finally:
            browser.close()


@pytest.fixture
def browser_page(_browser):
    # a fresh context per test: no state from the tests before it
    context = _browser.new_context(viewport={"width": 1280, "height": 900})
    try:
        yield context.new_page()
    finally:
        context.close()


# The page runs under its Content-Security-Policy (no eval): a condition waited for is given as a
# function ("() => ..."), which Playwright calls, not as an expression it would eval in the page.


def _page_states(page) -> list[int]:
    return page.eval_on_selector_all("#ris [data-element]", "els => els.map(e => Number(e.dataset.state))")


def _wait_states(page, states: list[int]) -> None:
    """Until the page shows exactly ``states`` (it redraws /api/state a few times a second)."""
    page.wait_for_function("want => JSON.stringify([...document.querySelectorAll('#ris [data-element]')]"
                           ".map(e => Number(e.dataset.state))) === JSON.stringify(want)", arg=states, timeout=30_000)
    assert _page_states(page) == states


def _wait_positions(page, watch, out: Path, n: int) -> None:
    """Until the page shows ``n / n`` positions after the run (a loaded machine may take a while to
    drain the telemetry and poll); if it never does, what the page, /api/state and the run say."""
    try:
        page.wait_for_function(f"() => document.querySelector('#c-positions').textContent === '{n} / {n}'",
                               timeout=60_000)
    except Exception:
        st = watch.state()
        rows = sum(1 for _ in open(out / "results.csv")) - 1
        updates = page.get_attribute("body", "data-updates")
        raise AssertionError(f"page {page.text_content('#c-positions')!r} after {updates} updates; /api/state "
                             f"{st['positions_recorded']} recorded, run {st['run']['status']}, counters "
                             f"{st['counters']}; results.csv {rows} rows") from None


def _settled_state(watch, out: Path) -> dict:
    """/api/state once the last batches of the run have reached the watch: the ue-agent's last
    (the run finished: its final place and counts) and the controller's (idle, showing what it
    keeps). Each daemon sends on its own timer, and a state read before them holds an earlier
    place or the last trial's configuration, which the page then draws over as it polls on."""
    kept = json.loads((out / "kept.json").read_text())["kept"] if (out / "kept.json").exists() else None
    try:
        return wait_for(lambda: (st := watch.state())["run"]["status"] == "finished"
                        and (kept is None or st["element_states"] == kept)
                        and st["peers"]["controller"]["state"] == "idle" and st, "the run's last batches", 30)
    except AssertionError:
        st = watch.state()
        unlike = "?" if kept is None else sum(a != b for a, b in zip(st["element_states"], kept))
        raise AssertionError(f"the watch shows the run {st['run']['status']!r}, controller "
                             f"{st['peers']['controller']['state']!r} and {unlike} element(s) unlike "
                             f"kept.json's, 30 s after the run") from None


def _positions(page) -> int:
    return int(page.get_attribute("#c-positions", "data-value"))


def test_live_view_follows_a_running_scan_in_chromium_and_replays_it(tmp_path, browser_page):
    page = browser_page
    # Several seconds of scan to watch, paced by the emulated sounder (1 ms a reading, 5 readings a
    # measurement: ~1700 measurements, >= 8 s) rather than by the number of positions: a scan that
    # lasts as long on any machine, for a quarter of the trials (the daemons' CPU) of the
    # 280-position scan this test once ran.
    n = 70
    cfg = monitored_config(points=(7, 10), emulator={"measurement_time_s": 0.001})
    with live_scan(tmp_path, cfg) as (watch, daemons, out):
        page.goto(watch.url)
        page.wait_for_selector("body[data-elements='127']", timeout=20_000)
        assert page.locator("#ris [data-element]").count() == 127  # one shape per element of the layout
        ids = page.eval_on_selector_all("#ris [data-element]", "els => els.map(e => Number(e.dataset.element))")
        assert ids == json.loads(watch.get("api/layout"))["element_ids"]
        page.wait_for_function("() => Number(document.querySelector('#c-positions').dataset.value) > 0", timeout=30_000)
        # while it scans: the page redraws again and again, and the position count and the power
        # plot advance with it (how often per second is the bench's to measure, not a test's)
        pos0, pts0 = _positions(page), int(page.get_attribute("#power", "data-samples"))
        upd0, t0 = int(page.get_attribute("body", "data-updates")), time.monotonic()
        page.wait_for_function(
            "([u, p, s]) => Number(document.body.dataset.updates) >= u + 10"
            " && Number(document.querySelector('#c-positions').dataset.value) > p"
            " && Number(document.querySelector('#power').dataset.samples) > s",
            arg=[upd0, pos0, pts0], timeout=60_000)
        upd1, t1 = int(page.get_attribute("body", "data-updates")), time.monotonic()
        pos1 = _positions(page)
        assert daemons.procs["ue_agent"].poll() is None, "the scan ended before the page was followed"
        print(f"page updates per second: {(upd1 - upd0) / (t1 - t0):.1f}")
        assert page.locator("#power circle.kept, #power circle.reverted").count() > 0
        assert page.locator("#map rect.cell:not(.empty)").count() >= pos1 - 1
        # one state per element, in the alphabet; the subgroup under trial outlined (screenshot then)
        states = _page_states(page)
        assert len(states) == 127 and set(states) <= {0, 1}
        # each state named by its reflection coefficient (the config's alphabet: 1.25 at 0 deg, then 0)
        assert page.text_content("#legend [data-state='0']") == "\u0393 = 1.25 \u2220 0\u00b0"
        assert page.text_content("#legend [data-state='1']") == "\u0393 = 0.00 \u2220 0\u00b0"
        # paused, the power plot holds its samples while they keep arriving; resumed, it follows again
        page.click("#hold")
        held_end, got = int(page.get_attribute("#power", "data-end")), int(page.get_attribute("#power", "data-samples"))
        page.wait_for_function("n => Number(document.querySelector('#power').dataset.samples) > n", arg=got + 5,
                               timeout=20_000)
        assert int(page.get_attribute("#power", "data-end")) == held_end and page.text_content("#hold") == "resume"
        page.click("#hold")
        page.wait_for_function("n => Number(document.querySelector('#power').dataset.end) > n", arg=held_end,
                               timeout=20_000)
        try:
            # held still on a frame with a subgroup under trial (it changes ten times a second)
            page.wait_for_function("() => document.querySelector('#ris .element.trial') && (window.__watch.paused = true)",
                                   timeout=10_000)
        except Exception:
            pass  # no adaptation in sight: the screenshot shows the kept configuration
        shot = _screenshot_path(tmp_path)
        page.screenshot(path=str(shot), full_page=True)
        assert shot.stat().st_size > 10_000
        page.evaluate("window.__watch.paused = false")
        assert daemons.wait("ue_agent", 180) == 0
        # scan over, controller idle: the page shows exactly /api/state's element states
        _wait_positions(page, watch, out, n)
        final = _settled_state(watch, out)
        _wait_states(page, final["element_states"])
        assert final["element_states"] == json.loads((out / "kept.json").read_text())["kept"]
        # a normal end: finished, not a silent UE; no rate; the run named in the header
        page.wait_for_function("() => document.querySelector('#mode').textContent === 'finished'", timeout=30_000)
        # past the time a daemon not heard from is shown silent, and the page redrawn since
        from ris_testbed.watch.state import PEER_SILENT_S
        wait_for(lambda: watch.state()["peers"]["ue_agent"]["age_s"] > PEER_SILENT_S, "the exited ue-agent unheard", 30)
        seen = int(page.get_attribute("body", "data-updates"))
        page.wait_for_function("n => Number(document.body.dataset.updates) >= n", arg=seen + 2, timeout=30_000)
        assert page.text_content("#peers td[data-peer='ue_agent']") == "finished"
        assert page.text_content("#c-rate") == "0.0" and page.text_content("#c-eta") == "finished"
        header = page.text_content("#run")
        assert str(out) in header and "algorithm1" in header and final["run"]["run_hash"][:12] in header
        # the map as `plot` draws it: x to the right, y up
        cells = page.eval_on_selector_all("#map rect.cell", "els => els.map(e => [Number(e.getAttribute('x')), "
                                          "Number(e.getAttribute('y'))])")
        positions = json.loads(watch.get("api/layout"))["positions_m"]
        right, top = max(range(n), key=lambda i: positions[i][0]), max(range(n), key=lambda i: positions[i][1])
        assert cells[right][0] == max(c[0] for c in cells) and cells[top][1] == min(c[1] for c in cells)
        assert "x (cm)" in page.text_content("#map") and "y (cm)" in page.text_content("#map")
    # the same page replays the finished run directory, showing its last state
    with Watch(str(out), log=tmp_path / "replay.log") as replay:
        page.goto(replay.url)
        page.wait_for_function("() => Number(document.body.dataset.updates) >= 3", timeout=20_000)
        assert page.text_content("#mode") == "replay"
        assert page.text_content("#c-positions") == f"{n} / {n}"
        assert _page_states(page) == final["element_states"]
        assert page.locator("#map rect.cell:not(.empty)").count() == n
        assert int(page.get_attribute("#power", "data-points")) > 0
        # the replay's time slider: halfway back, the map shows what was recorded by then
        page.wait_for_function("() => document.querySelector('#scroll').max === document.querySelector('#power')"
                               ".dataset.samples", timeout=20_000)
        total = int(page.get_attribute("#scroll", "max"))
        assert total == final["trials"] + n  # the whole run reached the page: every trial, every position
        page.fill("#scroll", str(total // 2))
        page.wait_for_function("() => document.querySelector('#map rect.cell.empty') !== null", timeout=30_000)
        halfway = page.locator("#map rect.cell:not(.empty)").count()
        assert 0 < halfway < n and int(page.get_attribute("#power", "data-end")) == total // 2
        page.fill("#scroll", str(total))
        page.wait_for_function("() => document.querySelector('#map rect.cell.empty') === null", timeout=30_000)


def test_view_draws_a_rectangular_board_with_four_states(tmp_path, browser_page):
    page = browser_page
    cfg = monitored_config(points=(3, 4))
    cfg["scenario"]["ris"]["layout"] = "rectangular-8x8"
    cfg["scenario"]["ris"]["alphabet"] = [{"amplitude": 1.0, "phase_deg": p} for p in (0.0, 90.0, 180.0, 270.0)]
    with live_scan(tmp_path, cfg) as (watch, daemons, out):
        page.goto(watch.url)
        page.wait_for_selector("body[data-elements='64']", timeout=20_000)
        assert page.locator("#ris rect[data-element]").count() == 64  # squares on a rectangular lattice
        assert daemons.wait("ue_agent", 120) == 0
        _wait_positions(page, watch, out, 12)
        states = _settled_state(watch, out)["element_states"]
        _wait_states(page, states)
        assert len(set(states)) > 2
        colours = page.eval_on_selector_all("#ris [data-element]", "els => els.map(e => e.style.fill)")
        assert len(set(colours)) == len(set(states))  # one colour per state


def _ue_xy(page) -> tuple[float, float] | None:
    x, y = page.get_attribute("#map .ue", "data-x-m"), page.get_attribute("#map .ue", "data-y-m")
    return None if x is None or y is None else (float(x), float(y))


def test_view_shows_the_ue_moving_along_its_path_in_a_continuous_scan(tmp_path, browser_page):
    from watch_harness import moving_config

    page = browser_page
    cfg = moving_config()  # 4.5 s of scan on the wall clock
    with live_scan(tmp_path, cfg, threshold=-50.0) as (watch, daemons, out):
        page.goto(watch.url)
        page.wait_for_selector("#map polyline.path", timeout=20_000)
        page.wait_for_function("() => document.querySelector('#map .ue').dataset.xM !== undefined", timeout=30_000)
        first, track = _ue_xy(page), []
        t0 = page.text_content("#c-scantime")
        while daemons.procs["ue_agent"].poll() is None and len(track) < 15:
            page.wait_for_timeout(100)
            track.append(_ue_xy(page))
        assert len(set(track)) >= 4, f"the UE marker did not move: {first} then {set(track)}"
        assert page.is_visible("#map .ue") and page.is_visible("#r-scantime")
        assert page.text_content("#l-positions") == "hold tick" and page.text_content("#c-scantime") != t0
        assert int(page.get_attribute("#power", "data-samples")) > 0
        with contextlib.suppress(Exception):  # held still on a frame with an adaptation in progress
            page.wait_for_function("() => document.querySelector('#ris .element.trial') && (window.__watch.paused = true)",
                                   timeout=3_000)
        page.screenshot(path=str(_screenshot_path(tmp_path, "live-view-continuous.png")), full_page=True)
        page.evaluate("window.__watch.paused = false")
        assert daemons.wait("ue_agent", 120) == 0
        final = _settled_state(watch, out)
        page.wait_for_function("([x, y]) => { const ue = document.querySelector('#map .ue');"
                               " return Number(ue.dataset.xM) === x && Number(ue.dataset.yM) === y; }",
                               arg=[round(final["ue_x_m"], 4), round(final["ue_y_m"], 4)], timeout=30_000)
        assert _ue_xy(page) == (round(final["ue_x_m"], 4), round(final["ue_y_m"], 4))
        # every cell of the path got a power as the UE passed
        assert page.locator("#map rect.cell:not(.empty)").count() == final["positions_recorded"] > 0
        # the page polls the state: the marker can be at the path's end a poll before the last
        # samples are counted, so the count is waited for (a deadline, not a duration), then checked
        page.wait_for_function("(n) => Number(document.querySelector('#c-samples').dataset.value) === n",
                               arg=final["samples_recorded"], timeout=30_000)
        assert int(page.get_attribute("#c-samples", "data-value")) == final["samples_recorded"] > 0
    with Watch(str(out), log=tmp_path / "replay.log") as replay:
        page.goto(replay.url)
        page.wait_for_function("() => Number(document.body.dataset.updates) >= 3", timeout=20_000)
        assert page.text_content("#mode") == "replay" and page.text_content("#c-eta") == "finished"
        assert _ue_xy(page) == (round(final["ue_x_m"], 4), round(final["ue_y_m"], 4))
        assert page.locator("#map rect.cell:not(.empty)").count() == final["positions_recorded"]


def test_markup_in_telemetry_shows_as_text_and_runs_nothing(tmp_path, browser_page):
    """Issue 25: a daemon's state string was put into innerHTML and its script ran. Every value the
    page shows is text: the markup appears as typed, no element is made of it, no script runs, and
    the page itself breaks no rule of its Content-Security-Policy."""
    from ris_testbed.procs import run_config
    from watch_harness import sending, wait_for

    page = browser_page
    violations, errors = [], []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error"
            and not m.location.get("url", "").endswith("/favicon.ico") else None)  # the browser asks; none served
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    injected = '<img src=x onerror="window.__xss=1"><b id="bold">b</b>'
    path = run_config(monitored_config(points=(3, 4)), tmp_path / "run.yaml")
    with Watch("--config", str(path), log=tmp_path / "watch.log") as watch:
        page.add_init_script("document.addEventListener('securitypolicyviolation', "
                             "e => (window.__csp = window.__csp || []).push(e.violatedDirective))")
        page.goto(watch.url)
        page.wait_for_selector("body[data-elements='127']", timeout=20_000)
        ue_state = {"step": "moving", "out_dir": injected, "algorithm": injected[:40], "run_hash": "ab" * 32}
        with sending(path, "emulator", {"step": injected, "phase": injected}), sending(path, "ue_agent", ue_state):
            cell = "#peers td[data-peer='emulator']"
            wait_for(lambda: watch.state()["peers"]["emulator"]["state"] == injected, "the API to carry it as data")
            wait_for(lambda: watch.state()["run"]["out_dir"] == injected, "the run's identity to carry it as data")
            # the page has drawn /api/state a few times since it carried the value
            seen = int(page.get_attribute("body", "data-updates"))
            page.wait_for_function("n => Number(document.body.dataset.updates) >= n", arg=seen + 3, timeout=20_000)
            page.wait_for_timeout(300)  # an image that fails to load fires onerror within a frame or two
            assert page.evaluate("window.__xss") is None, "the telemetry's script ran"
            assert page.text_content(cell) == injected  # shown as typed
            assert page.locator("#peers img, #peers b, #bold").count() == 0  # no element made of it
            page.wait_for_function("s => document.querySelector('#run').textContent.includes(s)", arg=injected,
                                   timeout=20_000)
            assert page.locator("header img, header b").count() == 0  # the run's identity: text too
        violations = page.evaluate("window.__csp || []")
    assert violations == [] and errors == [], (violations, errors)


def test_several_ues_each_with_its_marker_trace_and_row_labelled_as_text(tmp_path, browser_page):
    """Issue 30: two UEs of `ues:` (each posing at its own address, with its own instance) are drawn
    apart: a marker per UE labelled with its id, one power trace per UE, a row per UE with its state."""
    from ris_core.config import load_config, ue_addresses
    from ris_testbed.procs import free_udp_ports, run_config
    from watch_harness import moving_config, sending

    page = browser_page
    cfg = moving_config()
    cfg["ues"] = [{"id": '<b id="bold">agv1</b>', "port": p} if i == 0 else {"id": "agv2", "port": p}
                  for i, p in enumerate(free_udp_ports(2))]
    path = run_config(cfg, tmp_path / "run.yaml")
    first, second = ue_addresses(load_config(str(path)))

    def samples(power_dbm: float, x0_m: float, y_m: float):
        return lambda k: [["sample", k, 0.1 * k, x0_m + 0.001 * k, y_m, "hold", 0, power_dbm, None]]

    base = {"scan_mode": "continuous", "positions_total": 45, "path_duration_s": 4.5}
    with Watch("--config", str(path), log=tmp_path / "watch.log") as watch, \
            sending(path, "ue_agent", base | {"step": "moving", "ue_id": cfg["ues"][0]["id"], "trials": 3,
                                              "kept_flips": 2, "reverted": 1},
                    address=first, events=samples(-60.0, 0.6, 0.2)), \
            sending(path, "ue_agent", base | {"step": "trial", "ue_id": "agv2", "trials": 5, "kept_flips": 1,
                                              "reverted": 4, "ue_x_m": 0.7, "ue_y_m": 0.25},
                    address=second, instance=1, events=samples(-75.0, 0.7, 0.25)):
        page.goto(watch.url)
        page.wait_for_selector("#ues tr[data-ue='1']", timeout=20_000)
        page.wait_for_function("() => document.querySelector('#power polyline.ue-trace[data-ue=\"1\"]') !== null",
                               timeout=20_000)
        assert page.is_visible("#ues-panel")
        assert page.text_content("#ues tr[data-ue='0'] th") == '<b id="bold">agv1</b>'  # its id, as typed
        assert page.text_content("#ues tr[data-ue='1'] th") == "agv2"
        assert page.text_content("#ues tr[data-ue='1'] td:nth-of-type(1)") == "adapting"
        assert page.text_content("#ues tr[data-ue='1'] td:nth-of-type(2)") == "5"
        assert page.text_content("#ues tr[data-ue='0'] td:nth-of-type(2)") == "3"  # never the other's
        # each UE's progress: scan time of its path, trials/s, and an ETA once its scan time advanced
        line = "#ues tr[data-ue-progress='1']"
        page.wait_for_function("sel => / s$/.test(document.querySelector(sel).textContent)", arg=f"{line} .eta",
                               timeout=20_000)
        done = page.text_content(f"{line} .done")
        assert done.endswith("/4.5 s") and float(done.split("/")[0]) > 0, done
        assert page.text_content(f"{line} .rate") == "0.0"  # its trials stay 5
        labels = page.eval_on_selector_all("#map text.ue-label", "els => els.map(e => e.textContent)")
        assert sorted(labels) == sorted(['<b id="bold">agv1</b>', "agv2"])
        assert page.locator("#bold, #map b, #ues b").count() == 0  # no element made of the id
        mark = "#map g.ue-mark[data-ue='1']"
        page.wait_for_function(f"() => Number(document.querySelector(\"{mark}\").dataset.yM) === 0.25", timeout=30_000)
        assert page.is_visible(mark) and page.is_visible("#map .ue[data-ue='0']")
        assert watch.state()["counters"]["telemetry_stale"] == 0
        page.screenshot(path=str(_screenshot_path(tmp_path, "live-view-multi-ue.png")), full_page=True)
    # the same page replays a simulated run of three UEs: each UE's row, finished at its path's end
    from test_watch_multi_ue import _simulated

    out, sim = _simulated(tmp_path)
    with Watch(str(out), log=tmp_path / "replay.log") as replay:
        page.goto(replay.url)
        page.wait_for_selector("#ues tr[data-ue='2']", timeout=20_000)
        for i, ue in enumerate(sim["ues"]):
            assert page.text_content(f"#ues tr[data-ue='{i}'] th") == ue["id"]
            assert page.text_content(f"#ues tr[data-ue='{i}'] td:nth-of-type(1)") == "finished"
            assert page.text_content(f"#ues tr[data-ue-progress='{i}'] .eta") == "finished"
        for i in (1, 2):
            assert page.is_visible(f"#map g.ue-mark[data-ue='{i}']")
            page.wait_for_function(f"() => document.querySelector('#power polyline.ue-trace[data-ue=\"{i}\"]') !== null",
                                   timeout=20_000)
        # the time slider back to halfway along the shortest path (each UE's adaptations outlast
        # its path, where it holds still): every UE's marker where its last sample by then put it
        from ris_core.model.ues import ue_specs
        from test_watch_multi_ue import _own_rows

        marks = {0: "#map .ue[data-ue='0']", 1: "#map g.ue-mark[data-ue='1']", 2: "#map g.ue-mark[data-ue='2']"}

        def where(i):
            return page.evaluate("sel => [Number(document.querySelector(sel).dataset.xM), "
                                 "Number(document.querySelector(sel).dataset.yM)]", marks[i])

        page.wait_for_function("() => document.querySelector('#scroll').max === document.querySelector('#power')"
                               ".dataset.samples", timeout=20_000)
        at_end = {i: where(i) for i in marks}
        total = int(page.get_attribute("#scroll", "max"))
        half_s = min(s["trajectory"].duration_s for s in ue_specs(sim)) / 2
        back = page.evaluate("t => window.__watch.power.findIndex(p => p.x > t)", half_s)
        assert 0 < back < total
        page.fill("#scroll", str(back))
        page.wait_for_function("n => Number(document.querySelector('#power').dataset.end) === n", arg=back,
                               timeout=20_000)
        t = page.evaluate("() => window.__watch.power[window.__watch.end - 1].x")
        for i, ue in enumerate(sim["ues"]):
            rows = [r for r in _own_rows(out / "timeline.csv", ue["id"]) if round(float(r["t_s"]), 4) <= t]
            want = [round(float(rows[-1]["x_m"]), 4), round(float(rows[-1]["y_m"]), 4)]
            page.wait_for_function("([sel, x, y]) => Number(document.querySelector(sel).dataset.xM) === x"
                                   " && Number(document.querySelector(sel).dataset.yM) === y",
                                   arg=[marks[i], *want], timeout=20_000)
            assert where(i) == want != at_end[i], ue["id"]  # (each UE moves along its path)
        page.fill("#scroll", str(total))  # back at the end: where the run left each UE
        for i in marks:
            page.wait_for_function("([sel, x, y]) => Number(document.querySelector(sel).dataset.xM) === x"
                                   " && Number(document.querySelector(sel).dataset.yM) === y",
                                   arg=[marks[i], *at_end[i]], timeout=20_000)
