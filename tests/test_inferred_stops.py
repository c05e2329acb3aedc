"""Stops the sources do not record, read from the logged ego (core/importers/stops.py), and the ego's
despiked velocity (core/importers/common.py).

Hand-made tracks run everywhere; the real-log checks name their fixtures (tests/real_data.py) and skip
when ../shared/data is absent.
"""

from __future__ import annotations

import numpy as np
import pytest

from core.datatypes import DT, Agent, AgentType, LightState, MapData, Track
from core.importers.common import _median_filter, smoothed_velocity
from core.importers.stops import infer_stops
from tests.real_data import import_fixture
from tests.scene_builders import straight_lane

EGO_LENGTH = 5.0
N = 100


def _map() -> MapData:
    """Lane A (x 0..50) into junction connector J (x 50..70) into lane B."""
    from dataclasses import replace

    a = straight_lane("A", 0.0, 0.0, 50.0, successors=("J",))
    j = replace(straight_lane("J", 0.0, 50.0, 70.0, successors=("B",), predecessors=("A",)), type="connector")
    b = straight_lane("B", 0.0, 70.0, 200.0, predecessors=("J",))
    return MapData(lanes={"A": a, "J": j, "B": b})


def _ego(x: np.ndarray) -> Agent:
    """Ego centre at x (N,) on y = 0; speed from the positions."""
    xy = np.stack([x, np.zeros_like(x)], -1)
    v = np.gradient(xy, DT, axis=0)
    return Agent("ego", AgentType.VEHICLE, EGO_LENGTH, 2.0, Track(xy, np.zeros(len(x)), v, np.ones(len(x), bool)))


def _wait_at(x_stop: float, first: int, last: int) -> np.ndarray:
    """Drive at 5 m/s to x_stop, stand there over frames first..last, drive on."""
    x = np.empty(N)
    x[: first + 1] = x_stop - 5.0 * DT * np.arange(first, -1, -1)
    x[first : last + 1] = x_stop
    x[last:] = x_stop + 5.0 * DT * np.arange(N - last)
    return x


def test_a_wait_at_the_junction_entry_is_red_until_the_ego_moves_on():
    x_stop = 50.0 - EGO_LENGTH / 2 - 1.0  # front 1 m before the connector
    lights, stops = infer_stops(_map(), ("A", "J", "B"), _ego(_wait_at(x_stop, 30, 59)), 20, DT)
    assert [s["lane"] for s in stops] == ["J"]
    # the stand is the frames whose central-difference speed is below 0.3 m/s
    assert stops[0]["first_frame"] == 31 and stops[0]["last_frame"] == 58
    states = lights["J"]
    assert len(states) == N
    assert set(states[:59]) == {LightState.RED} and set(states[59:]) == {LightState.GREEN}
    assert set(lights) == {"J"}  # no other lane gets a light


@pytest.mark.parametrize(
    "x_stop, first, last, why",
    [
        (20.0, 30, 59, "a stand mid-lane, 27 m before the junction: queueing, not a stop line"),
        (60.0, 30, 59, "standing inside the junction"),
        (46.5, 30, 37, "a stand of 0.6 s is no wait"),
        (46.5, 5, 15, "a wait that ends before the simulation starts"),
    ],
)
def test_no_stop_is_inferred_elsewhere(x_stop, first, last, why):
    lights, stops = infer_stops(_map(), ("A", "J", "B"), _ego(_wait_at(x_stop, first, last)), 20, DT)
    assert lights == {} and stops == [], why


def test_the_median_removes_a_two_frame_pose_jump_and_leaves_a_ramp_alone():
    ramp = np.stack([np.linspace(8.0, 6.0, 30), np.zeros(30)], -1)
    np.testing.assert_array_equal(_median_filter(ramp, 7), ramp)
    spiky = ramp.copy()
    spiky[12:14, 0] += 1.6  # scene-0061's ego: 0.33 m too far over two frames
    step = 2.0 / 29  # the ramp's change a frame: the spike only shifts the median by one rank
    assert np.abs(_median_filter(spiky, 7) - ramp).max() <= 2 * step + 1e-12
    # through the velocity estimate: the jump moves every later position by 0.32 m
    x = np.cumsum(np.r_[0.0, np.full(59, 0.8)])
    x[14:] += 0.32
    xy = np.stack([x, np.zeros_like(x)], -1)
    ax_mean = np.gradient(smoothed_velocity(xy, np.ones(60, bool), 5)[:, 0], DT)
    ax_despiked = np.gradient(smoothed_velocity(xy, np.ones(60, bool), 5, despike=7)[:, 0], DT)
    assert np.abs(ax_mean).max() > 3.0 > 0.5 > np.abs(ax_despiked).max()


# ----------------------------------------------------------------- real logs


@pytest.mark.parametrize(
    "name, lane, first, last",
    [
        ("nuscenes-0757", "9148b969-d159-487a-ba18-c7be12234570", 85, 200),  # waits 11.6 s; cross traffic
        ("nuscenes-0553", "9d53c076-881e-477a-b821-d72915420745", 0, 200),  # stands all 20 s at a crosswalk
        ("av2-sensor-7fab2350", "38114428", 99, 114),  # yields 1.6 s to a crossing car
    ],
)
def test_real_waits_at_a_junction_become_red_lights(name, lane, first, last):
    scene = import_fixture(name)
    assert scene.metadata["inferred_stops"] == [{"lane": lane, "first_frame": first, "last_frame": last}]
    assert scene.map.lanes[lane].is_connector and lane in scene.route
    assert scene.traffic_lights[lane][last] == LightState.RED
    if last + 1 < scene.num_frames:
        assert scene.traffic_lights[lane][last + 1] == LightState.GREEN
    assert "red on 1 route connector" in scene.metadata["assumed"]["traffic_lights"]


@pytest.mark.parametrize("name", ["nuscenes-1100", "av2-sensor-adcf7d18", "nuscenes-0061"])
def test_real_waits_elsewhere_infer_nothing(name):
    """scene-1100 stands inside a junction, adcf7d18 15 m before one, scene-0061 never stands."""
    scene = import_fixture(name)
    assert scene.metadata["inferred_stops"] == [] and scene.traffic_lights == {}
    assert scene.metadata["assumed"]["traffic_lights"].startswith("none: every lane")


def test_scene_0061_starts_without_the_pose_jumps_deceleration():
    from core.datatypes import StateIndex
    from core.observation import ego_states_from_log

    scene = import_fixture("nuscenes-0061")
    ax = ego_states_from_log(scene)[scene.start_frame - 5 : scene.start_frame + 6, StateIndex.AX]
    assert np.abs(ax).max() < 1.5, ax  # the 5-frame mean alone gave -3.5 m/s^2 here


def test_pdm_closed_waits_at_scene_0757s_junction_instead_of_entering_the_cross_traffic():
    from core.metrics import compute_metrics
    from core.planners import make_planner
    from core.simulator import SimConfig, simulate

    res = compute_metrics(simulate(import_fixture("nuscenes-0757"), make_planner("pdm-closed"), SimConfig()))
    assert res.metrics["no_ego_at_fault_collisions"] == 1.0 and res.metrics["time_to_collision_within_bound"] == 1.0
    assert res.score > 0.95, res.metrics  # without the inferred light: hit at tick 126, score 0
