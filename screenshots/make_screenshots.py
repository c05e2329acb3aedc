"""Regenerate the debugger's screenshots: Rerun viewer on a merge recording, and the viser panel.

    .venv/bin/python screenshots/make_screenshots.py [--scenario scenarios/merge.json] [--ticks 60]

Needs mesa-vulkan-drivers (the native viewer renders headless on lavapipe) and, for the panel,
playwright + Debian's chromium. Writes screenshots/rerun_tick_*.png, rerun_denoising.png,
rerun_denoising_step.png, rerun_inspect.png, viser_panel.png and, with --real NAME=FILE.json (an imported
log, never committed), rerun_NAME.png; with --compare, only rerun_compare.png (compare mode, Table II's strategies).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "screenshots"
sys.path.insert(0, str(REPO))

import rerun as rr  # noqa: E402

from coplanner_viz import entities as E  # noqa: E402
from coplanner_viz.viewer import free_port, viewer_binary  # noqa: E402

MAX_SIZE = 1600  # [px] longest side of a PNG


def _cli(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "coplanner_viz", *args], cwd=REPO, check=True)


def _headless_viewer(rrd: Path, size: str = "1600x900"):
    port = free_port()
    proc = subprocess.Popen(
        [viewer_binary(), str(rrd), "--headless", "--bind", "127.0.0.1", "--port", str(port), "--window-size", size],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    t_end = time.monotonic() + 30
    while True:
        try:
            client = rr.experimental.ViewerClient.connect(url)
            client.get_state()
            return proc, client, url
        except Exception:
            if time.monotonic() > t_end or proc.poll() is not None:
                proc.kill()
                raise RuntimeError("the headless viewer did not start (is mesa-vulkan-drivers installed?)") from None
            time.sleep(0.5)


def _shot(client, path: Path, settle: float = 1.5) -> None:
    time.sleep(settle)
    path.write_bytes(client.take_screenshot(max_size=MAX_SIZE))
    print(f"wrote {path.relative_to(REPO)}")


def _frame(client, xy, tab: str | None = None) -> None:
    """Point every 2D view at the world points xy (M, 2) and optionally switch the Tabs to view ``tab``.

    A 2D view cannot follow the ego, so each screenshot edits the live blueprint (read, change, write).
    """
    from coplanner_viz.blueprint import bounds_ranges

    x, y = bounds_ranges(xy)
    bp = client.get_blueprint().blueprint
    names = {k.lstrip("/"): v["ViewBlueprint"].get("display_name") for k, v in bp.items() if "ViewBlueprint" in v}
    for v in bp.values():
        if "VisualBounds2D" in v:
            v["VisualBounds2D"]["range"] = {"x_range": x, "y_range": y}
        c = v.get("ContainerBlueprint", {})
        if tab and c.get("container_kind") == "Tabs":
            for item in c.get("contents", []):
                if names.get(item.lstrip("/")) == tab:  # a blueprint read back names them with or without "/"
                    c["active_tab"] = item
    client.set_blueprint(bp, of="recording")


def _mid_denoise_index(rrd: Path, tick: int) -> int:
    """The denoise_global index half-way through the full stage of the first tick >= tick that has one."""
    rows = []
    for chunk in rr.chunk.RrdReader(str(rrd)).stream().to_chunks():
        if chunk.entity_path == "/" + E.denoise_path("full", "x0"):
            rb = chunk.to_record_batch()
            rows += zip(rb.column(E.TL_TICK).to_pylist(), rb.column(E.TL_DENOISE_GLOBAL).to_pylist())
    ticks = sorted({t for t, _ in rows if t >= tick}) or sorted({t for t, _ in rows})
    g = sorted(g for t, g in rows if t == ticks[0])
    return g[len(g) // 2]


def rerun_screenshots(rrd: Path, ticks: list[int], denoise_tick: int, steps: int, scene) -> None:
    from coplanner_viz.app import focus_points

    proc, client, _ = _headless_viewer(rrd)
    try:
        time.sleep(6)  # let the start-up notifications fade
        for t in ticks:
            client.set_time(E.TL_TICK, sequence=t, play_state="paused")
            _frame(client, focus_points(scene, start_tick=t, window=70), tab="bird's-eye")
            _shot(client, OUT / f"rerun_tick_{t:03d}.png")
        # denoising as opened: the denoising tab on `tick` shows every step of that tick at once
        client.set_time(E.TL_TICK, sequence=denoise_tick, play_state="paused")
        _frame(client, focus_points(scene, start_tick=denoise_tick, window=40), tab="denoising")
        _shot(client, OUT / "rerun_denoising.png", settle=2.5)
        # ... and scrubbed on denoise_global, mid-way through that tick's full stage: the panels stay on it
        g = _mid_denoise_index(rrd, denoise_tick)
        client.set_time(E.TL_DENOISE_GLOBAL, sequence=g, play_state="paused")
        _shot(client, OUT / "rerun_denoising_step.png", settle=2.5)
    finally:
        proc.terminate()
        proc.wait(10)


def compare_screenshot(rrd: Path, split: str, scene_name: str, tick: int) -> None:
    """screenshots/rerun_compare.png: a --compare recording at ``tick``, every variant's view framed on the ego
    around that tick (the recording is `run --split SPLIT --scene NAME --compare ... --save REC.rrd`)."""
    from coplanner_viz.app import focus_points
    from coplanner_viz.episode import spec_from_split

    scene = spec_from_split(split, scene_name, "coplanner", "nr", {}).load_scene()
    proc, client, _ = _headless_viewer(rrd, "1800x900")
    try:
        time.sleep(6)  # let the start-up notifications fade
        client.set_time(E.TL_TICK, sequence=tick, play_state="paused")
        _frame(client, focus_points(scene, start_tick=max(0, tick - 10), window=35))
        _shot(client, OUT / "rerun_compare.png", settle=8.0)  # three views' worth of chunks to fill in
    finally:
        proc.terminate()
        proc.wait(10)


def real_screenshot(scenario: Path, name: str, tmp: Path, ticks: int, checkpoint: str | None) -> None:
    """CoPlanner on an imported real log (AV2, nuScenes): short agent labels, the default layout."""
    from coplanner_viz.app import focus_points
    from core.scenario import load_scene

    rrd = tmp / f"{name}.rrd"
    extra = ["--checkpoint", checkpoint] if checkpoint else []
    _cli("run", str(scenario), "--headless", "--ticks", str(ticks), "--save", str(rrd), *extra)
    proc, client, _ = _headless_viewer(rrd)
    try:
        time.sleep(6)
        t = ticks - 1
        client.set_time(E.TL_TICK, sequence=t, play_state="paused")
        _frame(client, focus_points(load_scene(scenario), start_tick=max(0, t - 20), window=40), tab="bird's-eye")
        _shot(client, OUT / f"rerun_{name}.png")
    finally:
        proc.terminate()
        proc.wait(10)


def inspect_screenshot(scenario: Path, tmp: Path) -> None:
    rrd = tmp / "inspect.rrd"
    _cli("inspect", str(scenario), "--headless", "--save", str(rrd))
    proc, client, _ = _headless_viewer(rrd)
    try:
        time.sleep(6)
        client.set_time(E.TL_FRAME, sequence=60, play_state="paused")
        _shot(client, OUT / "rerun_inspect.png")
    finally:
        proc.terminate()
        proc.wait(10)


def panel_screenshot(scenario: Path, tmp: Path, checkpoint: str | None) -> None:
    import viser
    from playwright.sync_api import sync_playwright

    from coplanner_viz.app import recording_factory
    from coplanner_viz.panel import Knobs, Panel, Session
    from core.scenario import load_scene

    scene = load_scene(scenario)
    session = Session(scene, Knobs(ticks=40, checkpoint=checkpoint), recording_factory(None, tmp / "panel.rrd"))
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    panel = Panel(
        server, session, scenarios=sorted(scenario.parent.glob("*.json")), load_scene=load_scene, current=scenario
    )
    for _ in range(10):
        panel.submit(panel.act, "step")
        panel.wait(120)
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(
                executable_path="/usr/bin/chromium",
                headless=True,
                args=["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--no-first-run"],
            )
            page = browser.new_page(viewport={"width": 1400, "height": 850})
            page.goto(f"http://127.0.0.1:{server.get_port()}", timeout=60_000)
            page.get_by_role("button", name="step one tick").wait_for(timeout=60_000)
            time.sleep(15)  # SwiftShader needs a while for the first frames
            try:  # close the "software WebGL" notice
                page.locator(".mantine-Notification-closeButton").first.click(timeout=2000)
                time.sleep(1)
            except Exception:
                pass
            page.screenshot(path=str(OUT / "viser_panel.png"))
            print("wrote screenshots/viser_panel.png")
            browser.close()
    finally:
        panel.close()
        session.close()
        server.stop()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", type=Path, default=REPO / "scenarios" / "merge.json")
    ap.add_argument("--ticks", type=int, default=60, help="closed-loop ticks to record")
    ap.add_argument("--steps", type=int, default=10, help="solver steps")
    ap.add_argument("--checkpoint", default=None, help="generator checkpoint folder (default: shipped)")
    ap.add_argument("--skip-panel", action="store_true")
    ap.add_argument("--rrd", type=Path, default=None, help="keep the merge recording here (reused when it exists)")
    ap.add_argument(
        "--real",
        nargs="*",
        default=[],
        metavar="NAME=SCENARIO.json",
        help="imported real logs to shoot as screenshots/rerun_NAME.png (import them into /tmp first: "
        "python -m coplanner_viz import av2 ../shared/data/av2/sensor_log_adcf7d18 -o /tmp/av2.json)",
    )
    ap.add_argument("--only-real", action="store_true", help="only the --real screenshots")
    ap.add_argument(
        "--compare",
        nargs=4,
        metavar=("REC.rrd", "SPLIT", "SCENE", "TICK"),
        help="only shoot screenshots/rerun_compare.png from a --compare recording of SPLIT's SCENE at TICK "
        "(docs/results/compare-strategies/: runs/compare-hard-3000003.rrd hard hesitant_crossing:3000003 44)",
    )
    args = ap.parse_args()
    os.environ.setdefault("XDG_CONFIG_HOME", tempfile.mkdtemp())
    subprocess.run([viewer_binary(), "analytics", "disable"], capture_output=True)
    if args.compare:
        rrd, split, name, tick = args.compare
        compare_screenshot(Path(rrd), split, name, int(tick))
        return 0
    from core.scenario import load_scene

    scene = load_scene(args.scenario)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for item in args.real:
            name, _, path = item.partition("=")
            real_screenshot(Path(path), name, tmp, 30, args.checkpoint)
        if args.only_real:
            return 0
        rrd = args.rrd or tmp / "merge.rrd"
        extra = ["--checkpoint", args.checkpoint] if args.checkpoint else []
        if not rrd.exists():
            ticks, steps = str(args.ticks), str(args.steps)
            _cli(str(args.scenario), "--headless", "--ticks", ticks, "--steps", steps, "--save", str(rrd), *extra)
        t = args.ticks
        rerun_screenshots(rrd, [min(5, t - 1), t // 3, (2 * t) // 3, t - 1], t // 3, args.steps, scene)
        inspect_screenshot(args.scenario, tmp)
        if not args.skip_panel:
            panel_screenshot(args.scenario, tmp, args.checkpoint)
    return 0


if __name__ == "__main__":
    sys.exit(main())
