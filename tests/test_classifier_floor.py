"""bench/classifier_floor.py: which fields are hidden at the start frame, and the floor it reports."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

from classifier_floor import floor, hidden_fields, realisation, same_observation  # noqa: E402

from core.families import generate_scene, split_items  # noqa: E402


def test_lead_brake_hides_the_brake_time_and_strength_but_not_the_lead_or_the_road():
    scenes = [generate_scene("lead_brake", s) for s in (0, 1)]
    hidden = hidden_fields("lead_brake", scenes, "start")
    assert {"decision_delay_s", "brake_decel"} <= set(hidden)
    assert not {"v_lead", "gap_s", "history_accel", "lane_width", "bg_seed", "n_adjacent"} & set(hidden)
    sc = scenes[0]
    S = sc.start_frame
    later = realisation("lead_brake", sc, "brake", {"decision_delay_s": 3.0})
    assert same_observation(sc, later, S)  # the brake time cannot be seen at the start frame ...
    assert not same_observation(sc, later, S + 40)  # ... 4 s in, it has braked (or the log has)
    closer = realisation("lead_brake", sc, "brake", {"gap_s": sc.metadata["params"]["gap_s"] + 0.3})
    assert not same_observation(sc, closer, S)


def test_the_floor_is_the_median_rules_bias_on_early_brakes_and_nothing_on_cut_in():
    """val lead_brake scenes whose log brakes within 1 s (1000009-1000011): the median rule calls most later
    brakes "keep", so even a perfect model scores ~0.17 there; the peak rule reads them as brakes."""
    lb = floor("lead_brake", [("lead_brake", s) for s in (1_000_009, 1_000_010, 1_000_011)], draws=6, where="start")
    assert lb["scenes"] == 3 and lb["kept"] == 1.0
    assert {"decision_delay_s", "brake_decel", "brake_to"} <= set(lb["hidden"])
    mae_peak, bias_peak, n = lb["peak"]
    mae_median, bias_median, _ = lb["median"]
    assert n == 3 and mae_median > 0.1 and bias_median == pytest.approx(-mae_median)  # always too few brakes
    assert mae_peak < 0.03
    ci = floor("cut_in", split_items("val", 8 * 3), draws=4, where="start")
    assert ci["scenes"] == 3 and ci["peak"][0] == pytest.approx(0.0) and ci["median"][0] == pytest.approx(0.0)
