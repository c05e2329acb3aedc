"""Features: world-frame invariance, model-unit round trip, training clips (tiny hand-made scene); the numpy
features and cues (the planner's torch-free path), bitwise the torch ones."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from core.datatypes import Agent, AgentType, EgoSpec, Lane, LightState, MapData, Scene, Track
from core.features import (
    BOTTLENECK_DIM,
    DERIVED_AGENT_DIM,
    STOP_LINE_DIM,
    FeatureConfig,
    _np_clamp,
    _np_norm2,
    bottleneck_features,
    build_features,
    build_training_clip,
    collate,
    derived_agent_features,
    from_world,
    stop_line_features,
    to_world,
)
from core.observation import observation_from_log
from core.scenario import load_scene

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = sorted((ROOT / "scenarios").glob("*.json"))
CUES = ((derived_agent_features, DERIVED_AGENT_DIM), (stop_line_features, STOP_LINE_DIM), (bottleneck_features, BOTTLENECK_DIM))  # fmt: skip


def _lane(lid: str, y: float, x0: float = -100.0, x1: float = 200.0, **kw) -> Lane:
    x = np.linspace(x0, x1, 31)
    c = np.stack([x, np.full_like(x, y)], -1)
    return Lane(lid, c, c + [0.0, 1.75], c - [0.0, 1.75], speed_limit=15.0, **kw)


def _track(x0: float, y0: float, v: float, frames: int, stop_at: int | None = None) -> Track:
    speed = np.full(frames, v)
    if stop_at is not None:
        speed[stop_at:] = np.maximum(v - 2.0 * 0.1 * np.arange(1, frames - stop_at + 1), 0.0)
    x = x0 + np.concatenate([[0.0], np.cumsum(speed[:-1] * 0.1)])
    xy = np.stack([x, np.full(frames, y0)], -1)
    vel = np.stack([speed, np.zeros(frames)], -1)
    return Track(xy, np.zeros(frames), vel, np.ones(frames, bool))


def tiny_scene(seed: int = 0, frames: int = 171) -> Scene:
    """Two parallel lanes, the ego and four agents; agent a1 brakes or not (seeded)."""
    rng = np.random.default_rng(seed)
    brake = bool(rng.random() < 0.5)
    lanes = {"l0": _lane("l0", 0.0), "l1": _lane("l1", 3.5)}
    ego = Agent("ego", AgentType.VEHICLE, 5.176, 2.297, _track(0.0, 0.0, 8.0, frames))
    agents = (
        Agent(
            "a1",
            AgentType.VEHICLE,
            4.5,
            2.0,
            _track(25.0 + rng.uniform(-3, 3), 0.0, 8.0, frames, 60 if brake else None),
        ),
        Agent("a2", AgentType.VEHICLE, 4.5, 2.0, _track(-15.0, 3.5, 9.0, frames)),
        Agent("a3", AgentType.PEDESTRIAN, 0.6, 0.6, _track(30.0, 7.0, 1.2, frames)),
        Agent("a4", AgentType.STATIC, 4.0, 2.0, _track(60.0, 7.5, 0.0, frames)),
    )
    return Scene(
        name=f"tiny-{seed}",
        dt=0.1,
        start_frame=20,
        map=MapData(lanes=lanes),
        route=("l0",),
        ego=ego,
        agents=agents,
        traffic_lights={"l1": (LightState.GREEN,) * frames},
        metadata={"decisions": [{"agent_id": "a1", "kind": "brake", "outcome": "brake" if brake else "keep"}]},
    )


def _transform_scene(scene: Scene, angle: float, shift: np.ndarray) -> Scene:
    c, s = np.cos(angle), np.sin(angle)
    R = np.array([[c, -s], [s, c]])

    def pts(p):
        return np.asarray(p) @ R.T + shift

    def track(t: Track) -> Track:
        return Track(pts(t.xy), t.heading + angle, t.velocity @ R.T, t.valid)

    lanes = {
        k: Lane(k, pts(v.centerline), pts(v.left_boundary), pts(v.right_boundary), speed_limit=v.speed_limit)
        for k, v in scene.map.lanes.items()
    }
    agent = lambda a: Agent(a.id, a.type, a.length, a.width, track(a.track))  # noqa: E731
    return Scene(
        name=scene.name,
        dt=scene.dt,
        start_frame=scene.start_frame,
        map=MapData(lanes=lanes),
        route=scene.route,
        ego=agent(scene.ego),
        agents=tuple(agent(a) for a in scene.agents),
        traffic_lights=scene.traffic_lights,
    )


def test_features_invariant_to_world_translation_and_rotation():
    scene = tiny_scene(1)
    moved = _transform_scene(scene, 0.9, np.array([1234.5, -987.0]))
    a = build_features(observation_from_log(scene, 40))
    b = build_features(observation_from_log(moved, 40))
    for k, v in a.tensors().items():
        if k != "origin":
            assert torch.allclose(v.float(), getattr(b, k).float(), atol=1e-4), k
    ca, cb = build_training_clip(scene, 40), build_training_clip(moved, 40)
    assert torch.allclose(ca.target, cb.target, atol=1e-4)


def test_features_shapes_masks_and_order():
    cfg = FeatureConfig()
    f = build_features(observation_from_log(tiny_scene(0), 30), cfg)
    assert f.agents.shape == (1, 1 + cfg.num_context_agents, cfg.history_frames, 7)
    assert f.agents_mask[0, :5].all() and not f.agents_mask[0, 5:].any()
    assert f.gen_ids[0][0] == "ego" and set(f.gen_ids[0][1:5]) == {"a1", "a2", "a3", "a4"}
    d = f.gen_current[0, 1:5, :2].norm(dim=-1)
    assert (d[1:] >= d[:-1]).all()  # nearest first
    assert f.gen_mask[0].sum() == 5
    assert f.lanes_mask[0].sum() > 0 and f.route_mask[0].all()
    assert f.lanes_attr[0, f.lanes_mask[0], 2].sum() > 0  # some lane segments are on the route


def test_model_units_round_trip_and_logged_future():
    scene = tiny_scene(2)
    clip = build_training_clip(scene, 50)
    world = to_world(clip.target, clip.features)  # (A, T, 3)
    back = from_world(world, clip.features)
    assert np.allclose(back[clip.valid.numpy()], clip.target.numpy()[clip.valid.numpy()], atol=1e-4)
    j = clip.features.gen_ids[0].index("a1")
    assert np.allclose(world[j, :, :2], scene.agents[0].track.xy[51:131], atol=1e-3)  # box centre of a1
    # zero model units = constant velocity in the agent's own frame
    zero = to_world(np.zeros((11, 80, 4)), clip.features)
    k = clip.features.gen_ids[0].index("a2")
    assert np.allclose(zero[k, -1, 0] - zero[k, 0, 0], 9.0 * 7.9, atol=1e-3)


def test_to_world_of_some_agents_and_frames_equals_the_full_conversion_there():
    """The debugger converts only the frames and agents it logs: bitwise the full conversion's xy there, over
    leading batch dims too."""
    scene = tiny_scene(2)
    clip = build_training_clip(scene, 50)
    x = np.random.default_rng(0).normal(size=(2, 3, 11, 80, 4)).astype(np.float32)  # (S, B, A, T, D)
    full = to_world(x, clip.features)
    agents, frames = np.array([0, 2, 5]), np.array([0, 12, 24, 79])
    picked = x[:, :, agents][:, :, :, frames]  # the rows and frames of x that the call is told about
    part = to_world(picked, clip.features, agents=agents, frames=frames, heading=False)
    assert part.shape == (2, 3, 3, 4, 2)
    np.testing.assert_array_equal(part, full[:, :, agents][:, :, :, frames, :2])
    np.testing.assert_array_equal(to_world(x[..., frames, :], clip.features, frames=frames), full[..., frames, :])
    np.testing.assert_array_equal(to_world(x, clip.features, frames=np.arange(80)), full)


def test_derived_agent_features_hand_computed():
    """a1 brakes at 2 m/s^2 from frame 60; a2 drives 0.4 m left of lane l1's centre at 9 m/s."""
    scene = tiny_scene(0)
    if scene.metadata["decisions"][0]["outcome"] != "brake":
        scene = tiny_scene(
            next(s for s in range(1, 20) if tiny_scene(s).metadata["decisions"][0]["outcome"] == "brake")
        )
    a2 = scene.agents[1]
    shifted = Track(a2.track.xy + [0.0, 0.4], a2.track.heading, a2.track.velocity, a2.track.valid)
    scene = Scene(
        **{
            **scene.__dict__,
            "agents": (scene.agents[0], Agent("a2", AgentType.VEHICLE, 4.5, 2.0, shifted), *scene.agents[2:]),
        }
    )
    f = build_features(observation_from_log(scene, 75))  # 1.5 s into a1's braking
    d = derived_agent_features(f)[0]  # (Na, 9)
    ids = f.gen_ids[0]
    i1, i2 = ids.index("a1"), ids.index("a2")
    assert d[i1, 2].item() == pytest.approx(-2.0, abs=1e-3)  # m/s^2 over the last second
    assert d[i2, 2].item() == pytest.approx(0.0, abs=1e-4)
    assert d[i2, 3].item() == pytest.approx((9.0 - 8.0) / 5.0, abs=1e-4)  # speed minus the ego's
    assert d[i2, 4].item() == pytest.approx(0.4, abs=1e-3)  # left of l1 (y = 3.5)
    assert d[i2, 7].item() == 1.0 and d[0, 4].item() == pytest.approx(0.0, abs=1e-4)
    assert d[i2, 1].item() == pytest.approx((3.9 - 0.0) / 10.0, abs=1e-3)
    assert (d[~f.agents_mask[0]] == 0).all()  # padding slots stay zero


