"""Procedural families: determinism, metadata, calibrated decisions, outcome classification, expert validity."""

from __future__ import annotations

from dataclasses import replace
from functools import cache

import numpy as np
import pytest

from core.datatypes import DT, AgentType, LightState, Track
from core.families import (
    FAMILIES,
    MODULES,
    check_expert,
    classify_outcome,
    generate_scene,
    interactivity,
    outcome_position,
    split_items,
)
from core.families.splits import HARD, SEED_BASE

N_SEEDS = 20  # per family for the validity and calibration tests


@cache
def scene(family: str, seed: int, outcome: str | None = None):
    return generate_scene(family, seed, outcome=outcome)


def decision_agent(sc):
    d = sc.metadata["decisions"][0]
    return d, next(a for a in sc.agents if a.id == d["agent_id"])


def test_families_are_exactly_the_published_tuple():
    assert FAMILIES == (
        "merge",
        "unprotected_left",
        "cut_in",
        "lead_brake",
        "pedestrian_crossing",
        "lane_change",
        "signalised_intersection",
        "narrow_passing",
    )


@pytest.mark.parametrize("family", FAMILIES)
def test_generation_is_deterministic_and_seed_dependent(family):
    a, b = generate_scene(family, 3), generate_scene(family, 3)
    np.testing.assert_array_equal(a.ego.track.xy, b.ego.track.xy)
    assert [x.id for x in a.agents] == [x.id for x in b.agents]
    for x, y in zip(a.agents, b.agents):
        np.testing.assert_array_equal(x.track.xy, y.track.xy)
    assert a.metadata == b.metadata
    c = scene(family, 4)
    assert not np.array_equal(a.ego.track.xy, c.ego.track.xy)


@pytest.mark.parametrize("family", FAMILIES)
def test_metadata_and_time_base(family):
    sc = scene(family, 0)
    m = sc.metadata
    assert sc.num_frames == 171 and sc.start_frame == 20 and sc.dt == pytest.approx(DT)
    assert m["source"] == f"procedural:{family}" and m["family"] == family and m["seed"] == 0
    assert m["license"] == "MIT (procedurally generated)"
    assert m["name"] and len(m["description"]) > 40 and m["generator_version"]
    assert isinstance(m["params"], dict) and m["params"]
    d = m["decisions"][0]
    assert d["agent_id"] in sc.agent_index
    assert len(d["outcomes"]) == 2 and d["outcome"] in d["outcomes"]
    assert sum(d["probability"].values()) == pytest.approx(1.0)
    # revealed 0.5-3 s after the start frame: the history cannot tell the outcomes apart
    assert sc.start_frame + 5 <= d["decision_frame"] <= sc.start_frame + 30
    assert {a.type for a in sc.agents} <= set(AgentType)


@pytest.mark.parametrize("family", FAMILIES)
def test_probability_is_the_family_model_of_start_frame_features(family):
    for seed in range(3):
        d = scene(family, seed).metadata["decisions"][0]
        p = MODULES[family].probability(d["features"])
        assert d["probability"][d["outcomes"][0]] == pytest.approx(p, abs=2e-3)


@pytest.mark.parametrize("family", FAMILIES)
def test_probabilities_vary_across_scenes(family):
    ps = np.array([scene(family, s).metadata["decisions"][0]["probability"] for s in range(N_SEEDS)])
    p = np.array([list(x.values())[0] for x in ps])
    assert ((p > 0) & (p < 1)).all()
    assert p.min() < 0.35 and p.max() > 0.65, p
    assert p.std() > 0.12


@pytest.mark.parametrize("family", FAMILIES)
def test_expert_passes_the_checker_over_seeds(family):
    for seed in range(N_SEEDS):
        sc = scene(family, seed)
        assert check_expert(sc) == [], (family, seed)
        route = sc.route
        for a, b in zip(route, route[1:]):
            la, lb = sc.map.lanes[a], sc.map.lanes[b]
            assert b in la.successors or (la.roadblock == lb.roadblock and la.roadblock), (family, seed, route)


