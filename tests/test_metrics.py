"""nuPlan closed-loop score on hand-built SimLogs over a straight two-lane road (r0 at y = 0, limit 15 m/s)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from core.datatypes import (
    DT,
    STATE_DIM,
    Agent,
    AgentsHistory,
    AgentType,
    EgoSpec,
    Scene,
    SimLog,
    StateIndex,
    Track,
)
from core.metrics import METRICS, aggregate, compute_metrics
from tests.roads import two_lane_road

N = 100  # 10 s run
SPEC = EgoSpec()


def states_along(x, y=0.0, heading=0.0):
    """Rear-axle states (F, D) at positions x (F,) along the heading; speed and ax from differences."""
    x = np.asarray(x, float)
    st = np.zeros((len(x), STATE_DIM))
    st[:, StateIndex.X] = x * np.cos(heading)
    st[:, StateIndex.Y] = y + x * np.sin(heading)
    st[:, StateIndex.HEADING] = heading
    st[:, StateIndex.VX] = np.gradient(x, DT)
    st[:, StateIndex.AX] = np.gradient(st[:, StateIndex.VX], DT)
    return st


def make_log(states, agents=(), expert=None, speed_limit=15.0):
    """SimLog with agents as (id, type, xy (F, 2), heading (F,), speed (F,)); expert = ego states by default."""
    f = len(states)
    expert = states if expert is None else expert
    h = expert[:, StateIndex.HEADING]
    centre = expert[:, :2] + SPEC.rear_axle_to_center * np.stack([np.cos(h), np.sin(h)], -1)
    vel = np.gradient(centre, DT, axis=0)
    ego = Agent("ego", AgentType.VEHICLE, SPEC.length, SPEC.width, Track(centre, h, vel, np.ones(f, bool)))
    scene = Scene("t", DT, 0, two_lane_road(speed_limit=speed_limit), ("r0", "r1"), ego, ())
    n = len(agents)
    xy = np.zeros((f, n, 2))
    heading = np.zeros((f, n))
    velocity = np.zeros((f, n, 2))
    for j, (_, _, a_xy, a_h, a_v) in enumerate(agents):
        xy[:, j], heading[:, j] = a_xy, a_h
        velocity[:, j] = np.stack([a_v * np.cos(a_h), a_v * np.sin(a_h)], -1)
    hist = AgentsHistory(
        tuple(a[0] for a in agents), tuple(a[1] for a in agents), np.tile([4.5, 2.0], (n, 1)).reshape(n, 2),
        xy, heading, velocity, np.ones((f, n), bool),
    )  # fmt: skip
    return SimLog(scene, "nr", "test", states, hist, (), tuple({} for _ in range(f)), np.zeros(f - 1))


def straight_agent(name, kind, x0, v, y=0.0, f=N + 1):
    t = np.arange(f) * DT
    return (name, kind, np.stack([x0 + v * t, np.full(f, y)], -1), np.zeros(f), np.full(f, float(v)))


def cruise(v=10.0, f=N + 1, x0=0.0):
    return states_along(x0 + v * np.arange(f) * DT)


def test_expert_like_run_scores_one():
    res = compute_metrics(make_log(cruise()))
    assert set(res.metrics) == set(METRICS)
    assert res.score == pytest.approx(1.0)
    assert all(v == 1.0 for v in res.metrics.values())


def test_at_fault_front_collision_scores_zero():
    car = straight_agent("slow", AgentType.VEHICLE, 30.0, 2.0)
    res = compute_metrics(make_log(cruise(), [car]))
    assert res.metrics["no_ego_at_fault_collisions"] == 0.0 and res.score == 0.0
    d = res.details["no_ego_at_fault_collisions"]
    assert d["first_collision_agent"] == "slow" and d["first_collision_type"] == "ACTIVE_FRONT"
    # front bumper 4.049 + 10 t meets the rear 27.75 + 2 t at t = 2.96 s
    assert d["first_collision_frame"] == 30


def test_being_rear_ended_is_not_at_fault():
    chaser = straight_agent("chaser", AgentType.VEHICLE, -20.0, 10.0)
    res = compute_metrics(make_log(cruise(5.0), [chaser]))
    d = res.details["no_ego_at_fault_collisions"]
    assert [c["type"] for c in d["collisions"]] == ["ACTIVE_REAR"]
    assert res.metrics["no_ego_at_fault_collisions"] == 1.0
    assert res.metrics["time_to_collision_within_bound"] == 1.0  # tracks behind are not TTC candidates


def test_lateral_contact_is_at_fault_only_when_straddling_lanes():
    # a car alongside touches the ego's left side: not at fault inside lane r0, at fault across r0 / r1
    in_lane = compute_metrics(make_log(cruise(), [straight_agent("side", AgentType.VEHICLE, 1.461, 10.0, y=2.0)]))
    c = in_lane.details["no_ego_at_fault_collisions"]["collisions"]
    assert [x["type"] for x in c] == ["ACTIVE_LATERAL"] and not c[0]["at_fault"]
    assert in_lane.metrics["no_ego_at_fault_collisions"] == 1.0
    straddle = states_along(10.0 * np.arange(N + 1) * DT, y=1.75)
    across = compute_metrics(make_log(straddle, [straight_agent("side", AgentType.VEHICLE, 1.461, 10.0, y=3.8)]))
    assert across.details["no_ego_at_fault_collisions"]["first_collision_type"] == "ACTIVE_LATERAL"
    assert across.metrics["no_ego_at_fault_collisions"] == 0.0


def test_static_objects_count_half_each():
    one = [straight_agent("cone", AgentType.STATIC, 40.0, 0.0, y=-1.0)]
    two = one + [straight_agent("cone2", AgentType.STATIC, 60.0, 0.0, y=1.0)]
    assert compute_metrics(make_log(cruise(), one)).metrics["no_ego_at_fault_collisions"] == 0.5
    assert compute_metrics(make_log(cruise(), two)).metrics["no_ego_at_fault_collisions"] == 0.0


@pytest.mark.parametrize("outside, expected", [(0.29, 1.0), (0.31, 0.0)])
def test_drivable_area_tolerance(outside, expected):
    # right corners 'outside' m beyond the right edge of r0 (y = -1.75) while the centre stays in r0
    y = -1.75 - outside + SPEC.width / 2
    res = compute_metrics(make_log(states_along(10.0 * np.arange(N + 1) * DT, y=y)))
    assert res.metrics["drivable_area_compliance"] == expected


def test_reversing_seven_metres_fails_direction_compliance():
    t = np.arange(N + 1) * DT
    x = 50.0 - 7.0 * np.minimum(t, 1.0)  # 7 m backwards within 1 s, then standing
    res = compute_metrics(make_log(states_along(x), expert=cruise()))
    assert res.metrics["driving_direction_compliance"] == 0.0
    assert res.details["driving_direction_compliance"]["worst_backwards_progress_m"] == pytest.approx(7.0, abs=0.3)
    x3 = 50.0 - 3.0 * np.minimum(t, 1.0)
    assert compute_metrics(make_log(states_along(x3))).metrics["driving_direction_compliance"] == 0.5


def test_speed_limit_violation_formula():
    res = compute_metrics(make_log(cruise(16.0)))  # 1 m/s over a 15 m/s limit on every frame
    expected = 1.0 - 1.0 * (N + 1) * DT / (2.23 * N * DT)
    assert res.metrics["speed_limit_compliance"] == pytest.approx(expected, abs=1e-6)
    assert res.score == pytest.approx((5 + 5 + 4 * expected + 2) / 16, abs=1e-6)


def test_jerky_run_fails_comfort():
    st = cruise()
    st[:, StateIndex.AX] = np.where((np.arange(N + 1) // 5) % 2 == 0, 1.5, -1.5)  # +-1.5 m/s^2 every 0.5 s
    res = compute_metrics(make_log(st))
    assert res.metrics["ego_is_comfortable"] == 0.0
    assert not res.details["ego_is_comfortable"]["checks"]["lon_jerk"]


def test_closing_fast_on_a_stopped_car_fails_ttc_without_contact():
    t = np.arange(N + 1) * DT
    s = np.where(t < 10 / 9, 10 * t - 4.5 * t**2, 100 / 18)  # 9 m/s^2 stop within 5.6 m
    car = straight_agent("car", AgentType.VEHICLE, 4.049 + 6.0 + 2.25, 0.0)  # rear 6 m ahead of the bumper
    res = compute_metrics(make_log(states_along(s), [car], expert=cruise()))
    assert res.metrics["no_ego_at_fault_collisions"] == 1.0
    assert res.metrics["time_to_collision_within_bound"] == 0.0
    assert res.details["time_to_collision_within_bound"]["first_violation_frame"] == 0


def test_standing_still_fails_making_progress():
    res = compute_metrics(make_log(cruise(0.0), expert=cruise()))
    assert res.metrics["ego_is_making_progress"] == 0.0 and res.score == 0.0
    half = compute_metrics(make_log(cruise(5.0), expert=cruise()))
    assert half.metrics["ego_progress_along_expert_route"] == pytest.approx(0.5, abs=0.02)


def test_aggregate_is_the_plain_mean():
    a = compute_metrics(make_log(cruise()))
    b = compute_metrics(make_log(cruise(), [straight_agent("slow", AgentType.VEHICLE, 30.0, 2.0)]))
    agg = aggregate([a, b])
    assert agg["score"] == pytest.approx(0.5) and agg["num_scenarios"] == 2
    assert agg["no_ego_at_fault_collisions"] == pytest.approx(0.5)


def test_bad_logs_raise():
    st = cruise()
    st[5, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        compute_metrics(make_log(st))
    short = make_log(cruise(f=50), [straight_agent("a", AgentType.VEHICLE, 30.0, 2.0, f=50)])
    with pytest.raises(ValueError, match="frames"):
        compute_metrics(dataclasses.replace(make_log(cruise()), agents=short.agents))