def _signal_scene(light: LightState) -> Scene:
    """Lane l0 along +x ends at x = 50 (the stop line), connector c0 (signalised) goes on to x = 80 with l1
    after it; l2 runs the other way at y = 6. The ego (4.8 m long) drives at 10 m/s, a1 at 8 m/s 20 m ahead
    of it, a2 at 5 m/s 3 m to the left of l0 (beyond the 2 m corridor), a3 the other way on l2."""
    from tests.scene_builders import const_track

    lanes = {
        "l0": _lane("l0", 0.0, -100.0, 50.0, successors=("c0",)),
        "c0": _lane("c0", 0.0, 50.0, 80.0, type="connector", predecessors=("l0",), successors=("l1",)),
        "l1": _lane("l1", 0.0, 80.0, 200.0, predecessors=("c0",)),
        "l2": _lane("l2", 6.0, 200.0, -100.0),
    }
    frames = 60
    ego = Agent("ego", AgentType.VEHICLE, 4.8, 2.0, const_track(-30.0, 0.0, 10.0, frames))  # x = -10 at t = 0
    agents = (
        Agent("a1", AgentType.VEHICLE, 4.8, 2.0, const_track(-6.0, 0.0, 8.0, frames)),  # x = 10 at t = 0
        Agent("a2", AgentType.VEHICLE, 4.8, 2.0, const_track(-10.0, 3.0, 5.0, frames)),
        Agent("a3", AgentType.VEHICLE, 4.8, 2.0, const_track(40.0, 6.0, 5.0, frames, heading=np.pi)),
    )
    return Scene(
        name="signal",
        dt=0.1,
        start_frame=20,
        map=MapData(lanes=lanes),
        route=("l0", "c0", "l1"),
        ego=ego,
        agents=agents,
        traffic_lights={"c0": (light,) * frames},
    )


