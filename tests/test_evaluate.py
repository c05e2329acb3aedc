"""The model report: mode-coverage MAE / r, the references and the leak check on hand-made records; the CLI's files."""

from __future__ import annotations

import json
import math
from collections import defaultdict

import numpy as np
import pytest
import torch

from core.evaluate import _corr_logged, _summarise, markdown


def _recs():
    # p_true, share, logged outcome (1 = first outcome, None = log not classified)
    rows = [(0.2, 0.0, 0.0), (0.5, 0.9, 1.0), (0.8, 1.0, 1.0), (0.9, 0.7, None)]
    return [
        {"seed": 1000000 + i, "p_true": p, "share": s, "classified": 64, "logged_first": lg}
        for i, (p, s, lg) in enumerate(rows)
    ]


def test_corr_logged_uses_only_classified_logs():
    recs = _recs()
    # hand: share (0, 0.9, 1.0) vs logged (0, 1, 1): cov 0.6333 / sqrt(0.6067 * 0.6667) = 0.9958
    assert _corr_logged(recs, "share") == pytest.approx(0.9958, abs=1e-4)
    assert _corr_logged(recs, "share") == pytest.approx(np.corrcoef([0.0, 0.9, 1.0], [0, 1, 1])[0, 1])
    assert _corr_logged(recs, "p_true") == pytest.approx(np.corrcoef([0.2, 0.5, 0.8], [0, 1, 1])[0, 1])
    assert math.isnan(_corr_logged(recs[:2], "share"))  # fewer than 3 classified logs
    assert math.isnan(_corr_logged([{**r, "logged_first": None} for r in recs], "share"))


def test_summary_rows_and_leak_table():
    acc = {"regular": defaultdict(list, {"collision": [0.0, 0.5], "offroad": [0.25, 0.25]})}
    modes = {"regular": defaultdict(list, {"cut_in": _recs()})}
    rep = _summarise(acc, modes, [False, False], samples=64, seed=0)
    row = rep["strategies"]["regular"]
    assert row["collision"] == pytest.approx(0.25) and row["offroad"] == pytest.approx(0.25)
    cov = row["mode_coverage"]["cut_in"]
    assert cov["scenes"] == 4
    assert cov["mae"] == pytest.approx((0.2 + 0.4 + 0.2 + 0.2) / 4)
    assert cov["corr"] == pytest.approx(np.corrcoef([0.0, 0.9, 1.0, 0.7], [0.2, 0.5, 0.8, 0.9])[0, 1])
    assert cov["corr_logged"] == pytest.approx(0.9958, abs=1e-4)
    per_scene = row["mode_coverage_scenes"]["cut_in"]  # one row per scored decision, in evaluation order
    assert [r["seed"] for r in per_scene] == [1000000, 1000001, 1000002, 1000003]
    assert per_scene[1] == {"seed": 1000001, "p_true": 0.5, "share": 0.9, "classified": 64, "logged_first": 1.0}
    ref = rep["reference"]
    assert ref["blind_50_50"]["cut_in"]["mae"] == pytest.approx((0.3 + 0.0 + 0.3 + 0.4) / 4)
    assert ref["true_probability"]["cut_in"]["corr_logged"] == pytest.approx(
        0.8660, abs=1e-4
    )  # 0.3 / sqrt(0.18 * 0.6667)
    assert 0.0 < ref["sampling_floor"]["cut_in"]["mae"] < 0.1  # 64 binomial draws: ~0.04
    rep["logged_future_collision"] = 0.0
    text = markdown(rep)
    assert "leak check" in text and "| true probability | 0.87 |" in text and "| model regular | 1.00 |" in text
    # calibration by bin of p: [0, 0.3) holds 0.2 -> 0.0; [0.3, 0.7) 0.5 -> 0.9; [0.7, 1] 0.8 -> 1.0, 0.9 -> 0.7
    assert "| cut_in | -0.200 (n=1) | +0.400 (n=1) | +0.000 (n=2) |" in text
    assert "per family" not in text  # no per-family rates given: no table


