"""PDM scorer on hand-computed cases over a straight two-lane road (lanes r0 at y = 0, r1 at y = 3.5)."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from core.collision import boxes_intersect, obb_intersect
from core.comfort import comfort_checks
from core.datatypes import DT, AgentType, StateIndex
from core.forecast import Forecast, ForecastConfig
from core.geometry import box_corners
from core.scorer import (
    NAMES,
    ScorerConfig,
    ScoringContext,
    ego_geometry,
    score_against_futures,
    score_candidates,
    score_groups,
    window_frames,
)
from tests.roads import centerline, ego_state, observation, straight_states, two_lane_road

F = 41  # 4 s candidates


def setup(agents=(), v=10.0, opposite=False, route=("r0", "r1"), frames=F):
    m = two_lane_road(opposite=opposite)
    obs = observation(m, ego_state(v=v), list(agents), route=route)
    return obs, ScoringContext.from_observation(obs, centerline()), Forecast.constant_velocity(obs, frames)


def const(v, frames=F, **kw):
    return straight_states(0.0, np.full(frames, v), **kw)


def test_rear_ending_a_stopped_car_scores_zero():
    obs, ctx, fc = setup([("car", AgentType.VEHICLE, 30.0, 0.0, 0.0, 0.0)])
    res = score_candidates(const(10.0)[None], fc, ctx)
    # front bumper at 4.049 + 10 t reaches the car's rear (30 - 2.25) between 2.3 and 2.4 s
    assert res.no_collision[0] == 0.0 and res.total[0] == 0.0
    assert res.collision_step[0] == 24 and res.collision_agent[0] == "car"
    assert res.collision_type[0] == "STOPPED_TRACK"


def test_moving_car_hit_in_front_is_active_front():
    obs, ctx, fc = setup([("car", AgentType.VEHICLE, 20.0, 0.0, 0.0, 2.0)])
    res = score_candidates(const(10.0)[None], fc, ctx)
    assert res.no_collision[0] == 0.0 and res.collision_type[0] == "ACTIVE_FRONT"


def test_being_hit_from_behind_keeps_full_collision_score():
    # ego at 5 m/s, a car 12 m behind at 15 m/s drives into it
    obs, ctx, fc = setup([("chaser", AgentType.VEHICLE, -12.0, 0.0, 0.0, 15.0)], v=5.0)
    res = score_candidates(const(5.0)[None], fc, ctx)
    assert res.no_collision[0] == 1.0
    assert res.contact_type[0] == "ACTIVE_REAR" and res.contact_agent[0] == "chaser"
    assert res.collision_step[0] == -1 and res.ttc[0] == 1.0


def test_static_object_hit_gives_half():
    obs, ctx, fc = setup([("cone", AgentType.STATIC, 30.0, 0.0, 0.0, 0.0)])
    res = score_candidates(const(10.0)[None], fc, ctx)
    assert res.no_collision[0] == 0.5 and res.multiplier[0] == 0.5
    assert res.collision_type[0] == "STOPPED_TRACK"


def test_standing_ego_hit_is_not_at_fault():
    obs, ctx, fc = setup([("car", AgentType.VEHICLE, -10.0, 0.0, 0.0, 8.0)], v=0.0)
    res = score_candidates(const(0.0)[None], fc, ctx)
    assert res.no_collision[0] == 1.0 and res.contact_type[0] == "STOPPED_EGO"


def test_leaving_the_drivable_area_zeroes_the_score():
    obs, ctx, fc = setup()
    off = const(10.0, y=-3.5)  # centred 1.75 m right of the road edge
    res = score_candidates(np.stack([const(10.0), off]), fc, ctx)
    assert res.drivable.tolist() == [1.0, 0.0] and res.total[1] == 0.0
    assert res.non_drivable[1].all() and not res.non_drivable[0].any()


def test_straddling_two_lanes_sets_multiple_lanes():
    obs, ctx, fc = setup()
    res = score_candidates(const(10.0, y=1.75)[None], fc, ctx)
    assert res.multiple_lanes[0].all() and res.drivable[0] == 1.0


def test_driving_against_traffic_fails_direction():
    # lane r1 is oncoming and off the route: 4 s at 10 m/s = 40 m in it
    obs, ctx, fc = setup(opposite=True, route=("r0",))
    res = score_candidates(np.stack([const(10.0), const(10.0, y=3.5), const(1.0, y=3.5)]), fc, ctx)
    assert res.direction.tolist() == [1.0, 0.0, 0.5]  # 0 m, 40 m, 4 m off route
    assert res.oncoming[1].all() and not res.oncoming[0].any()


def test_progress_is_normalised_across_the_set():
    obs, ctx, fc = setup()
    res = score_candidates(np.stack([const(5.0), const(10.0), const(0.0)]), fc, ctx)
    np.testing.assert_allclose(res.progress_raw, [20.0, 40.0, 0.0])
    np.testing.assert_allclose(res.progress, [0.5, 1.0, 0.0])
    np.testing.assert_allclose(res.total, [(5 * 0.5 + 5 + 2) / 12, 1.0, 7 / 12])
    assert res.best == 1


def test_no_progress_anywhere_normalises_to_one():
    obs, ctx, fc = setup(v=0.0)
    res = score_candidates(np.stack([const(0.0), const(0.0)]), fc, ctx)
    np.testing.assert_allclose(res.progress, [1.0, 1.0])


def test_jerk_spike_fails_comfort():
    # over a 1 s window (PDM_tb with t_b = 1 s) the SG jerk window is 11 frames: a sudden 3 m/s^2
    # brake onset is a lon-jerk violation although the acceleration itself stays within bounds
    obs, ctx, fc = setup()
    smooth = const(10.0)
    spiky = smooth.copy()
    spiky[5:, StateIndex.AX] = -3.0
    res = score_candidates(np.stack([smooth, spiky]), fc, ctx, window=10)
    assert res.comfort.tolist() == [1.0, 0.0]
    assert not res.comfort_checks["lon_jerk"][1] and res.comfort_checks["lon_accel"][1]
    np.testing.assert_allclose(res.total, [1.0, 10 / 12])
    # a steady -3 m/s^2 is comfortable: the violation is the jerk
    assert comfort_checks(np.full((1, 11), -3.0), np.zeros((1, 11)), np.zeros((1, 11)))["lon_jerk"][0]


def test_ttc_fails_against_a_car_ahead_closing_fast_without_contact():
    # stopped car whose rear is 12 m ahead of the front bumper; ego brakes at 4.5 m/s^2 and stops in 11.1 m
    car_x = 4.049 + 12.0 + 2.25
    obs, ctx, fc = setup([("car", AgentType.VEHICLE, car_x, 0.0, 0.0, 0.0)])
    v = np.maximum(10.0 - 4.5 * np.arange(F) * DT, 0.0)
    res = score_candidates(straight_states(0.0, v)[None], fc, ctx)
    assert res.no_collision[0] == 1.0
    assert res.ttc[0] == 0.0 and res.ttc_agent[0] == "car"
    assert 6 <= res.ttc_step[0] <= 12  # extrapolated 0.9 s contact from about 0.9 s on


def test_window_ignores_a_collision_after_it():
    obs, ctx, fc = setup([("car", AgentType.VEHICLE, 30.0, 0.0, 0.0, 0.0)])
    states = const(10.0)[None]
    assert score_candidates(states, fc, ctx, window=window_frames(4.0)).no_collision[0] == 0.0
    short = score_candidates(states, fc, ctx, window=window_frames(1.0))
    assert short.no_collision[0] == 1.0 and short.ttc[0] == 1.0 and short.multiple_lanes.shape == (1, 11)
    np.testing.assert_allclose(short.progress_raw, [10.0])


def test_ttc_at_the_window_end_looks_into_the_forecast_past_it():
    # at 5 m/s the front bumper is at 23.55 m at 3.9 s; 0.9 s of CV look-ahead (frame 48) reaches the car's rear
    obs, ctx, fc = setup([("car", AgentType.VEHICLE, 30.0, 0.0, 0.0, 0.0)], frames=81)
    states = const(5.0, frames=81)[None]
    res = score_candidates(states, fc, ctx, window=40)
    assert res.no_collision[0] == 1.0 and res.ttc[0] == 0.0 and res.ttc_step[0] == 39
    strict = score_candidates(states, fc, ctx, window=40, cfg=ScorerConfig(ttc_past_window=False))
    assert strict.ttc[0] == 1.0


def test_explicit_future_changes_the_result():
    # a neighbour in lane r1 at the ego's speed: CV keeps it there, the explicit future cuts in and stops
    agents = [("nb", AgentType.VEHICLE, 15.0, 3.5, 0.0, 10.0)]
    obs, ctx, cv = setup(agents)
    t = np.arange(F) * DT
    x = 15.0 + np.minimum(10.0 * t, 10.0)  # stops after 1 s
    y = 3.5 * np.clip(1.0 - t, 0.0, 1.0)  # and moves into lane r0 over that second
    fc = Forecast.with_explicit(obs, ["nb"], np.stack([x, y, np.zeros(F)], -1)[None], F)
    states = const(10.0)[None]
    assert score_candidates(states, cv, ctx).no_collision[0] == 1.0
    res = score_candidates(states, fc, ctx)
    assert res.no_collision[0] == 0.0 and res.collision_agent[0] == "nb"


def test_collided_ids_are_ignored():
    obs, ctx, fc = setup([("car", AgentType.VEHICLE, 30.0, 0.0, 0.0, 0.0)])
    res = score_candidates(const(10.0)[None], fc, ctx, collided_ids=["car"])
    assert res.no_collision[0] == 1.0 and res.ttc[0] == 1.0


def test_against_futures_matches_single_calls():
    agents = [("a", AgentType.VEHICLE, 30.0, 0.0, 0.0, 0.0), ("b", AgentType.VEHICLE, 25.0, 3.5, 0.0, 3.0)]
    obs, ctx, cv = setup(agents)
    shifted = Forecast.with_explicit(obs, ["a"], cv.poses[:1] + [60.0, 0.0, 0.0], F)
    states = np.stack([const(10.0), const(6.0), const(3.0, y=3.5)])
    joint = score_against_futures(states, [cv, shifted], ctx)
    assert joint.total.shape == (3, 2)
    for e, f in enumerate([cv, shifted]):
        single = score_candidates(states, f, ctx)
        np.testing.assert_allclose(joint.total[:, e], single.total)
        np.testing.assert_array_equal(joint.collision_step[:, e], single.collision_step)


def test_explicit_forecast_with_a_given_cv_forecast_is_the_same():
    """A caller may pass the observation's CV forecast (CoPlanner builds it once per tick for all its futures)."""
    agents = [("a", AgentType.VEHICLE, 30.0, 0.0, 0.0, 0.0), ("b", AgentType.VEHICLE, 25.0, 3.5, 0.0, 3.0)]
    obs, ctx, cv = setup(agents)
    poses = cv.poses[:1] + [60.0, 0.0, 0.0]
    a = Forecast.with_explicit(obs, ["a"], poses, F)
    b = Forecast.with_explicit(obs, ["a"], poses, F, cv=Forecast.constant_velocity(obs, F))
    assert a.ids == b.ids == ("a", "b") and a.types == b.types
    for x, y in ((a.poses, b.poses), (a.speeds, b.speeds), (a.sizes, b.sizes)):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(b.poses[0], poses[0])  # the explicit future overrides a's CV rows
    with pytest.raises(ValueError, match="cv has 30 frames"):
        Forecast.with_explicit(obs, ["a"], poses, F, cv=Forecast.constant_velocity(obs, 30))


