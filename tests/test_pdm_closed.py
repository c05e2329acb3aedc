"""PDM-Closed and refine on a straight two-lane road (lanes r0 at y = 0, r1 at y = 3.5, limit 15 m/s)."""

from __future__ import annotations

import numpy as np
import pytest

from core.brake import brake_poses, constant_speed_distances
from core.datatypes import AgentType, LightState, MapData, StateIndex
from core.forecast import Forecast
from core.geometry import box_corners
from core.pdm_closed import PDMClosedPlanner, emergency_brake_speed
from core.refine import refine
from core.route import route_centerline
from core.scorer import ScoringContext
from core.tracking import simulate_plans
from tests.roads import centerline, ego_state, observation, straight_lane, two_lane_road


def closed_loop(map, state, agents, ticks, route=("r0", "r1"), lights=None):
    """Run PDM-Closed for ``ticks`` ticks against static-or-CV agents; returns ego states (ticks + 1, D)."""
    planner = PDMClosedPlanner()
    states = [state]
    for k in range(ticks):
        moved = [(i, t, x + v * np.cos(h) * 0.1 * k, y + v * np.sin(h) * 0.1 * k, h, v) for i, t, x, y, h, v in agents]
        res = planner.plan(observation(map, states[-1], moved, route=route, lights=lights))
        assert res.trajectory.shape == (81, 3) and np.isfinite(res.trajectory).all()
        states.append(simulate_plans(states[-1], res.trajectory[None], steps=1)[0, 1])
    return np.array(states)


def test_stops_behind_a_stopped_car_instead_of_colliding():
    states = closed_loop(two_lane_road(), ego_state(v=10.0), [("car", AgentType.VEHICLE, 60.0, 0.0, 0.0, 0.0)], 100)
    front = states[:, StateIndex.X] + 4.049
    assert front.max() < 60.0 - 2.25  # never touches the car's rear bumper
    assert front[-1] > 60.0 - 2.25 - 4.0  # and stops close behind it
    assert states[-1, StateIndex.VX] < 0.5
    np.testing.assert_allclose(states[:, StateIndex.Y], 0.0, atol=0.05)  # stays in its lane


def test_follows_the_road_at_the_speed_limit_when_free():
    states = closed_loop(two_lane_road(speed_limit=12.0), ego_state(v=11.0), [], 50)
    assert abs(states[-1, StateIndex.VX] - 12.0) < 0.5
    assert states[:, StateIndex.VX].max() < 12.6
    np.testing.assert_allclose(states[:, StateIndex.Y], 0.0, atol=0.05)


def test_emergency_brake_fires_when_a_collision_is_imminent_at_low_speed():
    car_x = 4.049 + 2.25 + 2.0  # stopped car 2 m ahead of the front bumper
    obs = observation(two_lane_road(), ego_state(v=4.0), [("car", AgentType.VEHICLE, car_x, 0.0, 0.0, 0.0)])
    res = PDMClosedPlanner().plan(obs)
    assert res.emergency_brake and "car" in res.reason
    speed = emergency_brake_speed(obs.ego_state)
    np.testing.assert_allclose(res.trajectory, brake_poses(obs.ego_state, constant_speed_distances(speed)))
    assert res.trajectory[1, 0] < 0.0  # 1.1 (v + clip(-10 v)) < 0: poses behind the ego brake hard
    # the same geometry above 5 m/s is no emergency-brake case
    fast = observation(two_lane_road(), ego_state(v=8.0), [("car", AgentType.VEHICLE, car_x + 4, 0.0, 0.0, 0.0)])
    assert not PDMClosedPlanner().plan(fast).emergency_brake


def test_chosen_proposal_has_the_maximal_score():
    agents = [("slow", AgentType.VEHICLE, 35.0, 0.0, 0.0, 3.0), ("nb", AgentType.VEHICLE, 10.0, 3.5, 0.0, 9.0)]
    res = PDMClosedPlanner().plan(observation(two_lane_road(), ego_state(v=10.0), agents))
    scores, best = res.info["scores"], res.info["chosen"]
    assert res.info["proposals"].shape == (15, 41, 3) and scores.total.shape == (15,)
    assert scores.total[best] == scores.total.max()
    assert best == int(np.flatnonzero(scores.total == scores.total.max())[0])  # ties to the lowest index
    np.testing.assert_allclose(res.trajectory[:41], res.info["proposals"][best])