def test_per_family_rates_add_up_to_the_strategy_rate():
    """Collision and off-road per family are the means over each family's scenes, so their scene-weighted
    mean is the strategy's rate; the markdown table shows them in percent."""
    acc = {"regular": defaultdict(list, {"collision": [0.0, 0.5, 0.25], "offroad": [0.0, 0.0, 0.75]})}
    by_family = {"regular": {"cut_in": {"collision": [0.0, 0.5], "offroad": [0.0, 0.0]},
                             "merge": {"collision": [0.25], "offroad": [0.75]}}}  # fmt: skip
    modes = {"regular": defaultdict(list, {"cut_in": _recs()})}
    rep = _summarise(acc, modes, [False] * 3, samples=64, seed=0, by_family=by_family)
    row = rep["strategies"]["regular"]
    fam = row["per_family"]
    assert fam == {"cut_in": {"scenes": 2, "collision": 0.25, "offroad": 0.0},
                   "merge": {"scenes": 1, "collision": 0.25, "offroad": 0.75}}  # fmt: skip
    for key in ("collision", "offroad"):
        weighted = sum(f["scenes"] * f[key] for f in fam.values()) / sum(f["scenes"] for f in fam.values())
        assert weighted == pytest.approx(row[key])
    rep["logged_future_collision"] = 0.0
    text = markdown(rep)
    assert "| regular | 25.0 / 0.0 % (n=2) | 25.0 / 75.0 % (n=1) |" in text


def test_unscored_decisions_say_why():
    """A decision whose agent is not generated is not scored; the report says whether the agent was
    beyond the feature radius (narrow_passing val seed 1000000: the oncoming car is ~126 m away at the
    start frame) or observed but not among the generated agents."""
    from types import SimpleNamespace

    from core.datatypes import StateIndex
    from core.evaluate import _unscored_decision
    from core.families import generate_scene
    from core.features import FeatureConfig, build_features
    from core.observation import ego_states_from_log, observation_from_log

    for family, seed, expected in (("narrow_passing", 1_000_000, "beyond_radius"), ("merge", 1_000_000, None)):
        sc = generate_scene(family, seed)
        f = sc.start_frame
        feats = build_features(observation_from_log(sc, f), FeatureConfig())
        ego_xy = ego_states_from_log(sc)[f, [StateIndex.X, StateIndex.Y]]
        assert _unscored_decision(sc, feats, f, ego_xy, 100.0) == expected, family
        # the same decision with the agent left out of the generated set: observed, not generated
        hidden = SimpleNamespace(
            gen_ids=[[i for i in feats.gen_ids[0] if i != sc.metadata["decisions"][0]["agent_id"]]]
        )
        assert _unscored_decision(sc, hidden, f, ego_xy, 1e4) == "not_generated"
        assert _unscored_decision(sc, hidden, f, ego_xy, 1.0) == "beyond_radius"

    acc = {"regular": defaultdict(list, {"collision": [0.0], "offroad": [0.0]})}
    modes = {"regular": defaultdict(list, {"cut_in": _recs()})}
    rep = _summarise(acc, modes, [False], samples=64, seed=0)
    rep["logged_future_collision"] = 0.0
    rep["unscored_decisions"] = {
        "cut_in": {"decisions": 4, "beyond_radius": 0, "not_generated": 0},
        "narrow_passing": {"decisions": 50, "beyond_radius": 40, "not_generated": 2},
    }
    text = markdown(rep)
    assert "narrow_passing 42 of 50 (40 beyond the feature radius)" in text and "cut_in 0 of" not in text


def test_evaluate_model_writes_json_and_markdown_beside_it(tmp_path):
    """--out without a suffix gets .json (it used to be written without one), the table goes beside it."""
    from coplanner_viz.cli_evaluate import main

    torch.set_num_threads(1)
    report = main(["--scenes", "1", "--samples", "4", "--steps", "2", "--no-two-stage", "--out", str(tmp_path / "r")])
    saved = json.loads((tmp_path / "r.json").read_text())
    assert saved["scenes"] == 1 and saved["samples_per_scene"] == 4 and set(saved["strategies"]) == {"regular"}
    assert saved["strategies"]["regular"]["ego_minADE"] == pytest.approx(report["strategies"]["regular"]["ego_minADE"])
    assert (tmp_path / "r.md").read_text().startswith("| strategy | ego minADE")
    (fam,) = saved["strategies"]["regular"]["per_family"].values()  # one scene, one family: the scene's rates
    assert fam["scenes"] == 1 and fam["collision"] == pytest.approx(saved["strategies"]["regular"]["collision"])
    assert saved["outcome_vote"] == "peak" and "furthest apart" in (tmp_path / "r.md").read_text()
    assert not (tmp_path / "r").exists()
    assert saved["sampler"] == "dpmpp_2m" and saved["steps"] == 2
    # the ancestral sampler of Algorithm 1 on the same scene and seed: recorded, named, other samples
    anc = main(["--scenes", "1", "--samples", "4", "--steps", "2", "--no-two-stage", "--sampler", "ancestral",
                "--out", str(tmp_path / "a")])  # fmt: skip
    assert anc["sampler"] == "ancestral" and (tmp_path / "a.md").read_text().startswith("sampler: ancestral, 2 steps")
    assert anc["strategies"]["regular"]["ego_minADE"] != pytest.approx(report["strategies"]["regular"]["ego_minADE"])