def test_groups_are_one_candidate_set():
    """score_groups = per-group calls except progress, which has one scale P over every group and future."""
    agents = [("a", AgentType.VEHICLE, 30.0, 0.0, 0.0, 0.0), ("b", AgentType.VEHICLE, 25.0, 3.5, 0.0, 3.0)]
    obs, ctx, cv = setup(agents)
    shifted = Forecast.with_explicit(obs, ["a"], cv.poses[:1] + [60.0, 0.0, 0.0], F)
    groups = np.stack([np.stack([const(10.0), const(6.0)]), np.stack([const(3.0, y=3.5), const(12.0)])])
    futures = [[cv, shifted], [shifted]]
    out = score_groups(groups, futures, ctx, window=30)
    assert [r.total.shape for r in out] == [(2, 2), (2, 1)]
    p = [r.progress_raw * r.multiplier for r in out]
    scale = max(float(x.max()) for x in p)
    np.testing.assert_allclose(scale, 12.0 * 3.0)  # const(12) of group 1, safe against `shifted`: 12 m/s x 3 s
    for g in range(2):
        want = score_against_futures(groups[g], futures[g], ctx, window=30)
        for name in ("no_collision", "ttc", "drivable", "progress_raw", "collision_step", "multiplier"):
            np.testing.assert_array_equal(getattr(out[g], name), getattr(want, name), err_msg=name)
        np.testing.assert_allclose(out[g].progress, p[g] / scale)
    with pytest.raises(ValueError, match="at least one forecast"):
        score_groups(groups, [[cv], []], ctx)