@pytest.mark.parametrize("family", FAMILIES)
def test_both_outcomes_share_history_and_are_classified(family):
    mod = MODULES[family]
    for seed in range(3):
        a, b = (scene(family, seed, o) for o in mod.OUTCOMES)
        assert a.metadata["attempt"] == b.metadata["attempt"]  # kept only if both outcomes are valid
        S = a.start_frame
        np.testing.assert_array_equal(a.ego.track.xy[: S + 1], b.ego.track.xy[: S + 1])
        for x, y in zip(a.agents, b.agents):
            np.testing.assert_array_equal(x.track.xy[: S + 1], y.track.xy[: S + 1])
        for sc, o in ((a, mod.OUTCOMES[0]), (b, mod.OUTCOMES[1])):
            d, ag = decision_agent(sc)
            assert d["outcome"] == o
            for frame in (S, d["decision_frame"] - 1, d["decision_frame"] + 10):
                fut = ag.track.xy[frame + 1 : frame + 81]
                assert classify_outcome(sc, d, fut, frame) == o, (family, seed, frame)
            other = next(x for x in (a, b) if x is not sc)
            _, ag2 = decision_agent(other)
            assert classify_outcome(sc, d, ag2.track.xy[S + 1 : S + 81], S) != o
            assert classify_outcome(sc, d, ag.track.xy[S + 1 : S + 3], S) is None  # too short to tell


def _assert_same_features(fa, fb, where):
    for name, x in vars(fa).items():
        y = getattr(fb, name)
        if hasattr(x, "shape"):
            assert x.shape == y.shape and bool((x == y).all()), (*where, name)
        else:
            assert x == y, (*where, name)


@pytest.mark.parametrize("family", FAMILIES)
def test_the_start_frame_observation_does_not_reveal_the_outcome(family):
    """Everything a planner or the generator sees at the start frame (history, map, route, lights, model
    features) is the same for both outcomes: the outcome's probability is all the scene can tell. Seeds
    that used to leak it: lane_change 0/3 (route showed where the ego merges), lead_brake 0 (route ended
    where the braking ego stopped), narrow_passing 3 (the expert's past depended on the oncoming car's
    future top speed)."""
    from core.features import FeatureConfig, build_features
    from core.observation import observation_from_log

    mod = MODULES[family]
    for seed in (0, 1, 2, 3, 1_000_000, 1_000_003):
        a, b = (scene(family, seed, o) for o in mod.OUTCOMES)
        assert a.route == b.route, (family, seed)
        assert a.traffic_lights.keys() == b.traffic_lights.keys()
        for k in a.traffic_lights:
            assert list(a.traffic_lights[k][: a.start_frame + 1]) == list(b.traffic_lights[k][: b.start_frame + 1])
        fa, fb = (build_features(observation_from_log(sc, sc.start_frame), FeatureConfig()) for sc in (a, b))
        _assert_same_features(fa, fb, (family, seed))


@pytest.mark.parametrize("family", FAMILIES)
def test_the_pre_decision_observation_does_not_reveal_the_outcome(family):
    """The model report's ``--frame pre-decision`` (0.5 s before the decision): the observation there is
    still the same for both outcomes (1 frame before it is not: a velocity is a central difference)."""
    from core.evaluate import PRE_DECISION_FRAMES, eval_frame
    from core.features import FeatureConfig, build_features
    from core.observation import observation_from_log

    mod = MODULES[family]
    for seed in (0, 1, 1_000_000, 1_000_003):
        a, b = (scene(family, seed, o) for o in mod.OUTCOMES)
        frame = eval_frame(a, "pre-decision")
        assert (
            frame
            == eval_frame(b, "pre-decision")
            == max(a.start_frame, a.metadata["decisions"][0]["decision_frame"] - PRE_DECISION_FRAMES)
        )
        assert eval_frame(a) == a.start_frame
        fa, fb = (build_features(observation_from_log(sc, frame), FeatureConfig()) for sc in (a, b))
        _assert_same_features(fa, fb, (family, seed))


def test_classification_tolerates_noisy_shifted_samples():
    rng = np.random.default_rng(0)
    for family in FAMILIES:
        for o in MODULES[family].OUTCOMES:
            sc = scene(family, 0, o)
            d, ag = decision_agent(sc)
            S = sc.start_frame
            h = ag.track.heading[S]
            # a model-like sample: 0.5 m jitter and 2 m ahead of the logged future
            fut = ag.track.xy[S + 1 : S + 81] + rng.normal(0.0, 0.5, (80, 2)) + 2.0 * np.array([np.cos(h), np.sin(h)])
            assert classify_outcome(sc, d, fut, S) == o, (family, o)