@pytest.mark.parametrize("light", [LightState.GREEN, LightState.YELLOW, LightState.RED])
def test_stop_line_features_hand_computed(light):
    f = build_features(observation_from_log(_signal_scene(light), 20))
    d = stop_line_features(f)[0]  # (Na, 7)
    ids = f.gen_ids[0]
    i1, i2, i3 = (ids.index(a) for a in ("a1", "a2", "a3"))
    onehot = [float(light == s) for s in (LightState.GREEN, LightState.YELLOW, LightState.RED)]
    # a1: box centre x = 10, front bumper 12.4, the line at 50: 37.6 m, 4.7 s at 8 m/s, 64 / 75.2 m/s^2
    assert d[i1].tolist() == pytest.approx([1.0, 37.6 / 50, 4.7 / 5, 64 / 75.2 / 5, *onehot], abs=2e-4)
    # the ego's row is its rear axle, its size the EgoSpec's: centre x = -10, front bumper -10 + 5.176 / 2
    de = 60.0 - EgoSpec().length / 2
    assert d[0].tolist() == pytest.approx([1.0, de / 50, de / 10 / 5, 100 / (2 * de) / 5, *onehot], abs=2e-4)
    assert (d[i2] == 0).all() and (d[i3] == 0).all()  # 3 m off the corridor; driving away from the line
    assert (d[~f.agents_mask[0]] == 0).all()
    # past the line (on the connector), the next point of the connector is the one just ahead
    late = stop_line_features(build_features(observation_from_log(_signal_scene(light), 59)))[0]
    x1 = -6.0 + 8.0 * 5.9 + 2.4  # a1's front bumper at frame 59: 43.6, still before the line
    assert late[ids.index("a1"), 1].item() * 50 == pytest.approx(50.0 - x1, abs=2e-3)


