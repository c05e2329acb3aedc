"""bench/collision_anatomy.py: the summary's figures on hand-made samples, and one real scene's rows."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

from collision_anatomy import anatomy, summary  # noqa: E402


def _row(seed, agent, ego, position, first_frame=-1, decider=False, errors=(np.nan, np.nan)):
    return {
        "seed": seed, "agent": agent, "ego": ego, "position": position,
        "collision": first_frame >= 0, "with_decider": decider, "first_frame": first_frame,
        "ego_error_m": errors[0], "agent_error_m": errors[1],
    }  # fmt: skip


def test_summary_counts_hand_made_samples():
    rows = [
        _row(1, "wait", "wait", 0.5, first_frame=59, decider=True, errors=(1.0, 2.0)),  # hit at 6.0 s, a blend
        _row(1, "wait", "cross", 0.9, first_frame=69, decider=True, errors=(3.0, 1.0)),  # hit at 7.0 s
        _row(2, "cross", "cross", 0.1),
        _row(2, "wait", "wait", 0.95),
        _row(3, None, "wait", None),  # the agent's outcome not classified: in neither group
    ]
    text = summary({"family": "pedestrian_crossing", "outcomes": ["cross", "wait"], "rows": rows})
    assert "5 samples of 3 scenes" in text
    assert "collision rate 40.0 % (2 samples)" in text
    assert "consistent (ego and agent show one outcome): 60.0 % of samples, collision rate 33.3 % (1)" in text
    assert "inconsistent: 20.0 % of samples, collision rate 100.0 % (1)" in text
    assert "with the deciding agent: 2 of 2; first overlap at 6.5 s median" in text
    assert "50 % of the colliding samples, 25 % of all" in text  # positions 0.5 and 0.9; of 4 known, one blend
    assert "ego 2.00 m, the other agent 1.50 m" in text and "larger in 50 %" in text
    assert "scenes with collisions: 1; most: 1 (2)" in text


def test_rows_of_one_real_scene():
    from core.generator import Generator

    torch.set_num_threads(1)
    res = anatomy(Generator.load(), "pedestrian_crossing", scenes=1, samples=4)
    rows = res["rows"]
    assert res["outcomes"] == ["cross", "wait"] and len(rows) == 4  # val seed 1000000: the pedestrian is generated
    for r in rows:
        assert r["ego"] in res["outcomes"] and r["agent"] in (*res["outcomes"], None)
        assert r["collision"] == (r["first_frame"] >= 0) and (r["with_decider"] <= r["collision"])
        assert r["position"] is None or np.isfinite(r["position"])
        assert 0 <= r["first_frame"] < 80 or r["first_frame"] == -1
    assert "4 samples of 1 scenes" in summary(res)