def test_stops_at_a_red_light_on_the_route():
    lanes = {
        "a": straight_lane("a", 0.0, -50.0, 40.0, successors=("c",), roadblock="ra"),
        "c": straight_lane("c", 0.0, 40.0, 60.0, type="connector", predecessors=("a",), successors=("b",)),
        "b": straight_lane("b", 0.0, 60.0, 300.0, predecessors=("c",), roadblock="rb"),
    }
    m = MapData(lanes=lanes)
    states = closed_loop(m, ego_state(v=8.0), [], 90, route=("a", "c", "b"), lights={"c": LightState.RED})
    assert states[:, StateIndex.X].max() + 4.049 < 40.0 + 0.5  # front bumper stays before the connector
    assert states[-1, StateIndex.VX] < 0.5


def test_route_centerline_chains_successors_from_the_lane_under_the_ego():
    lanes = {
        "a": straight_lane("a", 0.0, -50.0, 40.0, successors=("c",)),
        "c": straight_lane("c", 0.0, 40.0, 60.0, type="connector", successors=("b",)),
        "b": straight_lane("b", 0.0, 60.0, 300.0),
        "n": straight_lane("n", 3.5, -50.0, 300.0),
    }
    line, chain = route_centerline(MapData(lanes=lanes), ("a", "c", "b"), ego_state(x=10.0), None)
    assert chain == ("a", "c", "b")
    np.testing.assert_allclose(line[[0, -1]], [[-50.0, 0.0], [300.0, 0.0]])


def _plan_at(v: float, frames: int = 81) -> np.ndarray:
    t = np.arange(frames) * 0.1
    return np.stack([v * t, np.zeros(frames), np.zeros(frames)], -1)


def test_refine_replaces_a_plan_that_drives_into_a_stopped_car():
    obs = observation(two_lane_road(), ego_state(v=10.0), [("car", AgentType.VEHICLE, 45.0, 0.0, 0.0, 0.0)])
    ctx = ScoringContext.from_observation(obs, centerline())
    futures = [Forecast.constant_velocity(obs, 81)] * 2
    out = refine(obs, _plan_at(10.0), futures, ctx, window=80)
    assert out.candidates.shape == (16, 81, 3) and out.scores.total.shape == (16, 2)
    assert out.scores.no_collision[0, 0] == 0.0  # the original hits the car
    assert out.improved and out.aggregate[out.chosen] > out.aggregate[0]
    assert out.scores.no_collision[out.chosen].min() == 1.0
    np.testing.assert_allclose(out.plan, out.candidates[out.chosen])


def test_refine_keeps_a_plan_that_is_already_best():
    # a free road, the plan at the speed limit: no variant makes more progress
    obs = observation(two_lane_road(), ego_state(v=15.0), [])
    ctx = ScoringContext.from_observation(obs, centerline())
    out = refine(obs, _plan_at(15.0), [Forecast.constant_velocity(obs, 81)], ctx, window=40,
                 aggregator=lambda s: s.min(-1))  # fmt: skip
    assert out.chosen == 0 and not out.improved


def test_hybrid_refine_takes_a_centreline_proposal_when_the_plan_leaves_the_road():
    obs = observation(two_lane_road(), ego_state(v=10.0), [])
    ctx = ScoringContext.from_observation(obs, centerline())
    t = np.arange(81) * 0.1
    off_road = np.stack([10.0 * t, -1.5 * t**2, -0.3 * t], -1)  # curls right, off the road within 4 s
    fc = [Forecast.constant_velocity(obs, 81)]
    alone = refine(obs, off_road, fc, ctx, window=80)
    assert alone.scores.drivable[:, 0].max() == 0.0  # every variant along the plan's own path leaves the road
    paths, names = PDMClosedPlanner().refine_paths(obs)
    assert names == ("centerline +0 m", "centerline -1 m", "centerline +1 m")
    out = refine(obs, off_road, fc, ctx, window=80, extra_paths=paths, extra_names=names)
    assert out.candidates.shape == (1 + 15 + 15, 81, 3) and len(out.labels) == 31
    assert out.labels[out.chosen].startswith("centerline") and out.scores.drivable[out.chosen, 0] == 1.0
    np.testing.assert_allclose(out.states[out.chosen, :, StateIndex.Y], 0.0, atol=0.3)