def test_classification_votes_at_the_frames_where_the_outcomes_are_furthest_apart_hand_computed():
    # references 0, 2, 4, 8 m apart at frames 25, 30, 35, 40 (the first is too close to vote)
    d = {
        "outcomes": ["a", "b"],
        "reference_frames": [25, 30, 35, 40],
        "reference_xy": {"a": [[0.0, 0.0]] * 4, "b": [[0.0, 0.0], [2.0, 0.0], [4.0, 0.0], [8.0, 0.0]]},
    }
    fut = np.zeros((80, 2))  # frames 21..100 for frame = 20
    # near "a" at frames 30 and 35 (projections 0.2, 0.2), past halfway at the peak frame 40 (5 / 8)
    fut[9], fut[14], fut[19] = (0.4, 0.0), (0.8, 0.0), (5.0, 3.0)
    assert classify_outcome(None, d, fut, 20) == "b"  # the peak frame's projection 0.625
    assert classify_outcome(None, d, fut, 20, vote="median") == "a"  # median of 0.2, 0.2, 0.625
    fut[19] = (3.9, -1.0)  # 0.4875 at the peak: below halfway
    assert classify_outcome(None, d, fut, 20) == "a"
    assert classify_outcome(None, d, fut[:15], 20) == "a"  # the future ends at frame 35: its peak is 35 (0.2)
    fut[19] = np.nan  # no finite position at the peak frame: the highest frame it has decides
    assert classify_outcome(None, d, fut, 20) == "a"
    assert classify_outcome(None, d, fut[:5], 20) is None  # only frame 25, where they are 0 m apart
    with pytest.raises(ValueError, match="unknown vote"):
        classify_outcome(None, d, fut, 20, vote="mean")
    # the position itself, unclipped: 0 on "a", 1 on "b", a blend in between, beyond 1 past "b"
    fut[19] = (5.0, 3.0)
    assert outcome_position(d, fut, 20) == pytest.approx(0.625)
    assert outcome_position(d, fut, 20, vote="median") == pytest.approx(0.2)
    fut[19] = (12.0, 0.0)
    assert outcome_position(d, fut, 20) == pytest.approx(1.5)
    assert outcome_position(d, fut[:5], 20) is None


def test_a_brake_at_another_hidden_time_is_classified_as_a_brake():
    """lead_brake's decision time is hidden at the start frame: rebuilt with the lead braking 2 s later, the
    observation is the same but the future is another faithful "brake"; the median rule called it "keep"."""
    from core.families import _build

    for seed in range(40):
        sc = scene("lead_brake", seed, "brake")
        if sc.metadata["params"]["decision_delay_s"] < 1.0:
            break
    d, ag = decision_agent(sc)
    S = sc.start_frame
    later = {"decision_delay_s": sc.metadata["params"]["decision_delay_s"] + 2.0}
    alt = _build("lead_brake", seed, sc.metadata["attempt"], 171, "brake", later)[0]
    _, ag2 = decision_agent(alt)
    np.testing.assert_array_equal(ag2.track.xy[: S + 1], ag.track.xy[: S + 1])
    assert alt.metadata["decisions"][0]["probability"] == d["probability"]
    assert alt.metadata["decisions"][0]["decision_frame"] == d["decision_frame"] + 20
    fut = ag2.track.xy[S + 1 : S + 81]
    assert classify_outcome(sc, d, fut, S) == "brake"
    assert classify_outcome(sc, d, fut, S, vote="median") == "keep"


def test_all_agent_types_occur():
    types = {a.type for f in FAMILIES for s in range(4) for a in scene(f, s).agents}
    assert types == set(AgentType)


@pytest.mark.parametrize("family", FAMILIES)
def test_outcomes_are_clearly_visible_within_8_s(family):
    a, b = (scene(family, 0, o) for o in MODULES[family].OUTCOMES)
    d, ta = decision_agent(a)
    _, tb = decision_agent(b)
    k = d["decision_frame"]
    window = slice(k, k + 80)
    apart = np.linalg.norm(ta.track.xy[window] - tb.track.xy[window], axis=1).max()
    dv = np.abs(ta.track.speed[window] - tb.track.speed[window]).max()
    if family == "cut_in":
        assert apart > 3.0  # a full lane apart: one car crossed the boundary, the other did not
    elif family == "pedestrian_crossing":
        assert apart > 5.0  # one is on the far side of the road, the other at the kerb
    else:
        assert dv >= 2.0 and apart > 5.0, (dv, apart)  # a yielding / braking agent is >= 2 m/s slower
    ra, rb = (np.asarray(d["reference_xy"][o]) for o in d["outcomes"])
    assert np.linalg.norm(ra - rb, axis=1).max() > 3.0