def _two_groups(hazard_in_far_group: bool):
    """Group 0 drives 5 / 4 m/s, group 1 twice as far (10 / 8 m/s); both free, each with two futures.
    hazard: group 1's second future stops the car 'x' at x = 30 m in the ego lane."""
    obs, ctx, cv = setup([("x", AgentType.VEHICLE, -60.0, 3.5, 0.0, 0.0)])  # parked behind in r1: harmless
    blocked = Forecast.with_explicit(obs, ["x"], np.tile([30.0, 0.0, 0.0], (1, F, 1)), F)
    groups = np.stack([np.stack([const(5.0), const(4.0)]), np.stack([const(10.0), const(8.0)])])
    futures = [[cv, cv], [cv, blocked if hazard_in_far_group else cv]]
    return score_groups(groups, futures, ctx, window=40)


def test_across_groups_the_farther_equally_safe_group_wins():
    from core.coplanner import select

    out = _two_groups(hazard_in_far_group=False)
    # P = 40 m (10 m/s x 4 s); EP 20/40, 16/40 in group 0, 1 and 32/40 in group 1; TTC 1, comfort 1
    np.testing.assert_allclose(out[0].total, [[9.5 / 12] * 2, [9.0 / 12] * 2])
    np.testing.assert_allclose(out[1].total, [[1.0] * 2, [11.0 / 12] * 2])
    agg, chosen = select(out, np.ones((2, 2), bool), "mean")
    assert chosen == (1, 0)  # per-group normalisation would tie both groups at 1 and keep group 0
    np.testing.assert_allclose(agg, [[9.5 / 12, 9.0 / 12], [1.0, 11.0 / 12]])


