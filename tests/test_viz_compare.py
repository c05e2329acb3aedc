"""Compare mode (coplanner_viz.compare): variants of one knob in lockstep in one recording, and its diff panel."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from coplanner_viz import entities as E
from coplanner_viz.compare import DIFF, SERIES_SHIFT, diff_markdown, parse_compare, summary_markdown
from coplanner_viz.errors import UserError
from coplanner_viz.panel import Knobs
from core.metrics import MetricsResult
from tests.test_viz_logging import REPO, checkpoint, read_rrd  # noqa: F401


def test_parse_compare_types_the_values_and_rejects_bad_ones():
    assert parse_compare("strategy=pivot,direct", Knobs()) == ("strategy", ["pivot", "direct"])
    assert parse_compare("K=2,3,4", Knobs()) == ("K", [2, 3, 4])
    assert parse_compare("tb=3,4.5", Knobs()) == ("tb", [3.0, 4.5])
    assert parse_compare("continuity=on,off", Knobs()) == ("continuity", [True, False])
    for bad, why in [
        ("strategy=pivot", "two or three"),
        ("K=1,2,3,4", "two or three"),
        ("nosuch=1,2", "unknown knob"),
        ("K=two,three", "not a valid value"),
        ("K=2,2", "must differ"),
    ]:
        with pytest.raises(UserError, match=why):
            parse_compare(bad, Knobs())


def test_diff_table_shows_the_shift_and_the_other_anchor():
    line = np.stack([np.linspace(0, 10, 5), np.zeros(5)], 1)
    a = {"traj": line, "brake": False, "anchor": 0, "branch": 1, "total": 0.9, "ttc": 1.0}
    b = {"traj": line + [0, 2.0], "brake": True, "anchor": 2, "branch": 0, "total": 0.5, "ttc": 0.0}
    text, shifts = diff_markdown(7, ["strategy=pivot", "strategy=direct"], [a, b])
    assert shifts == [0.0, 2.0]
    rows = [r for r in text.splitlines() if r.startswith("| strategy=")]
    assert rows[0].startswith("| strategy=pivot | 0 | 1 | 0.00 / 0.00 | 0.90 | 1.00 | no |")
    assert rows[1].startswith("| strategy=direct | 2 * | 0 | 2.00 / 2.00 | 0.50 | 0.00 | **yes** |")
    assert "ttc" in text.split("\n")[2] and "comfort" not in text.split("\n")[2]


def test_compare_runs_the_variants_in_lockstep(tmp_path, checkpoint):  # noqa: F811
    out = tmp_path / "cmp.rrd"
    cmd = [sys.executable, "-m", "coplanner_viz", "run", "scenarios/merge.json", "--compare", "strategy=pivot,direct"]
    cmd += ["--K", "2", "--N", "2", "--steps", "2", "--ticks", "3", "--checkpoint", checkpoint, "--headless"]
    summary = tmp_path / "cmp.md"
    res = subprocess.run(
        [*cmd, "--save", str(out), "--summary", str(summary)], cwd=REPO, capture_output=True, text=True, timeout=300
    )
    assert res.returncode == 0, res.stderr
    md = summary.read_text()
    assert md.startswith("# Compare strategy=pivot,direct on merge\n") and "Aggregated over 3 ticks" in md
    assert [ln.split(" | ")[0] for ln in md.splitlines() if ln[:4] in ("| 0 ", "| 1 ", "| 2 ")] == ["| 0", "| 1", "| 2"]
    assert "| strategy=pivot | " in md and "| 0.00 / 0.00 | " in md  # variant 0 never differs from itself
    assert [ln.split(":")[0] for ln in res.stdout.splitlines()[:2]] == ["strategy=pivot", "strategy=direct"]
    r = read_rrd(out)
    for i in (0, 1):  # each variant's world under its own root, on the shared tick timeline
        assert sorted(r.at(f"v{i}/{E.EGO_BOX}", "LineStrips2D:strips")) == [0, 1, 2]
        assert sorted(r.at(f"v{i}/{E.PLAN}", "LineStrips2D:strips")) == [0, 1, 2]
    configs = [str(r.at(f"v{i}/{E.SCORES_TABLE}", "TextDocument:text")[0]) for i in (0, 1)]
    assert "**strategy** pivot" in configs[0] and "**strategy** direct" in configs[1]
    diff = r.at(DIFF, "TextDocument:text")
    assert sorted(diff) == [0, 1, 2] and "strategy=direct" in str(diff[1])
    assert all(v == 0.0 for v in r.at(f"{SERIES_SHIFT}/v0", "Scalars:scalars").values() for v in np.ravel(v))
    assert (
        "/" + E.denoise_path("full", "x0") not in r.entities and f"/v0/{E.denoise_path('full', 'x0')}" not in r.entities
    )


def test_summary_counts_the_ticks_where_the_choices_differ():
    """Three ticks, two variants, hand-made: the aggregated counts, the mean shift and the per-tick rows."""
    base = {"brake": False, "total": 0.9, "ttc": 1.0, "comfort": 1.0}
    ticks = [
        (0, [{**base, "anchor": 0, "branch": 1}, {**base, "anchor": 0, "branch": 1}], [0.0, 0.0]),
        (1, [{**base, "anchor": 0, "branch": 1}, {**base, "anchor": 0, "branch": 2}], [0.0, 1.0]),
        (2, [{**base, "anchor": 1, "branch": 0}, {**base, "anchor": 2, "branch": 0, "ttc": 0.0}], [0.0, 2.0]),
        (3, [{**base, "anchor": 1, "branch": 0}, {"brake": True}], [0.0, 5.0]),
    ]
    fail = {"drivable_area_compliance": {"first_violation_frame": 3}}
    results = [MetricsResult({}, 0.95, {}), MetricsResult({}, 0.5, fail)]
    md = summary_markdown(["# title"], ["strategy=pivot", "strategy=direct"], ticks, results)
    rows = md.splitlines()
    assert rows[0] == "# title" and "## Aggregated over 4 ticks" in rows
    assert "| strategy=pivot | 0.9500 | none | 0 / 4 | 0 / 4 | 0.00 / 0.00 | 0 |" in rows
    # ticks 2 and 3 choose another anchor (a brake has none), ticks 1-3 another plan; shift (0 + 1 + 2 + 5) / 4
    assert "| strategy=direct | 0.5000 | tick 3: off the drivable area | 2 / 4 | 3 / 4 | 2.00 / 5.00 | 1 |" in rows
    assert "Ticks where the variants' chosen anchors differ: **2 / 4**; chosen (anchor, branch): **3 / 4**." in rows
    assert "| tick | pivot | direct | shift direct | differing |" in rows
    assert "| 0 | 0 (1) | 0 (1) | 0.00 | - |" in rows
    assert "| 2 | 1 (0) | 2 (0) | 2.00 | ttc 1.00 / 0.00 |" in rows
    assert "| 3 | 1 (0) | brake | 5.00 | - |" in rows  # a brake has no sub-scores to differ in


def test_summary_needs_compare():
    cmd = [sys.executable, "-m", "coplanner_viz", "run", "scenarios/merge.json", "--headless", "--summary", "x.md"]
    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and res.stderr.strip() == (
        "error: --summary: goes with --compare (the summary of what differs between the variants)"
    )