def test_stop_line_features_without_lights_are_zero():
    scene = _signal_scene(LightState.GREEN)
    scene = Scene(**{**scene.__dict__, "traffic_lights": {}})
    f = build_features(observation_from_log(scene, 20))
    assert (stop_line_features(f) == 0).all()


def test_stop_line_features_give_the_signalised_familys_decision_cue():
    """The cue signalised_intersection's p(go) is a function of: the lead's time to its stop line."""
    from core.families import generate_scene

    for seed in range(8):
        scene = generate_scene("signalised_intersection", seed)
        dec = scene.metadata["decisions"][0]
        f = build_features(observation_from_log(scene, scene.start_frame))
        lead = f.gen_ids[0].index(dec["agent_id"])
        t = stop_line_features(f)[0, lead, 2].item() * 5.0
        assert t == pytest.approx(dec["features"]["lead_time_to_line_s"], abs=0.01)


def _bottleneck_scene(ego_speed: float = 10.0) -> Scene:
    """A two-way street (l0 along +x at y = 0, l1 the other way at y = 3.4). At t = 0 (frame 20) the ego's
    centre is at x = -10; p1 is parked at x = 30 reaching into the ego lane (centre y = -1.6, 4 x 1.8 m);
    p2, nearer, is parked properly (y = -3.6); p3 stands behind the ego; a1 comes the other way at 8 m/s
    from x = 70; a2 drives 16.6 m to the side of p1; a3, beyond p1, drives away from it."""
    from tests.scene_builders import const_track

    lanes = {"l0": _lane("l0", 0.0), "l1": _lane("l1", 3.4, 200.0, -100.0)}
    frames = 40
    ego = Agent("ego", AgentType.VEHICLE, 4.8, 2.0, const_track(-10.0 - 2.0 * ego_speed, 0.0, ego_speed, frames))
    agents = (
        Agent("p1", AgentType.VEHICLE, 4.0, 1.8, const_track(30.0, -1.6, 0.0, frames)),
        Agent("p2", AgentType.VEHICLE, 4.0, 1.8, const_track(15.0, -3.6, 0.0, frames)),
        Agent("p3", AgentType.VEHICLE, 4.0, 1.8, const_track(-30.0, 0.0, 0.0, frames)),
        Agent("a1", AgentType.VEHICLE, 4.8, 2.0, const_track(86.0, 3.4, 8.0, frames, heading=np.pi)),
        Agent("a2", AgentType.VEHICLE, 4.8, 2.0, const_track(60.0, 15.0, 5.0, frames, heading=np.pi)),
        Agent("a3", AgentType.VEHICLE, 4.8, 2.0, const_track(40.0, 3.4, 5.0, frames)),  # x = 50 at t = 0
    )
    return Scene(name="bottleneck", dt=0.1, start_frame=20, map=MapData(lanes=lanes), route=("l0",), ego=ego,
                 agents=agents)  # fmt: skip