def test_across_groups_the_farther_group_unsafe_in_one_future_loses_under_min():
    from core.coplanner import select

    out = _two_groups(hazard_in_far_group=True)
    # both group-1 plans reach the stopped car within 4 s in the second future: NC 0 -> total 0 there
    assert (out[1].no_collision[:, 1] == 0).all() and (out[1].total[:, 1] == 0).all()
    np.testing.assert_allclose(out[1].total[:, 0], [1.0, 11.0 / 12])  # P stays 40 m from the safe future
    agg, chosen = select(out, np.ones((2, 2), bool), "min")
    assert chosen == (0, 0)
    np.testing.assert_allclose(agg, [[9.5 / 12, 9.0 / 12], [0.0, 0.0]])


def test_scores_are_bounded_and_best_progress_is_one():
    rng = np.random.default_rng(3)
    agents = [(f"a{i}", AgentType.VEHICLE, rng.uniform(-20, 60), rng.choice([0.0, 3.5]), 0.0, rng.uniform(0, 12))
              for i in range(8)]  # fmt: skip
    obs, ctx, fc = setup(agents)
    for _ in range(5):
        v = np.clip(rng.uniform(0, 15) + np.cumsum(rng.normal(0, 0.3, (6, F)), 1), 0, None)
        states = np.stack([straight_states(0.0, vi, y=rng.uniform(-1, 4)) for vi in v])
        res = score_candidates(states, fc, ctx)
        for name in ("no_collision", "drivable", "direction", "progress", "ttc", "comfort", "total"):
            assert ((getattr(res, name) >= 0) & (getattr(res, name) <= 1)).all(), name
        if (res.multiplier * res.progress_raw).max() > 0.1:
            assert np.isclose(res.progress.max(), 1.0)
    assert set(NAMES) <= set(res.as_dict())


def test_sat_matches_shapely_on_random_boxes():
    rng = np.random.default_rng(0)
    n = 3000
    ca, cb = rng.uniform(-4, 4, (n, 2)), rng.uniform(-4, 4, (n, 2))
    ha, hb = rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)
    la, lb, wa, wb = rng.uniform(0.5, 6, (4, n))
    a, b = box_corners(ca, ha, la, wa), box_corners(cb, hb, lb, wb)
    ref = shapely.intersects(shapely.polygons(a), shapely.polygons(b))
    assert 0.2 < ref.mean() < 0.8  # the sample has both outcomes
    np.testing.assert_array_equal(boxes_intersect(a, b), ref)
    np.testing.assert_array_equal(obb_intersect(ca, ha, la / 2, wa / 2, cb, hb, lb / 2, wb / 2), ref)


@pytest.mark.parametrize(
    "states, match",
    [
        (np.full((1, F, 11), np.nan), "NaN"),
        (np.zeros((1, 0, 11)), ">= 2 frames"),
        (np.zeros((0, F, 11)), "at least one candidate"),
        (np.zeros((1, F, 3)), "simulated states"),
    ],
)
def test_bad_candidates_raise(states, match):
    obs, ctx, fc = setup()
    with pytest.raises(ValueError, match=match):
        score_candidates(states, fc, ctx)