@pytest.mark.parametrize("family", FAMILIES)
def test_tracks_are_kinematically_consistent(family):
    sc = scene(family, 1)
    for a in (sc.ego, *sc.agents):
        tr = a.track
        np.testing.assert_allclose(np.gradient(tr.xy, DT, axis=0), tr.velocity, atol=1e-6)
        moving = tr.speed > 1.0
        if a.type is AgentType.VEHICLE and moving.any():
            motion = np.arctan2(tr.velocity[:, 1], tr.velocity[:, 0])
            err = np.abs(np.angle(np.exp(1j * (motion - tr.heading))))[moving]
            assert err.max() < 0.05, a.id


def test_checker_flags_collisions_offroad_and_speeding():
    sc = scene("lead_brake", 0)
    tr = sc.ego.track
    # an agent parked on the ego's position at frame 50
    blocker = replace(
        sc.agents[0],
        id="blocker",
        track=Track(
            np.repeat(tr.xy[50:51], 171, 0), np.repeat(tr.heading[50:51], 171), np.zeros((171, 2)), np.ones(171, bool)
        ),
    )
    assert any("collision with blocker" in p for p in check_expert(replace(sc, agents=sc.agents + (blocker,))))
    # the ego 30 m to the side of the road
    off = replace(sc.ego, track=replace(tr, xy=tr.xy + np.array([0.0, 30.0])))
    assert any("drivable" in p for p in check_expert(replace(sc, ego=off)))
    # the ego twice as fast (positions stretched consistently)
    fast_xy = tr.xy[0] + 2.0 * (tr.xy - tr.xy[0])
    fast = replace(sc.ego, track=replace(tr, xy=fast_xy, velocity=np.gradient(fast_xy, DT, axis=0)))
    assert any("over the limit" in p for p in check_expert(replace(sc, ego=fast)))


def test_checker_flags_a_red_light_run():
    sc = scene("unprotected_left", 0)  # the ego turns through S_W, whose stop line has no light
    assert "S_W" in sc.route and not any("red light" in p for p in check_expert(sc))
    reds = {"S_W": tuple(LightState.RED for _ in range(sc.num_frames))}
    assert any("ran the red light of S_W" in p for p in check_expert(replace(sc, traffic_lights=reds)))


def test_forced_outcome_and_param_overrides():
    sc = generate_scene("lead_brake", 7, outcome="brake", params={"brake_to": 0.0, "lead_truck": True})
    d, lead = decision_agent(sc)
    assert d["outcome"] == "brake" and lead.length > 7.0
    assert lead.track.speed[-1] < 0.1
    with pytest.raises(ValueError):
        generate_scene("lead_brake", 0, outcome="swerve")
    with pytest.raises(ValueError):
        generate_scene("no_such_family", 0)


def test_splits_are_disjoint_balanced_and_sized():
    val = split_items("val")
    assert len(val) == 104
    assert {f: sum(1 for x, _ in val if x == f) for f in FAMILIES} == {f: 13 for f in FAMILIES}
    train = split_items("train", 40)
    assert len(train) == 40 and len(set(train)) == 40
    assert all(SEED_BASE["train"] <= s < SEED_BASE["val"] for _, s in train)
    assert all(SEED_BASE["val"] <= s < SEED_BASE["test-hard"] for _, s in val)
    assert split_items("train", 16)[:8] == train[:8]
    with pytest.raises(ValueError):
        split_items("train")
    with pytest.raises(ValueError):
        split_items("holdout", 3)


def test_test_hard_keeps_only_contested_scenes():
    hard = split_items("test-hard", 8)
    assert sorted(f for f, _ in hard) == sorted(FAMILIES)
    for family, seed in hard:
        assert seed >= SEED_BASE["test-hard"]
        assert interactivity(generate_scene(family, seed)) >= HARD.min_score


def test_generate_scene_outcomes_equals_forcing_each_outcome():
    """The scenes of generate_scene_outcomes (the rest built unchecked at the accepted attempt) are the
    ones generate_scene gives with each outcome forced and checked."""
    from core.families import MODULES, generate_scene, generate_scene_outcomes

    for family, seed in (("merge", 0), ("cut_in", 3)):
        scenes = generate_scene_outcomes(family, seed)
        assert tuple(scenes) == MODULES[family].OUTCOMES
        for outcome, scene in scenes.items():
            forced = generate_scene(family, seed, outcome=outcome)
            assert scene.metadata == forced.metadata
            np.testing.assert_array_equal(scene.ego.track.xy, forced.ego.track.xy)
            for a, b in zip(scene.agents, forced.agents, strict=True):
                assert a.id == b.id
                np.testing.assert_array_equal(a.track.xy, b.track.xy)
