"""One real-browser test of the viser panel: Playwright drives Debian's chromium (skipped without them)."""

from __future__ import annotations

import shutil
import time

import pytest
import viser

from coplanner_viz.app import recording_factory
from coplanner_viz.panel import Knobs, Panel, Session
from coplanner_viz.viewer import free_port
from core.scenario import load_scene, save_scene
from tests.test_viz_logging import small_scene

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


def _playwright():
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright is not installed (pip install playwright)")
    if not shutil.which(CHROMIUM):
        pytest.skip(f"{CHROMIUM} not found (apt-get install chromium)")
    return sync_playwright


def test_panel_in_a_browser_steps_the_simulation(tmp_path):
    sync_playwright = _playwright()
    save_scene(small_scene("straight"), tmp_path / "straight.json")
    session = Session(
        load_scene(tmp_path / "straight.json"),
        Knobs(planner="idm", ticks=5),
        recording_factory(None, tmp_path / "b.rrd"),
    )
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    panel = Panel(server, session, scenarios=[tmp_path / "straight.json"], load_scene=load_scene)
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1200, "height": 800})
            page.goto(f"http://127.0.0.1:{server.get_port()}", timeout=60_000)
            button = page.get_by_role("button", name="step one tick")
            button.wait_for(timeout=60_000)
            assert page.get_by_role("slider").count() >= 5  # K, N, t_b, steps, seed
            button.click()
            t_end = time.monotonic() + 30
            while session.sim.tick < 1 and time.monotonic() < t_end:
                time.sleep(0.1)
            assert session.sim.tick == 1
            page.get_by_text("tick 1 / 5").wait_for(timeout=30_000)
            browser.close()
    finally:
        panel.close()
        session.close()
        server.stop()


def _varint(b: bytes, i: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        c = b[i]
        i += 1
        value |= (c & 0x7F) << shift
        shift += 7
        if c < 0x80:
            return value, i


def _fields(b: bytes) -> list[tuple[int, object]]:
    """One level of a protobuf message: (field number, varint or bytes) pairs."""
    out, i = [], 0
    while i < len(b):
        key, i = _varint(b, i)
        kind = key & 7
        if kind == 0:
            value, i = _varint(b, i)
        elif kind == 2:
            n, i = _varint(b, i)
            value, i = b[i : i + n], i + n
        else:  # fixed64 / fixed32
            n = 8 if kind == 1 else 4
            value, i = b[i : i + n], i + n
        out.append((key >> 3, value))
    return out


def _tick_state(state: bytes) -> tuple[int | None, int | None]:
    """(end of the ``tick`` timeline, the time cursor on it) of the web viewer's encoded GetStateResponse
    (viewer control API: recordings = 3; Recording.timelines = 2 {name = 1 {1}, range = 3 {start = 1, end = 2}},
    Recording.current_time = 3 {timeline = 1 {name = 1}, time = 3 {1}}); None where not there yet."""
    end = at = None
    for f, rec in _fields(state):
        for g, item in _fields(rec) if f == 3 else ():
            d = dict(_fields(item)) if g in (2, 3) else {}
            if d and dict(_fields(d.get(1, b""))).get(1) == b"tick":
                if g == 2:
                    end = dict(_fields(d.get(3, b""))).get(2, 0)
                else:
                    at = dict(_fields(d.get(3, b""))).get(1, 0)
    return end, at


def test_web_viewer_link_at_a_tick(tmp_path, monkeypatch):
    """What `url_at` prints for the web viewer opens the recording in chromium; and the `#when=tick@N` link it
    printed before does not move the web viewer's cursor (Rerun 0.41 opens at the end), which is why the web
    line names the tick to set instead. If the second check fails, Rerun honours #when now: link it again."""
    from urllib.parse import quote

    from coplanner_viz.app import run_headless
    from coplanner_viz.viewer import start_viewer, url_at

    sync_playwright = _playwright()
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg"))
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "xdg"))
    rrd = tmp_path / "run.rrd"
    ticks, _ = run_headless(small_scene("straight"), Knobs(planner="idm", ticks=30), rrd, denoise=False)
    assert ticks == 30
    viewer = start_viewer("127.0.0.1", free_port(), free_port(), web=True, files=(str(rrd),))
    line = url_at(viewer, "tick", 7)
    assert line.startswith(viewer.url + " ") and "set tick 7 in the time panel" in line
    old_link = viewer.url.split("?url=")[0] + "?url=" + quote(f"{viewer.grpc_url}#when=tick@7", safe="")
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)

            def cursor(url: str) -> int:
                page = browser.new_page(viewport={"width": 1200, "height": 700})
                page.goto(url, timeout=60_000)
                t_end = time.monotonic() + 150  # wasm start + SwiftShader on a busy 2-core machine
                seen = []
                while time.monotonic() < t_end:
                    state = bytes(
                        page.evaluate("() => window._handle ? Array.from(window._handle.viewer_state()) : []")
                    )
                    end, at = _tick_state(state)
                    seen.append(at if end == ticks else None)  # every tick has arrived
                    if len(seen) >= 4 and seen[-1] is not None and len(set(seen[-4:])) == 1:  # and it stays there
                        page.close()
                        return seen[-1]
                    time.sleep(1.0)
                pytest.fail(f"the web viewer did not load {url} within 150 s")

            assert cursor(line.split(" ")[0]) == 30  # the printed address: the recording, at its end
            assert cursor(old_link) == 30, "the web viewer honours #when= now: print that link again"
            browser.close()
    finally:
        viewer.stop()