def test_observed_future_vetoes_a_plan_that_hits_a_car_the_generated_futures_miss():
    road = two_lane_road()
    seen = observation(road, ego_state(v=10.0), [("car", AgentType.VEHICLE, 45.0, 0.0, 0.0, 0.0)])
    blind = [Forecast.constant_velocity(observation(road, ego_state(v=10.0), []), 81)] * 2  # no car in them
    ctx = ScoringContext.from_observation(seen, centerline())
    kept = refine(seen, _plan_at(10.0), blind, ctx, window=80)
    assert kept.chosen == 0 and kept.observed_scores is None
    out = refine(seen, _plan_at(10.0), blind, ctx, window=80, observed=Forecast.constant_velocity(seen, 81))
    assert out.observed_scores.total.shape == (16,) and out.observed_scores.window == 40
    assert out.observed_scores.no_collision[0] == 0.0  # the plan hits the observed car within 4 s
    assert out.improved and out.observed_scores.no_collision[out.chosen] == 1.0
    # the aggregate is the mean over the two generated futures and the observed one
    np.testing.assert_allclose(
        out.aggregate, np.concatenate([out.scores.total, out.observed_scores.total[:, None]], 1).mean(1)
    )


def test_observed_weight_mixes_the_observed_score_with_the_aggregate_of_the_generated_futures():
    road = two_lane_road()
    seen = observation(road, ego_state(v=10.0), [("car", AgentType.VEHICLE, 45.0, 0.0, 0.0, 0.0)])
    blind = [Forecast.constant_velocity(observation(road, ego_state(v=10.0), []), 81)] * 2
    ctx = ScoringContext.from_observation(seen, centerline())
    observed = Forecast.constant_velocity(seen, 81)
    for w in (0.0, 0.3, 1.0):
        out = refine(seen, _plan_at(10.0), blind, ctx, window=80, observed=observed, observed_weight=w,
                     aggregator=lambda s: s.min(-1))  # fmt: skip
        want = w * out.observed_scores.total + (1 - w) * out.scores.total.min(1)
        np.testing.assert_allclose(out.aggregate, want)
        assert out.chosen == int(np.argmax(want)) or want[out.chosen] == want[0]
    # w = 1 is PDM-Closed's view: only the observed world counts, so the plan into the car loses
    assert out.observed_scores.no_collision[out.chosen] == 1.0 and out.improved
    with pytest.raises(ValueError, match="observed_weight"):
        refine(seen, _plan_at(10.0), blind, ctx, window=80, observed=observed, observed_weight=2.0)


def test_refine_rejects_bad_plans():
    obs = observation(two_lane_road(), ego_state(v=10.0), [])
    ctx = ScoringContext.from_observation(obs, centerline())
    fc = [Forecast.constant_velocity(obs, 81)]
    with pytest.raises(ValueError, match="NaN"):
        refine(obs, np.full((81, 3), np.nan), fc, ctx)
    with pytest.raises(ValueError, match="rear-axle poses"):
        refine(obs, np.zeros((81, 2)), fc, ctx)
    with pytest.raises(ValueError, match="forecast"):
        refine(obs, _plan_at(10.0), [], ctx)


def test_touching_agents_are_ignored_from_then_on():
    # a car already overlapping the ego's rear: PDM adds it to the persistent collided list
    obs = observation(two_lane_road(), ego_state(v=5.0), [("glued", AgentType.VEHICLE, -2.0, 0.0, 0.0, 5.0)])
    planner = PDMClosedPlanner()
    res = planner.plan(obs)
    assert "glued" in res.info["collided_ids"] and not res.emergency_brake


def test_rect_distance_matches_shapely():
    import shapely

    from core.proposals import _rect_distance

    rng = np.random.default_rng(1)
    n = 500
    a = box_corners(rng.uniform(-8, 8, (n, 2)), rng.uniform(-3, 3, n), rng.uniform(1, 6, n), rng.uniform(1, 3, n))
    b = box_corners(rng.uniform(-8, 8, (n, 2)), rng.uniform(-3, 3, n), rng.uniform(1, 6, n), rng.uniform(1, 3, n))
    ref = shapely.distance(shapely.polygons(a), shapely.polygons(b))
    assert (ref == 0).any() and (ref > 0).any()
    np.testing.assert_allclose(_rect_distance(a, b), ref, atol=1e-9)


