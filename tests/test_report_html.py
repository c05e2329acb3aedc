"""The benchmark's HTML report (coplanner_viz.report_html): its content, and a real browser using its filter."""

from __future__ import annotations

from pathlib import Path

from coplanner_viz.report_html import BINS, histogram_svg, render, write_html
from tests.test_viz_browser import CHROMIUM, CHROMIUM_ARGS, _playwright

METRIC_NAMES = ("no_ego_at_fault_collisions", "time_to_collision_within_bound", "drivable_area_compliance")


def _episode(planner: str, item: str, score: float, mode: str = "nr") -> dict:
    return {
        "planner": planner,
        "mode": mode,
        "item": item,
        "scenario": item.replace(":", "-"),
        "score": score,
        "metrics": {m: (1.0 if score > 0.5 else 0.0) for m in METRIC_NAMES}
        | {"ego_progress_along_expert_route": score},
    }


RESULTS = [
    _episode("idm", "merge:1000000", 0.9),
    _episode("coplanner", "merge:1000000", 0.95),
    _episode("idm", "merge:1000008", 0.4),
    _episode("coplanner", "merge:1000008", 0.8),
    _episode("idm", "signalised_intersection:1000007", 0.7),
    _episode("coplanner", "signalised_intersection:1000007", 0.0),
    {"planner": "coplanner", "mode": "nr", "item": "cut_in:1000002", "error": "RuntimeError: boom"},
]


def test_histogram_counts_every_value_once():
    svg = histogram_svg([0.0, 0.05, 0.5, 1.0, 1.0])
    assert svg.count("<rect") == BINS
    titles = [t.split(": ")[1] for t in svg.split("<title>")[1:]]
    assert [int(t.split("<")[0]) for t in titles] == [2, 0, 0, 0, 0, 1, 0, 0, 0, 2]
    assert "mean 0.51" in svg


def test_page_lists_scenes_worst_first_with_their_command(tmp_path):
    page = render(RESULTS, tmp_path, ["idm", "coplanner"], ["nr"], {"split": "val", "wall_s": 60})
    rows = page.split("<tr class='scene'")[1:]
    assert len(rows) == 3
    worst = [float(r.split("data-worst='")[1].split("'")[0]) for r in rows]
    assert worst == sorted(worst) == [0.0, 0.4, 0.9]
    cmd = f"python -m coplanner_viz run {tmp_path / 'episodes' / 'coplanner__nr__signalised_intersection-1000007.json'}"
    assert cmd in rows[0]
    assert "RuntimeError: boom" in page and "<script" in page and "http" not in page.split("<body>")[1]  # offline


def test_report_in_a_browser_filters_by_family(tmp_path):
    sync_playwright = _playwright()
    path = write_html(RESULTS, tmp_path, ["idm", "coplanner"], ["nr"], {"split": "val", "wall_s": 60})
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1400, "height": 900})
        page.goto(Path(path).as_uri())
        rows = page.locator("#scenes tbody tr.scene")
        assert rows.count() == 3 and page.locator("#shown").inner_text() == "3 of 3 scenes"
        assert page.locator("svg.hist").count() == 2 * 6  # 2 planners x (CLS + 5 metrics)
        page.select_option("#family", "merge")
        assert page.locator("#shown").inner_text() == "2 of 3 scenes"
        visible = [rows.nth(i).is_visible() for i in range(3)]
        assert visible == [False, True, True]  # the signalised intersection (worst) is filtered out
        assert "merge-1000008" in rows.nth(1).inner_text()
        page.screenshot(path=str(tmp_path / "report.png"), full_page=True)
        browser.close()