def test_bad_forecasts_raise():
    obs, ctx, fc = setup([("car", AgentType.VEHICLE, 30.0, 0.0, 0.0, 0.0)])
    with pytest.raises(ValueError, match="frames"):
        score_candidates(const(10.0, frames=81)[None], fc, ctx)  # forecast shorter than the window
    with pytest.raises(ValueError, match="frames"):
        Forecast.with_explicit(obs, ["car"], np.zeros((1, 30, 3)), F)
    with pytest.raises(ValueError, match="NaN"):
        Forecast.with_explicit(obs, ["car"], np.full((1, F, 3), np.inf), F)
    with pytest.raises(ValueError, match="time step"):
        score_candidates(const(10.0)[None], Forecast(fc.ids, fc.types, fc.sizes, fc.poses, fc.speeds, dt=0.2), ctx)
    with pytest.raises(ValueError, match="window"):
        score_candidates(const(10.0)[None], fc, ctx, window=0)


def test_constant_velocity_forecast_translates_along_heading():
    agents = [("fwd", AgentType.VEHICLE, 10.0, 0.0, 0.0, 4.0), ("pole", AgentType.STATIC, 5.0, 3.0, 0.3, 2.0)]
    obs, _, _ = setup(agents)
    fc = Forecast.constant_velocity(obs, 11)
    np.testing.assert_allclose(fc.poses[0, -1], [14.0, 0.0, 0.0])
    np.testing.assert_allclose(fc.poses[1, -1], [5.0, 3.0, 0.3])  # static objects stay put
    held = Forecast.constant_velocity(obs, 11, ForecastConfig(hold_steps=2))
    np.testing.assert_allclose(held.poses[0, 3, 0], 10.0 + 4.0 * 0.2)  # 0.2 s zero-order hold


def test_explicit_forecasts_built_together_equal_one_at_a_time():
    """with_explicit_many over M futures gives, element for element, the M with_explicit forecasts."""
    agents = [("a", AgentType.VEHICLE, 30.0, 0.0, 0.0, 0.0), ("b", AgentType.VEHICLE, 25.0, 3.5, 0.0, 3.0)]
    obs, ctx, cv = setup(agents)
    rng = np.random.default_rng(3)
    poses = cv.poses[None, :1] + np.cumsum(rng.normal(size=(4, 1, F, 3)), axis=2)
    many = Forecast.with_explicit_many(obs, ["a"], poses, F)
    assert len(many) == 4
    for m, fc in enumerate(many):
        one = Forecast.with_explicit(obs, ["a"], poses[m], F)
        assert fc.ids == one.ids == ("a", "b") and fc.types == one.types
        for name in ("sizes", "poses", "speeds"):
            np.testing.assert_array_equal(getattr(fc, name), getattr(one, name))
        np.testing.assert_array_equal(fc.poses[0], poses[m, 0])
    assert not (many[0].poses == many[1].poses).all()
    assert not many[0].sizes.flags.writeable  # shared by the four
    with pytest.raises(ValueError, match="frames, expected"):
        Forecast.with_explicit_many(obs, ["a"], poses, F + 1)


def test_scores_from_a_shared_ego_geometry_are_the_same_over_any_window():
    """The refine scores its candidates over two windows from one EgoGeometry: every sub-score and mask equals
    scoring without it; geometry from other states (or another context) is refused."""
    agents = [("car", AgentType.VEHICLE, 30.0, 0.0, 0.0, 4.0), ("b", AgentType.VEHICLE, 25.0, 3.5, 0.0, 3.0)]
    obs, ctx, cv = setup(agents)
    states = np.stack([const(10.0), const(6.0), const(10.0, y=-3.5), const(8.0, y=2.0)])  # off-road and 2 lanes
    geometry = ego_geometry(states, ctx)
    for window in (None, 20, 5):
        plain, shared = (
            score_candidates(states, cv, ctx, window),
            score_candidates(states, cv, ctx, window, geometry=geometry),
        )
        got = shared.as_dict()
        for name, value in plain.as_dict().items():
            np.testing.assert_array_equal(got[name], value, err_msg=name)
    assert plain.non_drivable.shape == (4, 6) and plain.total[2] == 0.0
    joint = score_against_futures(states, [cv, cv], ctx, 30, geometry=geometry)
    np.testing.assert_array_equal(joint.total, score_against_futures(states, [cv, cv], ctx, 30).total)
    with pytest.raises(ValueError, match="other states"):
        score_candidates(states.copy(), cv, ctx, geometry=geometry)
    with pytest.raises(ValueError, match="other states"):
        score_candidates(states, cv, ScoringContext.from_observation(obs, centerline()), geometry=geometry)