def test_mode_shares_read_each_sample_at_the_peak_separation_frame():
    """Three lead_brake samples of the deciding agent: the log's brake, a brake 2 s later (same observation,
    the decision time is hidden) and the keep outcome. The peak rule counts 2 of 3 as "brake", the earlier
    median rule 1 of 3; the logged future is a brake under both."""
    from types import SimpleNamespace

    from core.evaluate import _mode_shares
    from core.families import _build, generate_scene

    sc = generate_scene("lead_brake", 0, outcome="brake")
    d = sc.metadata["decisions"][0]
    S, att = sc.start_frame, sc.metadata["attempt"]
    later = _build(
        "lead_brake", 0, att, 171, "brake", {"decision_delay_s": sc.metadata["params"]["decision_delay_s"] + 2}
    )[0]
    keep = _build("lead_brake", 0, att, 171, "keep", None)[0]
    ids = [d["agent_id"]]
    poses = np.zeros((3, 1, 80, 3))
    for i, s in enumerate((sc, later, keep)):
        poses[i, 0, :, :2] = s.agents[s.agent_index[d["agent_id"]]].track.xy[S + 1 : S + 81]
    feats = SimpleNamespace(gen_ids=[ids])
    (peak,) = _mode_shares(sc, feats, poses, S, poses[0])
    (median,) = _mode_shares(sc, feats, poses, S, poses[0], vote="median")
    assert peak["share"] == pytest.approx(2 / 3) and median["share"] == pytest.approx(1 / 3)
    assert peak["classified"] == median["classified"] == 3
    assert peak["logged_first"] == median["logged_first"] == 1.0
    assert peak["p_true"] == d["probability"]["brake"]


def test_evaluation_items_of_some_families_keep_the_splits_seeds_and_order():
    from core.evaluate import evaluation_items, parse_families
    from core.families import FAMILIES, split_items

    assert parse_families(None) is None
    assert parse_families(" unprotected_left, merge ,merge") == ("unprotected_left", "merge")
    every = split_items("val", 80)
    assert evaluation_items("val", 80) == every
    some = evaluation_items("val", 7, ("unprotected_left", "merge"))
    assert [f for f, _ in some] == [f for f, _ in every if f in ("merge", "unprotected_left")][:7]
    assert some == [it for it in every if it[0] in ("merge", "unprotected_left")][:7]
    one = evaluation_items("val", 25, ("narrow_passing",))
    assert len(one) == 25 and {f for f, _ in one} == {"narrow_passing"} and len({s for _, s in one}) == 25
    assert one[:13] == [it for it in split_items("val") if it[0] == "narrow_passing"]  # the benchmark's 13 first
    assert len(FAMILIES) == 8


def test_first_overlap_frames_hand_made():
    """The ego box (centre 1 m ahead of the rear axle) against each generated agent's box, per sample:
    the first overlapping frame, -1 where none, and nothing for an agent outside the generated mask."""
    from types import SimpleNamespace

    from core.evaluate import _collisions, first_overlap_frames

    scene = SimpleNamespace(ego_spec=SimpleNamespace(length=5.0, width=2.0, rear_axle_to_center=1.0))
    feats = SimpleNamespace(gen_sizes=torch.tensor([[[5.0, 2.0], [2.0, 2.0], [2.0, 2.0]]]))
    poses = np.zeros((2, 3, 5, 3))  # (S, A, T, [x, y, heading]); the ego sits at the origin facing +x
    poses[:, 1, :, 0] = 10.0
    poses[0, 1, 3:, 0] = 4.2  # box 3.2..5.2 against the ego's -1.5..3.5 (it would miss a box at the axle)
    poses[:, 2, :, 0] = 0.0  # on top of the ego in every frame, but not generated
    gen_mask = np.array([True, True, False])
    first = first_overlap_frames(poses, feats, gen_mask, scene)
    assert first.tolist() == [[-1, 3, -1], [-1, -1, -1]]
    assert _collisions(poses, feats, gen_mask, scene).tolist() == [True, False]
    valid = np.ones((3, 5), bool)
    valid[1, 3] = False  # the agent's box is absent at frame 3: the overlap starts at 4
    assert first_overlap_frames(poses, feats, gen_mask, scene, valid)[0, 1] == 4
