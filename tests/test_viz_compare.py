"""Compare mode (coplanner_viz.compare): variants of one knob in lockstep in one recording, and its diff panel."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from coplanner_viz import entities as E
from coplanner_viz.compare import DIFF, SERIES_SHIFT, diff_markdown, parse_compare
from coplanner_viz.errors import UserError
from coplanner_viz.panel import Knobs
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
    res = subprocess.run([*cmd, "--save", str(out)], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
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