def test_leader_kernel_distance_matches_the_numpy_rectangle_distance():
    from core.proposals import _box_distance, _rect_distance

    rng = np.random.default_rng(5)
    n = 400
    a = box_corners(rng.uniform(-6, 6, (n, 2)), rng.uniform(-np.pi, np.pi, n), 4.8, 2.0)
    b = box_corners(rng.uniform(-6, 6, (n, 2)), rng.uniform(-np.pi, np.pi, n), rng.uniform(0.5, 5, n), 1.8)
    want = _rect_distance(a, b)
    got = np.array([_box_distance(a[i], b[i]) for i in range(n)])
    np.testing.assert_allclose(got, want, atol=1e-9)
    assert (want == 0).any() and (want > 0).any()  # both overlapping and separate pairs


def test_box_to_polygon_kernel_distance_matches_shapely():
    """The unroll kernel's obstacle distance (red-light connectors) against shapely.distance: concave
    polygons, a polygon with a hole, a multi-polygon, a polygon inside the box and the box inside one."""
    import shapely

    from core.proposals import _box_polygon_distance, _polygon_rings

    ring = np.array([[0, 0], [10, 0], [10, 10], [6, 10], [6, 3], [4, 3], [4, 10], [0, 10]], float)  # a U
    polys = [
        shapely.Polygon(ring),
        shapely.Polygon([[-20, -20], [20, -20], [20, 20], [-20, 20]], [[[-3, -3], [3, -3], [3, 3], [-3, 3]]]),
        shapely.MultiPolygon([shapely.Polygon(ring + 15), shapely.box(-14, -14, -12, -12)]),
        shapely.box(0.2, 0.2, 0.4, 0.5),  # small: lies inside boxes near the origin
        shapely.MultiPolygon([shapely.box(30, 30, 31, 31), shapely.box(0.3, 0.3, 0.5, 0.4)]),  # 2nd part inside
    ]
    verts, starts, rings = _polygon_rings(polys)
    rng = np.random.default_rng(3)
    n = 300
    boxes = box_corners(rng.uniform(-16, 24, (n, 2)), rng.uniform(-np.pi, np.pi, n), 4.8, 2.0)
    boxes[:20] = box_corners(rng.uniform(-0.5, 1.0, (20, 2)), rng.uniform(-np.pi, np.pi, 20), 4.8, 2.0)
    for o, poly in enumerate(polys):
        want = shapely.distance(shapely.polygons(boxes), poly)
        got = np.array([_box_polygon_distance(bx, verts, starts, rings[o], rings[o + 1]) for bx in boxes])
        np.testing.assert_allclose(got, want, atol=1e-9, err_msg=f"polygon {o}")
        assert (want == 0).any() and (want > 0).any()


def test_box_to_polygon_distance_skips_far_edges_without_changing_a_bit():
    """The kernel skips a polygon edge whose bounding box is farther than the nearest distance found so far; the
    answer equals, bit for bit, the unskipped scan (kept here as the reference) on ~100-vertex polygons, for boxes
    far, near, touching and overlapping."""
    import numba
    import shapely

    from core import proposals as P

    @numba.njit
    def unskipped(box, verts, starts, r0, r1):  # the kernel before the skip
        for i in range(4):
            if P._inside_rings(box[i, 0], box[i, 1], verts, starts, r0, r1):
                return 0.0
        best = np.inf
        for r in range(r0, r1):
            for j in range(starts[r], starts[r + 1] - 1):
                x0, y0, x1, y1 = verts[j, 0], verts[j, 1], verts[j + 1, 0], verts[j + 1, 1]
                for i in range(4):
                    ax, ay, bx, by = box[i, 0], box[i, 1], box[(i + 1) % 4, 0], box[(i + 1) % 4, 1]
                    if P._segments_cross(ax, ay, bx, by, x0, y0, x1, y1):
                        return 0.0
                    best = min(best, P._point_segment(ax, ay, x0, y0, x1, y1), P._point_segment(x0, y0, ax, ay, bx, by))
        ring4 = P._box_ring(box)
        for r in range(r0, r1):
            if P._inside_rings(verts[starts[r], 0], verts[starts[r], 1], ring4, P._RING4, 0, 1):
                return 0.0
        return best

    rng = np.random.default_rng(8)
    polys = []
    for c in ((0.0, 0.0), (60.0, 5.0), (-40.0, 30.0)):
        angle = np.sort(rng.uniform(0, 2 * np.pi, 100))
        r = 15.0 * rng.uniform(0.5, 1.0, 100)
        polys.append(shapely.Polygon(np.stack([c[0] + r * np.cos(angle), c[1] + r * np.sin(angle)], -1)))
    verts, starts, rings = P._polygon_rings(polys)
    centres = np.concatenate([rng.uniform(-80, 100, (600, 2)), verts[rng.integers(0, len(verts), 200)]])
    boxes = box_corners(centres, rng.uniform(-np.pi, np.pi, len(centres)), 4.8, 2.0)
    got = np.array(
        [[P._box_polygon_distance(b, verts, starts, rings[o], rings[o + 1]) for o in range(3)] for b in boxes]
    )
    want = np.array([[unskipped(b, verts, starts, rings[o], rings[o + 1]) for o in range(3)] for b in boxes])
    np.testing.assert_array_equal(got, want)
    assert (want == 0).sum() > 50 and (want > 10).sum() > 500