def test_bottleneck_features_hand_computed():
    f = build_features(observation_from_log(_bottleneck_scene(), 20))
    d = bottleneck_features(f)[0]  # (Na, 6)
    ids = f.gen_ids[0]
    spec = EgoSpec()
    # the bottleneck is p1 (p2 is nearer but 2.7 m from the ego's heading line, beyond its half-width + 0.5;
    # p3 is behind): from the ego's front bumper at -10 + 5.176 / 2 to p1's near end at 28: 35.588 m, 3.5588 s
    d_ego = 28.0 - (-10.0 + spec.length / 2)
    t_ego = d_ego / 10.0
    reach = spec.width / 2 + 0.5 - (1.6 - 0.9)
    assert d[0].tolist() == pytest.approx([1.0, t_ego / 5, 0.0, d_ego / 50, t_ego / 5, reach], abs=2e-4)
    # a1: front bumper at 70 - 2.4 = 67.6 heading -x, p1's near end (for it) at 32: 35.6 m at 8 m/s
    i1 = ids.index("a1")
    assert d[i1].tolist() == pytest.approx([1.0, 4.45 / 5, (4.45 - t_ego) / 5, 35.6 / 50, t_ego / 5, reach], abs=2e-4)
    for other in ("p1", "p2", "p3", "a2", "a3"):  # the bottleneck itself, stationary, off to the side, away
        assert (d[ids.index(other)] == 0).all(), other
    assert (d[~f.agents_mask[0]] == 0).all()


def test_bottleneck_features_without_a_bottleneck_are_zero():
    scene = _bottleneck_scene()
    scene = Scene(**{**scene.__dict__, "agents": tuple(a for a in scene.agents if a.id != "p1")})
    assert (bottleneck_features(build_features(observation_from_log(scene, 20))) == 0).all()  # p2 is off the path


def test_bottleneck_features_give_the_narrow_passing_familys_decision_cues():
    """narrow_passing's p(yield) turns on the oncoming car's and the ego's times to the parked car: the cue
    reads both back where the oncoming car is observed (the report's scored scenes)."""
    from core.families import generate_scene

    checked = 0
    for seed in range(1000000, 1000100):
        scene = generate_scene("narrow_passing", seed)
        dec = scene.metadata["decisions"][0]
        f = build_features(observation_from_log(scene, scene.start_frame))
        if dec["agent_id"] not in f.gen_ids[0]:
            continue  # beyond the feature radius
        d = bottleneck_features(f)[0]
        k = f.gen_ids[0].index(dec["agent_id"])
        assert d[k, 0].item() == 1.0
        assert d[k, 1].item() * 5 == pytest.approx(dec["features"]["oncoming_time_s"], abs=0.06)
        assert d[0, 4].item() * 5 == pytest.approx(dec["features"]["ego_time_s"], abs=0.02)
        checked += 1
    assert checked >= 8


@pytest.mark.parametrize("k", [1.0, 4.0])
def test_model_units_round_trip_in_a_turn(k):
    """Headings that change (a 90-degree left turn of the ego): from_world and to_world invert each other
    for any heading_scale, and the heading channels are k (cos - 1), k sin of the heading change. Until
    2026-12-15 from_world left k out while to_world divided by it: decoded turns came out ~4x too small."""
    from core.families import generate_scene

    cfg = FeatureConfig(heading_scale=k)
    scene = generate_scene("unprotected_left", 5)  # the ego turns left within the 8 s horizon
    frame = scene.start_frame
    clip = build_training_clip(scene, frame, cfg)
    ego_states = np.array(scene.ego.track.heading)
    dpsi = ego_states[frame + 1 : frame + 81] - ego_states[frame]
    assert np.ptp(dpsi) > 1.0  # the scene really turns
    x = clip.target.numpy()
    assert np.allclose(x[0, :, 2], k * (np.cos(dpsi) - 1.0), atol=1e-5)
    assert np.allclose(x[0, :, 3], k * np.sin(dpsi), atol=1e-5)
    world = to_world(clip.target, clip.features, cfg)  # (A, T, 3)
    assert np.allclose(world[0, :, 2], ego_states[frame + 1 : frame + 81], atol=1e-5)
    valid = clip.valid.numpy()
    back = from_world(world, clip.features, cfg)
    assert np.allclose(back[valid], x[valid], atol=1e-4)


# ----------------------------------------------------------------------------- numpy features (no torch)


def assert_bitwise(ref, got, what: str = ""):
    """got (numpy) has ref's dtype, shape and bits (ref: a tensor or array; -0.0 != 0.0 here)."""
    ref = ref.numpy() if isinstance(ref, torch.Tensor) else ref
    assert isinstance(got, np.ndarray), (what, type(got))
    assert (got.dtype, got.shape) == (ref.dtype, ref.shape), what
    u = np.dtype(f"u{ref.itemsize}")
    a, b = np.ascontiguousarray(ref).view(u), np.ascontiguousarray(got).view(u)
    if not np.array_equal(a, b):
        diff = np.abs(ref.astype(np.float64) - got.astype(np.float64))
        pytest.fail(f"{what}: {np.count_nonzero(a != b)} of {a.size} differ, max abs diff {np.nanmax(diff):.3g}")


