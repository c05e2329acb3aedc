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