def test_compiled_idm_unroll_equals_the_reference(monkeypatch):
    """Every IDM unroll PDM-Closed and the refine run in a few closed-loop episodes (leaders, red-light
    obstacles, static objects), compiled kernel vs the numpy + shapely reference."""
    import core.pdm_closed as pc
    from core.families import generate_scene
    from core.simulator import SimConfig, simulate

    real = pc.idm_unroll
    calls = {"all": 0, "obstacles": 0}

    def both(*args, **kwargs):
        got = real(*args, **kwargs)
        want = real(*args, **kwargs, compiled=False)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
        calls["all"] += 1
        obstacles = args[7] if len(args) > 7 else kwargs.get("obstacles")
        calls["obstacles"] += bool(obstacles)
        return got

    monkeypatch.setattr(pc, "idm_unroll", both)
    for family, seed in (("narrow_passing", 1000000), ("lead_brake", 1000001)):
        simulate(generate_scene(family, seed), PDMClosedPlanner(), SimConfig(mode="r", ticks=40))
    lanes = {  # a red connector ahead: an obstacle polygon in the corridor
        "a": straight_lane("a", 0.0, -50.0, 40.0, successors=("c",), roadblock="ra"),
        "c": straight_lane("c", 0.0, 40.0, 60.0, type="connector", predecessors=("a",), successors=("b",)),
        "b": straight_lane("b", 0.0, 60.0, 300.0, predecessors=("c",), roadblock="rb"),
    }
    closed_loop(MapData(lanes=lanes), ego_state(v=8.0), [], 40, route=("a", "c", "b"), lights={"c": LightState.RED})
    assert calls["all"] == 120 and calls["obstacles"] == 40


def test_lane_under_is_lane_at_on_a_lane_and_the_nearest_lane_off_it():
    """lane_under reuses route.lane_at (route ids preferred, then the smaller heading error) and, off
    every lane, falls back to the nearest lane instead of None."""
    from core.route import lane_at, lane_under

    lanes = {  # r0 along +x at y = 0, o0 against it on the same strip, r1 along +x at y = 3.5
        "r0": straight_lane("r0", 0.0, -50.0, 300.0),
        "o0": straight_lane("o0", 0.0, 300.0, -50.0),
        "r1": straight_lane("r1", 3.5, -50.0, 300.0),
    }
    m = MapData(lanes=lanes)
    on = np.array([10.0, 0.2])
    assert lane_under(m, on, 0.0) == lane_at(m, on, 0.0) == "r0"  # smaller heading error
    assert lane_under(m, on, np.pi) == lane_at(m, on, np.pi) == "o0"
    assert lane_under(m, on, np.pi, prefer=("r0",)) == "r0"  # a route lane wins over the heading
    assert lane_at(m, np.array([10.0, 9.0]), 0.0) is None
    assert lane_under(m, np.array([10.0, 9.0]), 0.0) == "r1"  # 3.5 m beyond r1's edge: the nearest lane
    assert lane_under(m, np.array([10.0, -6.0]), 0.0) in ("r0", "o0")  # below the shared strip
