"""IDM policy and reactive agents: stopping behind a stopped leader and at a red light."""

import numpy as np
import pytest

from core.agents import IDMAgents
from core.datatypes import DT, Agent, AgentType, LightState, MapData, Scene
from core.idm import AGENT_IDM, idm_accel
from tests.scene_builders import const_track, straight_lane, straight_road_scene


def test_idm_free_road_and_standstill():
    # free road far below the target: full acceleration; at target with a huge gap: ~0
    assert idm_accel(0.0, 10.0, 1e6, 0.0) == pytest.approx(AGENT_IDM.accel_max)
    assert idm_accel(10.0, 10.0, 1e6, 10.0) == pytest.approx(0.0, abs=1e-3)
    # hand-computed: v=5, v0=10, gap=20, leader 5 -> s* = 1 + 7.5 = 8.5
    expected = 1.0 * (1 - (0.5) ** 4 - (8.5 / 20.0) ** 2)
    assert idm_accel(5.0, 10.0, 20.0, 5.0) == pytest.approx(expected)
    assert idm_accel(10.0, 10.0, 0.5, 0.0) == pytest.approx(-AGENT_IDM.decel_max)


def test_idm_agent_stops_behind_stopped_leader():
    # follower at 10 m/s, 60 m behind a stopped car (both vehicles, reactive mode); ego far away in lane l1
    scene = straight_road_scene(ego_speed=0.0, agents=(("follower", 0.0, 0.0, 10.0), ("stopped", 80.0, 0.0, 0.0)))
    scene = _with_ego_at(scene, 40.0, 3.6)
    agents = IDMAgents(scene)
    stopped = next(a for a in agents.agents if scene.agents[a.index].id == "stopped")
    stopped.v_target = 1e-3  # keep the leader at rest
    for _ in range(150):
        agents.step(np.array([40.0, 3.6]), 0.0, 0.0)
    f = agents.frame()
    gap = f.xy[1, 0] - f.xy[0, 0] - 4.8
    assert 0.5 < gap < 3.0  # stopped at about the minimum gap (1 m), no overlap
    assert np.hypot(*f.velocity[0]) < 0.1


def test_idm_agent_stops_at_red_light():
    lanes = {
        "l0": straight_lane("l0", 0.0, -100.0, 100.0, speed_limit=12.0, successors=("c0",)),
        "c0": straight_lane(
            "c0", 0.0, 100.0, 130.0, speed_limit=12.0, type="connector", predecessors=("l0",), successors=("l2",)
        ),
        "l2": straight_lane("l2", 0.0, 130.0, 400.0, speed_limit=12.0, predecessors=("c0",)),
        "side": straight_lane("side", 10.0, -300.0, 300.0),
    }
    frames = 171
    car = Agent("car", AgentType.VEHICLE, 4.8, 2.0, const_track(20.0, 0.0, 10.0, frames))
    ego = Agent("ego", AgentType.VEHICLE, 5.176, 2.297, const_track(-200.0, 10.0, 0.0, frames))
    scene = Scene(
        name="red",
        dt=DT,
        start_frame=20,
        map=MapData(lanes=lanes),
        route=("side",),
        ego=ego,
        agents=(car,),
        traffic_lights={"c0": tuple([LightState.RED] * frames)},
    )
    agents = IDMAgents(scene)
    for _ in range(150):
        agents.step(np.array([60.0, 10.0]), 0.0, 0.0)
    f = agents.frame()
    front = f.xy[0, 0] + 2.4
    assert 90.0 < front <= 100.0
    assert np.hypot(*f.velocity[0]) < 0.1


def _with_ego_at(scene, x, y):
    from dataclasses import replace

    return replace(scene, ego=replace(scene.ego, track=const_track(x, y, 0.0, scene.num_frames)))


def test_scalar_idm_equals_vector_idm():
    from core.idm import idm_accel_scalar

    rng = np.random.default_rng(1)
    for v, vt, gap, vl in rng.uniform([0, 1, 0, 0], [20, 20, 80, 20], (50, 4)):
        assert idm_accel_scalar(v, vt, gap, vl) == pytest.approx(float(idm_accel(v, vt, gap, vl)))