def assert_numpy_path_matches(obs, cfg: FeatureConfig = FeatureConfig(), what: str = ""):
    """build_features(numpy=True) and the cues of those arrays: bitwise the torch path's, at every agent cut the
    encoder uses (all slots, A, and the runtime's max(valid agents, A))."""
    ft, fn = build_features(obs, cfg), build_features(obs, cfg, numpy=True)
    assert fn.gen_ids == ft.gen_ids
    for k, v in ft.tensors().items():
        assert_bitwise(v, getattr(fn, k), f"{what} {k}")
    A = cfg.num_agents
    for na in (None, A, max(int(fn.agents_mask.sum(1).max()), A)):
        for cue, _ in CUES:
            assert_bitwise(cue(ft, cfg, na), cue(fn, cfg, na), f"{what} {cue.__name__} na={na}")


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_numpy_features_and_cues_are_bitwise_the_torch_ones_on_every_scenario(path):
    scene = load_scene(path)
    for frame in sorted({0, scene.start_frame, scene.start_frame + 15, scene.num_frames // 2, scene.num_frames - 1}):
        assert_numpy_path_matches(observation_from_log(scene, frame), what=f"{path.stem}@{frame}")


def test_numpy_cues_are_bitwise_the_torch_ones_where_they_fire():
    """The hand-made scenes above: a lane cue, stop lines under each light, a bottleneck (and none)."""
    scenes = [(tiny_scene(0), 75), (_bottleneck_scene(), 20), (_bottleneck_scene(3.0), 30)]
    scenes += [(_signal_scene(light), f) for light in (LightState.GREEN, LightState.RED) for f in (20, 59)]
    small = FeatureConfig(num_context_agents=4, num_generated_agents=2, history_frames=5)
    for scene, frame in scenes:
        obs = observation_from_log(scene, frame)
        assert_numpy_path_matches(obs, what=f"{scene.name}@{frame}")
        assert_numpy_path_matches(obs, small, f"{scene.name}@{frame} small")
    red, passing = (observation_from_log(s, 20) for s in (_signal_scene(LightState.RED), _bottleneck_scene()))
    assert stop_line_features(build_features(red, numpy=True))[0, :, 0].any()  # the cues do fire here
    assert bottleneck_features(build_features(passing, numpy=True))[0, :, 0].any()


def test_numpy_features_dtypes_and_shapes():
    cfg = FeatureConfig()
    f = build_features(observation_from_log(tiny_scene(0), 30), cfg, numpy=True)
    A, Na, L, P = cfg.num_agents, 1 + cfg.num_context_agents, cfg.num_lanes, cfg.lane_points
    expect = {
        "agents": ((1, Na, cfg.history_frames, 7), np.float32),
        "agents_attr": ((1, Na, 7), np.float32),
        "agents_mask": ((1, Na), np.bool_),
        "lanes": ((1, L, P, 6), np.float32),
        "lanes_attr": ((1, L, 9), np.float32),
        "lanes_mask": ((1, L), np.bool_),
        "route": ((1, cfg.num_route, cfg.route_points, 4), np.float32),
        "route_mask": ((1, cfg.num_route), np.bool_),
        "gen_current": ((1, A, 5), np.float32),
        "gen_mask": ((1, A), np.bool_),
        "gen_sizes": ((1, A, 2), np.float32),
        "gen_types": ((1, A), np.int64),
        "origin": ((1, 3), np.float64),
    }
    got = {k: (v.shape, v.dtype.type) for k, v in f.tensors().items()}
    assert got == expect and all(isinstance(v, np.ndarray) for v in f.tensors().values())
    assert f.batch_size == 1 and f.gen_ids[0][0] == "ego"
    for cue, dim in CUES:
        for na in (None, A):
            out = cue(f, cfg, na)
            assert isinstance(out, np.ndarray) and out.dtype == np.float32, cue.__name__
            assert out.shape == (1, Na if na is None else na, dim), cue.__name__
    two = collate([f, f])
    assert two.batch_size == 2 and isinstance(two.agents, np.ndarray) and two.gen_ids == f.gen_ids * 2
    for cue, _ in CUES:  # a batch of numpy features: row by row the batch-1 result
        assert_bitwise(np.concatenate([cue(f, cfg)] * 2), cue(two, cfg), cue.__name__)


def test_numpy_cue_ops_are_bitwise_torchs_where_scenes_rarely_go():
    """The two ops whose plain numpy spelling differs from torch's CPU kernels: norm(dim=-1) of 2-vectors (an
    FMA there: sqrt(x * x + y * y) differs in the last bit of ~7% of these) and clamp (np.clip turns -0.0 into
    0.0). The scenes above only reach them through thresholds and argmin ties."""
    rng = np.random.default_rng(0)
    v = (rng.normal(size=(4, 50000, 2)) * np.array([1e-3, 1.0, 50.0, 3e3])[:, None, None]).astype(np.float32)
    v[:, :8] = [[0, 0], [-0.0, 0], [3, 4], [1e-20, 1e-20], [1e-45, 0], [1, 2**-12], [2**-12, 1], [1e18, 1e18]]
    assert_bitwise(torch.from_numpy(v).norm(dim=-1), _np_norm2(v), "norm")
    x = np.concatenate([rng.normal(size=1000) * 8, [-0.0, 0.0, np.nan, -np.inf, np.inf, 3.0, -3.0, 0.5]]).astype(np.float32)  # fmt: skip
    t = torch.from_numpy(x)
    for lo, hi in ((0.0, None), (None, 3.0), (-3.0, 3.0), (0.5, None), (-6, 6)):
        assert_bitwise(t.clamp(lo, hi), _np_clamp(x, lo, hi), f"clamp({lo}, {hi})")


def test_to_world_and_from_world_take_numpy_features():
    """Bitwise the tensor features' conversions: every path of to_world (batch 1 and B, heading or xy only,
    some agents and frames) and from_world."""
    scene = tiny_scene(2)
    obs = [observation_from_log(scene, f) for f in (50, 90)]
    ft, fn = build_features(obs[0]), build_features(obs[0], numpy=True)
    x = np.random.default_rng(0).normal(size=(3, 11, 80, 4)).astype(np.float32)
    agents, frames = np.array([0, 2, 5]), np.array([0, 12, 79])
    picked = x[:, agents][:, :, frames]
    for args, kw in (
        ((x,), {}),
        ((x,), {"heading": False}),
        ((picked,), {"agents": agents, "frames": frames, "heading": False}),
        ((x[..., frames, :],), {"frames": frames}),
    ):
        assert_bitwise(to_world(*args, ft, **kw), to_world(*args, fn, **kw), str(kw))
    world = to_world(x, fn)
    assert_bitwise(from_world(world, ft), from_world(world, fn), "from_world")
    assert np.allclose(from_world(world, fn)[..., :2], x[..., :2], atol=1e-3)  # (x's heading channels are noise)
    bt = collate([build_features(o) for o in obs])
    bn = collate([build_features(o, numpy=True) for o in obs])
    xb = x[:2]  # (B, A, T, D)
    assert_bitwise(to_world(xb, bt), to_world(xb, bn), "batch")
    assert_bitwise(from_world(to_world(xb, bt), bt), from_world(to_world(xb, bn), bn), "batch from_world")


def test_numpy_path_does_not_import_torch():
    """The planner's tick: numpy features of a scene, their cues, to_world and from_world, with torch never
    imported (its import costs 1.1-1.5 s of start-up)."""
    code = """if True:
        import sys
        import numpy as np
        import core.features as F
        assert "torch" not in sys.modules, "import core.features"
        from core.observation import observation_from_log
        from core.scenario import load_scene

        scene = load_scene("scenarios/merge.json")
        f = F.build_features(observation_from_log(scene, scene.start_frame), numpy=True)
        cues = [c(f, F.FeatureConfig(), 11) for c in (F.derived_agent_features, F.stop_line_features, F.bottleneck_features)]
        world = F.to_world(np.zeros((11, 80, 4), np.float32), f)
        F.from_world(world, f)
        F.to_world(np.zeros((2, 11, 80, 4), np.float32), f, heading=False)
        assert "torch" not in sys.modules, "the numpy path"
        print("ok", *(c.shape for c in cues))
    """
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.startswith("ok"), out.stderr[-2000:]
