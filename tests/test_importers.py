"""Importers of real driving logs: AV2 sensor / forecasting, ScenarioNet pickles.

Fixture tests read /work/shared/data (../shared/data from the repo root) and skip when it is
absent; the hand-made logs below (written into tmp_path) run everywhere.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from core.datatypes import DT, LightState
from core.importers import ImporterError, export_scenarionet, import_av2, import_scenarionet
from core.importers.common import ego_inside_fraction, midline, route_coverage
from core.importers.scenarionet import safe_load
from core.scenario import scene_from_dict, scene_to_dict
from tests.real_data import DATA, FIXTURES, fixture, import_fixture

SENSOR = DATA / FIXTURES["av2-sensor-adcf7d18"][1]
FORECAST = DATA / FIXTURES["av2-forecasting-0a1e6f0a"][1]

needs_data = pytest.mark.skipif(
    not DATA.exists(), reason=f"real-data fixtures not found at {DATA} (see shared/data/NOTICE.md)"
)


def _roundtrip(scene):
    """Every imported scene must pass core.scenario validation, through JSON as save_scene writes it."""
    text = json.dumps(scene_to_dict(scene), allow_nan=False)
    return scene_from_dict(json.loads(text), source=scene.name)


def _one_line(err: pytest.ExceptionInfo, name: str) -> str:
    text = str(err.value)
    assert "\n" not in text and name in text, text
    return text


# ------------------------------------------------------------------- a hand-made AV2 sensor log

T0_NS = 315973157959879000  # a real-looking epoch: the grid must not lose ns precision
EGO_SPEED = 5.0  # [m/s] along +y
BOX_IN_EGO = (10.0, 1.0)  # [m] x forward, y left of the ego (clear of the ego box)
BOX_YAW = np.pi / 6  # [rad] in the ego frame


def _write_sensor_log(
    folder: Path, frames: int = 35, drop_sweep: int = 7, lanes: bool = True, box_in_ego=BOX_IN_EGO
) -> Path:
    """Ego driving north (yaw 90 deg) at 5 m/s; one car 10 m ahead, 1 m left; sweeps jittered by ms."""
    import pyarrow as pa
    import pyarrow.feather as feather

    folder.mkdir(parents=True, exist_ok=True)
    jitter_ns = np.array([0] + [(-1) ** k * 2_000_000 for k in range(1, frames)])  # +-2 ms
    sweep_ns = T0_NS + np.arange(frames) * 100_000_000 + jitter_ns
    pose_ns = np.sort(np.concatenate([sweep_ns, sweep_ns + 50_000_000]))  # denser poses, sweeps among them
    t = (pose_ns - T0_NS) * 1e-9
    half = np.sqrt(0.5)
    feather.write_feather(
        pa.table(
            {
                "timestamp_ns": pose_ns,
                "qw": np.full(len(t), half),
                "qx": np.zeros(len(t)),
                "qy": np.zeros(len(t)),
                "qz": np.full(len(t), half),
                "tx_m": np.zeros(len(t)),
                "ty_m": EGO_SPEED * t,
                "tz_m": np.zeros(len(t)),
            }
        ),
        folder / "city_SE3_egovehicle.feather",
    )
    keep = np.arange(frames) != drop_sweep
    n = int(keep.sum())
    feather.write_feather(
        pa.table(
            {
                "timestamp_ns": sweep_ns[keep],
                "track_uuid": ["car-1"] * n,
                "category": ["REGULAR_VEHICLE"] * n,
                "length_m": np.full(n, 4.0),
                "width_m": np.full(n, 1.8),
                "height_m": np.full(n, 1.5),
                "qw": np.full(n, np.cos(BOX_YAW / 2)),
                "qx": np.zeros(n),
                "qy": np.zeros(n),
                "qz": np.full(n, np.sin(BOX_YAW / 2)),
                "tx_m": np.full(n, box_in_ego[0]),
                "ty_m": np.full(n, box_in_ego[1]),
                "tz_m": np.zeros(n),
                "num_interior_pts": np.full(n, 100),
            }
        ),
        folder / "annotations.feather",
    )
    segs = {}
    if lanes:  # one lane northwards, 4 m wide (left of northbound is -x)
        segs["1"] = {
            "id": 1,
            "is_intersection": False,
            "lane_type": "VEHICLE",
            "left_lane_boundary": [{"x": -2.0, "y": -10.0, "z": 0.0}, {"x": -2.0, "y": 40.0, "z": 0.0}],
            "right_lane_boundary": [{"x": 2.0, "y": -10.0, "z": 0.0}, {"x": 2.0, "y": 40.0, "z": 0.0}],
            "successors": [99],  # not in the map: must be dropped
            "predecessors": [],
            "left_neighbor_id": None,
            "right_neighbor_id": None,
        }
    (folder / "map").mkdir(exist_ok=True)
    archive = {"lane_segments": segs, "drivable_areas": {}, "pedestrian_crossings": {}}
    (folder / "map" / "log_map_archive_testlog-0000____TST_city_0.json").write_text(json.dumps(archive))
    return folder


def test_sensor_boxes_go_from_ego_frame_to_world_with_the_same_timestamp_pose(tmp_path):
    scene = import_av2(_write_sensor_log(tmp_path / "log"))
    car = scene.agents[scene.agent_index["car-1"]]
    # hand-computed: ego at (0, 0) with yaw 90 deg; R(90) (10, 1) = (-1, 10); the box yaw 30 turns to 120 deg
    np.testing.assert_allclose(car.track.xy[0], [-1.0, 10.0], atol=1e-9)
    assert car.track.heading[0] == pytest.approx(np.pi / 2 + np.pi / 6)
    # frame 3's sweep is 2 ms early: the box is placed with the pose of that sweep, not of the grid time
    np.testing.assert_allclose(car.track.xy[3], [-1.0, 10.0 + EGO_SPEED * 0.298], atol=1e-6)
    assert (car.length, car.width) == (4.0, 1.8)


def test_sensor_ego_is_the_box_centre_ahead_of_the_rear_axle(tmp_path):
    scene = import_av2(_write_sensor_log(tmp_path / "log"))
    offset = scene.ego_spec.rear_axle_to_center
    grid_t = np.arange(scene.num_frames) * DT
    np.testing.assert_allclose(scene.ego.track.xy[:, 0], 0.0, atol=1e-9)
    np.testing.assert_allclose(scene.ego.track.xy[:, 1], EGO_SPEED * grid_t + offset, atol=1e-6)
    np.testing.assert_allclose(scene.ego.track.velocity[5:-5, 1], EGO_SPEED, atol=1e-6)
    np.testing.assert_allclose(scene.ego.track.heading, np.pi / 2, atol=1e-9)


def test_jittered_sweeps_snap_to_a_01s_grid_and_missing_sweeps_are_invalid(tmp_path):
    scene = _roundtrip(import_av2(_write_sensor_log(tmp_path / "log", frames=35, drop_sweep=7)))
    assert scene.num_frames == 35 and scene.dt == DT and scene.start_frame == 20
    car = scene.agents[scene.agent_index["car-1"]]
    assert not car.track.valid[7] and car.track.valid[np.arange(35) != 7].all()
    assert scene.map.lanes["1"].successors == ()  # the dangling successor 99 is dropped
    assert scene.route == ("1",)
    assert "speed_limits" in scene.metadata["missing"]


def test_an_agent_overlapping_the_ego_at_t0_is_reported(tmp_path):
    clear = import_av2(_write_sensor_log(tmp_path / "clear"))
    assert clear.metadata["overlaps_at_start"] == [] and clear.metadata["overlaps_in_log"] == []
    # 3 m ahead of the rear axle is 1.54 m ahead of the Pacifica's centre: the boxes overlap
    noisy = import_av2(_write_sensor_log(tmp_path / "noisy", box_in_ego=(3.0, 0.0)))
    (hit,) = noisy.metadata["overlaps_at_start"]
    assert hit["id"] == "car-1" and hit["area_m2"] > 1.0
    assert noisy.metadata["overlaps_in_log"] == [{"id": "car-1", "first_frame": 20, "frames": 15}]


def test_a_map_without_lanes_is_refused(tmp_path):
    folder = _write_sensor_log(tmp_path / "log", lanes=False)
    with pytest.raises(ImporterError) as err:
        import_av2(folder)
    assert "no lanes" in _one_line(err, "log_map_archive_testlog")


def test_a_truncated_feather_is_refused(tmp_path):
    folder = _write_sensor_log(tmp_path / "log")
    data = (folder / "annotations.feather").read_bytes()
    (folder / "annotations.feather").write_bytes(data[: len(data) // 2])
    with pytest.raises(ImporterError) as err:
        import_av2(folder)
    assert "unreadable" in _one_line(err, "annotations.feather")


def test_a_log_without_ego_poses_is_refused(tmp_path):
    import pyarrow.feather as feather

    folder = _write_sensor_log(tmp_path / "log")
    table = feather.read_table(folder / "city_SE3_egovehicle.feather")
    feather.write_feather(table.slice(0, 0), folder / "city_SE3_egovehicle.feather")
    with pytest.raises(ImporterError) as err:
        import_av2(folder)
    assert "ego is missing" in _one_line(err, "city_SE3_egovehicle.feather")


def test_missing_folders_and_files_are_one_line_errors(tmp_path):
    with pytest.raises(ImporterError) as err:
        import_av2(tmp_path / "nowhere")
    assert "no such" in _one_line(err, "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ImporterError) as err:
        import_av2(tmp_path / "empty")
    _one_line(err, "empty")
    with pytest.raises(ImporterError) as err:
        import_scenarionet(tmp_path / "none.pkl")
    assert "not found" in _one_line(err, "none.pkl")


def test_a_too_short_log_is_refused(tmp_path):
    with pytest.raises(ImporterError) as err:
        import_av2(_write_sensor_log(tmp_path / "log", frames=25, drop_sweep=3))
    assert "too short" in _one_line(err, "log")


# ------------------------------------------------------------------- lane geometry


def test_centerline_is_the_midline_of_boundaries_resampled_alike():
    left = np.array([[0.0, 1.0], [10.0, 1.0]])
    right = np.array([[0.0, -1.0], [3.0, -1.0], [4.0, -1.0], [10.0, -1.0]])  # other vertex spacing
    centre, left_n, right_n = midline(left, right, spacing=1.0)
    assert centre.shape == left_n.shape == right_n.shape == (11, 2)
    np.testing.assert_allclose(centre[:, 0], np.arange(11.0))
    np.testing.assert_allclose(centre[:, 1], 0.0)
    # a curved lane: midpoints sit between boundaries of different length
    theta = np.linspace(0, np.pi / 2, 30)
    inner = np.stack([5 * np.cos(theta), 5 * np.sin(theta)], -1)
    outer = np.stack([9 * np.cos(theta), 9 * np.sin(theta)], -1)
    centre, _, _ = midline(inner, outer, spacing=1.0)
    np.testing.assert_allclose(np.hypot(centre[:, 0], centre[:, 1]), 7.0, atol=0.05)


# ------------------------------------------------------------------- restricted unpickling


class _Evil:
    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_restricted_unpickler_refuses_code_and_never_runs_it(tmp_path):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pkl"
    # pickle.dumps only records the reference; the file is never loaded with the plain pickle module
    evil.write_bytes(pickle.dumps({"tracks": {}, "map_features": {}, "metadata": _Evil(marker)}, protocol=2))
    with pytest.raises(ImporterError) as err:
        import_scenarionet(evil)
    text = _one_line(err, "evil.pkl")
    assert "refused" in text and "system" in text
    assert not marker.exists()


def test_restricted_unpickler_admits_containers_and_numpy(tmp_path):
    data = {"a": np.arange(3.0), "b": [np.float32(1.5), np.int64(2)], "c": {"s", "t"}, "d": (np.bool_(True),)}
    for protocol in (2, 4, 5):
        path = tmp_path / f"ok{protocol}.pkl"
        path.write_bytes(pickle.dumps(data, protocol=protocol))
        out = safe_load(path)
        np.testing.assert_array_equal(out["a"], data["a"])
        assert out["b"][0] == 1.5 and out["c"] == {"s", "t"}


def test_a_truncated_pickle_is_refused(tmp_path):
    path = tmp_path / "cut.pkl"
    path.write_bytes(pickle.dumps({"a": np.arange(1000.0)}, protocol=4)[:500])
    with pytest.raises(ImporterError) as err:
        import_scenarionet(path)
    assert "truncated" in _one_line(err, "cut.pkl")


# ------------------------------------------------------------------- real fixtures


def _valid_as_saved(scene) -> None:
    """Every drivable area of the scene read back from JSON is a valid polygon (GEOS would raise later)."""
    import shapely

    bad = [d.id for d in scene.map.drivable_areas if not shapely.Polygon(d.polygon).is_valid]
    assert not bad, bad
    shapely.union_all([shapely.Polygon(d.polygon) for d in scene.map.drivable_areas])  # what the metric does


@pytest.mark.parametrize(
    "name, agents, lanes, crosswalks",
    [("av2-sensor-adcf7d18", 146, 180, 11), ("av2-sensor-7fab2350", 114, 163, 11)],  # the 7fab log: 199 less bikes
)
def test_av2_sensor_log_fixtures(name, agents, lanes, crosswalks):
    scene = _roundtrip(import_fixture(name))
    assert scene.num_frames == 156 and scene.start_frame == 20 and scene.num_ticks == 135
    assert (len(scene.agents), len(scene.map.lanes), len(scene.map.crosswalks)) == (agents, lanes, crosswalks)
    assert sum(lane.is_connector for lane in scene.map.lanes.values()) > 0
    assert scene.map.drivable_areas and scene.metadata["dropped"] == {}  # these logs hold no ego cuboid
    _valid_as_saved(scene)
    assert (
        scene.metadata["source"]
        == "argoverse2-sensor:"
        + fixture(name).name.split("_")[-1]
        + {
            "av2-sensor-adcf7d18": "-0510-35b0-a2fa-b4cea13a6d76",
            "av2-sensor-7fab2350": "-7eaf-3b7e-a39d-6937a4c1bede",
        }[name]
    )
    assert scene.metadata["license"] == "CC BY-NC-SA 4.0, Argoverse 2, Argo AI"
    assert {"traffic_lights", "speed_limits", "stop_lines"} <= set(scene.metadata["missing"])
    assert {"traffic_lights", "speed_limits", "stop_lines", "route"} <= set(scene.metadata["assumed"])


def test_av2_forecasting_fixture():
    scene = _roundtrip(import_fixture("av2-forecasting-0a1e6f0a"))
    assert scene.num_frames == 110 and scene.start_frame == 20
    assert len(scene.agents) == 57 and "AV" not in scene.agent_index
    assert len(scene.map.lanes) == 34  # VEHICLE/BUS lanes of 71 segments
    car = next(a for a in scene.agents if a.type.value == "vehicle")
    assert (car.length, car.width) == (4.6, 1.9)  # documented default: the file has no sizes
    assert "box_sizes" in scene.metadata["missing"] and "box_sizes" in scene.metadata["assumed"]


@pytest.mark.parametrize(
    "name, agents, lanes, frames",
    [
        ("nuscenes-0553", 56, 421, 201),
        ("nuscenes-1100", 32, 153, 196),
        ("nuscenes-0061", 225, 460, 191),
        ("nuscenes-0103", 121, 358, 196),
        ("nuscenes-0757", 29, 151, 201),
        ("nuscenes-0796", 51, 276, 196),
    ],
)
def test_scenarionet_fixtures(name, agents, lanes, frames):
    scene = _roundtrip(import_fixture(name))
    assert (len(scene.agents), len(scene.map.lanes), scene.num_frames) == (agents, lanes, frames)
    assert scene.num_ticks == 150
    assert "ego length/width swapped in the source" in scene.metadata["fixed"]
    assert scene.metadata["source_ego_size_m"] == [4.08, 1.73]
    # no limits in nuScenes: the defaults, raised to the recorded driver's top speed (+0.5, rounded up)
    top = float(scene.ego.track.speed[scene.start_frame :].max())
    expect = {15.0, 11.0} | {float(np.ceil(top + 0.5))}
    assert {lane.speed_limit for lane in scene.map.lanes.values()} <= expect
    assert all(lane.speed_limit >= top for lane in scene.map.lanes.values())
    assert sum(len(lane.successors) > 0 for lane in scene.map.lanes.values()) > lanes // 2  # derived links
    assert any("closed road outlines" in d for d in scene.metadata["derived"])  # nuScenes' boundary_N lines
    assert "lane_connectivity" in scene.metadata["assumed"] and "speed_limits" in scene.metadata["assumed"]
    _valid_as_saved(scene)


@pytest.mark.parametrize("name", sorted(FIXTURES))
def test_ego_stays_in_drivable_space_and_on_its_route(name):
    scene = import_fixture(name)
    sim = slice(scene.start_frame, None)
    inside = ego_inside_fraction(scene.map, scene.ego, sim)
    covered = route_coverage(scene.map, scene.route, scene.ego, sim)
    print(f"{name}: ego corners inside {inside:.3f}, route covers {covered:.3f}")
    assert inside == 1.0 and covered >= 0.95  # every logged frame: the drivable area is the source's road
    assert scene.metadata["overlaps_at_start"] == []
    assert not any("drivable area" in w["text"] for w in scene.metadata["import_warnings"])
    route = scene.route
    linked = [b in scene.map.lanes[a].successors for a, b in zip(route, route[1:])]
    assert all(linked) or "av2" not in name, route  # AV2 routes follow the map's connectivity


def test_scenarionet_export_import_round_trip_preserves_tracks(tmp_path):
    scene = import_fixture("nuscenes-1100")
    lane = scene.route[0]
    lights = {lane: tuple([LightState.RED] * 50 + [LightState.GREEN] * (scene.num_frames - 50))}
    scene = replace(scene, traffic_lights=lights)
    export_scenarionet(scene, tmp_path / "out.pkl")
    again = import_scenarionet(tmp_path / "out.pkl")
    _roundtrip(again)
    assert again.metadata["source"] == scene.metadata["source"]
    np.testing.assert_allclose(again.ego.track.xy, scene.ego.track.xy, atol=1e-9)
    assert [a.id for a in again.agents] == [a.id for a in scene.agents]
    for a, b in zip(scene.agents, again.agents):
        assert (a.type, a.length, a.width) == (b.type, b.length, b.width)
        np.testing.assert_array_equal(a.track.valid, b.track.valid)
        np.testing.assert_allclose(a.track.xy, b.track.xy, atol=1e-9)
        np.testing.assert_allclose(a.track.heading, b.track.heading, atol=1e-9)
        np.testing.assert_allclose(a.track.velocity, b.track.velocity, atol=1e-9)
    assert again.traffic_lights == lights
    assert set(again.map.lanes) == set(scene.map.lanes) and again.route == scene.route


@needs_data
def test_a_truncated_parquet_is_refused(tmp_path):
    folder = tmp_path / "fc"
    folder.mkdir()
    src = next(FORECAST.glob("scenario_*.parquet"))
    (folder / src.name).write_bytes(src.read_bytes()[:50_000])
    shutil.copy(next(FORECAST.glob("log_map_archive_*.json")), folder)
    with pytest.raises(ImporterError) as err:
        import_av2(folder)
    assert "unreadable" in _one_line(err, src.name)


@needs_data
def test_a_forecasting_scenario_without_the_av_track_is_refused(tmp_path):
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    folder = tmp_path / "fc"
    folder.mkdir()
    src = next(FORECAST.glob("scenario_*.parquet"))
    table = pq.read_table(src)
    pq.write_table(table.filter(pc.not_equal(table["track_id"], "AV")), folder / src.name)
    shutil.copy(next(FORECAST.glob("log_map_archive_*.json")), folder)
    with pytest.raises(ImporterError) as err:
        import_av2(folder)
    assert "ego is missing" in _one_line(err, src.name)


def test_a_scenarionet_file_without_its_sdc_track_is_refused(tmp_path):
    raw = safe_load(fixture("nuscenes-1100"))
    del raw["tracks"][raw["metadata"]["sdc_id"]]
    (tmp_path / "noego.pkl").write_bytes(pickle.dumps(raw, protocol=4))
    with pytest.raises(ImporterError) as err:
        import_scenarionet(tmp_path / "noego.pkl")
    assert "ego is missing" in _one_line(err, "noego.pkl")


# ------------------------------------------------------------------- a hand-made ScenarioNet file


def _scenarionet_dict(dt: float = 0.5, duration: float = 5.0, lanes: bool = True) -> dict:
    """Ego (Waymo-style centre pose) driving east at 4 m/s; a pedestrian; one lane with polygon only."""
    ts = np.arange(int(round(duration / dt)) + 1) * dt
    n = len(ts)

    def state(x, y, heading, length, width):
        return {
            "position": np.stack([x, y, np.zeros(n)], -1),
            "heading": np.full(n, heading),
            "velocity": np.stack([np.gradient(x, dt), np.gradient(y, dt)], -1),
            "valid": np.ones(n),
            "length": np.full((n, 1), length),
            "width": np.full((n, 1), width),
            "height": np.full((n, 1), 1.5),
        }

    features = {}
    if lanes:
        centre = np.stack([np.linspace(-10, 40, 26), np.zeros(26)], -1)
        poly = np.array([[-10, -1.75], [40, -1.75], [40, 1.75], [-10, 1.75]])
        features["L1"] = {"type": "LANE_SURFACE_STREET", "polyline": centre, "polygon": poly, "speed_limit_kmh": 36.0}
    features["RL"] = {"type": "ROAD_LINE_SOLID_SINGLE_WHITE", "polyline": np.array([[-10, 1.75], [40, 1.75]])}
    return {
        "id": "hand-1",
        "version": "test",
        "length": n,
        "metadata": {"dataset": "waymo", "sdc_id": "sdc", "ts": ts, "sample_rate": dt},
        "tracks": {
            "sdc": {"type": "VEHICLE", "state": state(4.0 * ts, np.zeros(n), 0.0, 1.9, 4.8)},  # swapped
            "ped": {"type": "PEDESTRIAN", "state": state(np.full(n, 10.0), 3.0 + 0.5 * ts, np.pi / 2, 0.6, 0.7)},
        },
        "dynamic_map_states": {},
        "map_features": features,
    }


def test_scenarionet_2hz_time_base_is_resampled_to_10hz(tmp_path):
    path = tmp_path / "hand.pkl"
    path.write_bytes(pickle.dumps(_scenarionet_dict(dt=0.5), protocol=4))
    scene = _roundtrip(import_scenarionet(path))
    assert scene.num_frames == 51 and scene.metadata["source_time_base"] == "resampled to 10 Hz"
    np.testing.assert_allclose(scene.ego.track.xy[:, 0], 4.0 * np.arange(51) * DT, atol=1e-9)  # centre pose
    ped = scene.agents[scene.agent_index["ped"]]
    np.testing.assert_allclose(ped.track.xy[13], [10.0, 3.0 + 0.5 * 1.3], atol=1e-9)
    lane = scene.map.lanes["L1"]
    np.testing.assert_allclose(lane.left_boundary[:, 1], 1.75, atol=1e-9)  # width from the polygon: 3.5 m
    np.testing.assert_allclose(lane.right_boundary[:, 1], -1.75, atol=1e-9)
    assert lane.speed_limit == pytest.approx(10.0)  # 36 km/h from the file (waymo carries real limits)
    assert scene.metadata["fixed"] == ["ego length/width swapped in the source"]
    assert scene.metadata["dropped"] == {"ROAD_LINE_SOLID_SINGLE_WHITE": 1}


def test_scenarionet_map_without_lanes_is_refused(tmp_path):
    path = tmp_path / "nolanes.pkl"
    path.write_bytes(pickle.dumps(_scenarionet_dict(dt=0.1, lanes=False), protocol=4))
    with pytest.raises(ImporterError) as err:
        import_scenarionet(path)
    assert "no lanes" in _one_line(err, "nolanes.pkl")


def test_scenarionet_pickle_of_an_unknown_class_is_refused(tmp_path):
    path = tmp_path / "odd.pkl"
    raw = _scenarionet_dict(dt=0.1)
    raw["metadata"]["when"] = __import__("datetime").date(2020, 1, 1)  # harmless, but not admitted
    path.write_bytes(pickle.dumps(raw, protocol=4))
    with pytest.raises(ImporterError) as err:
        import_scenarionet(path)
    assert "datetime.date" in _one_line(err, "odd.pkl")


# ------------------------------------------------------------------- real-data pitfalls (issue 35 / 39)


def _with_ego_cuboid(src: Path, dst: Path) -> Path:
    """A copy of an AV2 sensor log whose annotations also hold the recording car's own cuboid per sweep,
    as scenario-mining files do: centred 1.4 m ahead of the rear axle, 4.9 m x 2.0 m."""
    import pyarrow as pa
    import pyarrow.feather as feather

    shutil.copytree(src, dst)
    table = feather.read_table(src / "annotations.feather")
    sweeps = np.unique(table.column("timestamp_ns").to_numpy())
    n = len(sweeps)
    ego_rows = {
        "timestamp_ns": sweeps,
        "track_uuid": ["ego-cuboid-0000"] * n,
        "category": ["EGO_VEHICLE"] * n,
        "length_m": np.full(n, 4.9),
        "width_m": np.full(n, 2.0),
        "height_m": np.full(n, 1.6),
        "qw": np.ones(n),
        "qx": np.zeros(n),
        "qy": np.zeros(n),
        "qz": np.zeros(n),
        "tx_m": np.full(n, 1.4),
        "ty_m": np.zeros(n),
        "tz_m": np.zeros(n),
        "num_interior_pts": np.zeros(n, np.int64),
    }
    extra = pa.table({k: pa.array(v, type=table.schema.field(k).type) for k, v in ego_rows.items()})
    feather.write_feather(pa.concat_tables([table.replace_schema_metadata(None), extra]), dst / "annotations.feather")
    return dst


def test_the_egos_own_cuboid_is_not_an_agent(tmp_path):
    folder = _write_sensor_log(tmp_path / "plain")
    plain = import_av2(folder)
    mined = import_av2(_with_ego_cuboid(folder, tmp_path / "mined"))
    assert [a.id for a in mined.agents] == [a.id for a in plain.agents] == ["car-1"]
    assert mined.metadata["dropped"] == {"EGO_VEHICLE": 1}
    assert mined.metadata["overlaps_at_start"] == []


@needs_data
def test_the_egos_own_cuboid_is_dropped_from_a_real_log(tmp_path):
    from core.metrics import compute_metrics
    from core.planners import make_planner
    from core.simulator import SimConfig, simulate

    scene = import_av2(_with_ego_cuboid(SENSOR, tmp_path / "mined"))
    assert len(scene.agents) == 146 and "ego-cuboid-0000" not in scene.agent_index
    assert scene.metadata["overlaps_at_start"] == [] and scene.metadata["overlaps_in_log"] == []
    res = compute_metrics(simulate(scene, make_planner("expert"), SimConfig(mode="nr", ticks=30)))
    assert res.metrics["no_ego_at_fault_collisions"] == 1.0 and res.metrics["time_to_collision_within_bound"] == 1.0


def test_a_waymo_style_scenarionet_file_with_defaultdicts_imports(tmp_path):
    from collections import OrderedDict, defaultdict

    raw = _scenarionet_dict(dt=0.1)
    tracks = defaultdict(dict)  # as ScenarioNet's Waymo converter builds them
    for k, v in raw["tracks"].items():
        tracks[k] = dict(v, metadata=defaultdict(list, {"object_id": [k]}))
    raw["tracks"] = tracks
    raw["map_features"] = defaultdict(dict, raw["map_features"])
    raw["dynamic_map_states"] = defaultdict(dict)
    raw["metadata"] = OrderedDict(raw["metadata"])
    raw["metadata"]["number_summary"] = defaultdict(int, {"num_objects": 2})
    path = tmp_path / "waymo.pkl"
    path.write_bytes(pickle.dumps(raw, protocol=4))
    scene = _roundtrip(import_scenarionet(path))
    assert scene.metadata["dataset"] == "scenarionet-waymo" and [a.id for a in scene.agents] == ["ped"]
    assert scene.map.lanes["L1"].speed_limit == pytest.approx(10.0)


@pytest.mark.parametrize("value", [float("nan"), 1e308])
def test_absurd_map_coordinates_are_refused_naming_the_feature(tmp_path, value):
    raw = _scenarionet_dict(dt=0.1)
    raw["map_features"]["L1"]["polyline"][3, 1] = value
    path = tmp_path / "bad.pkl"
    path.write_bytes(pickle.dumps(raw, protocol=4))
    with pytest.raises(ImporterError) as err:
        import_scenarionet(path)
    assert "map_features['L1'].polyline[3]" in _one_line(err, "bad.pkl")
    folder = _write_sensor_log(tmp_path / "av2")
    archive = next((folder / "map").glob("*.json"))
    text = archive.read_text().replace('"y": 40.0', '"y": NaN' if value != value else '"y": 1e308', 1)
    archive.write_text(text)
    with pytest.raises(ImporterError) as err:
        import_av2(folder)
    assert "not finite or beyond 1e6" in _one_line(err, archive.name)


@pytest.mark.parametrize(("key", "value"), [("position", float("nan")), ("heading", float("inf")), ("velocity", 1e308)])
def test_absurd_track_states_are_refused_naming_the_track_and_frame(tmp_path, key, value):
    """A damaged value in a valid frame (found by bench/fuzz_pickles.py: a NaN position was a GEOS traceback
    in the overlap check) is one line naming the track, the field and the frame."""
    raw = _scenarionet_dict(dt=0.1)
    raw["tracks"]["ped"]["state"][key].reshape(len(raw["tracks"]["ped"]["state"]["valid"]), -1)[7, 0] = value
    path = tmp_path / "bad.pkl"
    path.write_bytes(pickle.dumps(raw, protocol=4))
    with pytest.raises(ImporterError) as err:
        import_scenarionet(path)
    field = {"position": "xy", "heading": "heading", "velocity": "velocity"}[key]
    assert f"tracks['ped'].state.{field}[7]" in _one_line(err, "bad.pkl")


def test_damaged_annotation_files_are_one_line_errors(tmp_path):
    """Seeded byte flips in annotations.feather: each imports or is an ImporterError (pyarrow errors and
    crashes on damaged offsets included: the table is validated before it is read)."""
    folder = _write_sensor_log(tmp_path / "base")
    data = (folder / "annotations.feather").read_bytes()
    rng = np.random.default_rng(0)
    outcomes = {"ok": 0, "refused": 0}
    for _ in range(40):
        b = bytearray(data)
        for pos in rng.integers(0, len(b), rng.integers(1, 9)):
            b[pos] = int(rng.integers(256))
        (folder / "annotations.feather").write_bytes(bytes(b))
        try:
            import_av2(folder)
            outcomes["ok"] += 1
        except ImporterError as err:
            assert "\n" not in str(err)
            outcomes["refused"] += 1
    assert outcomes["refused"] > 0


def test_the_route_goes_on_past_the_logged_path_along_the_straightest_successor():
    from core.datatypes import Lane, MapData
    from core.importers.common import DEFAULT_CONFIG, extend_route
    from tests.scene_builders import straight_lane

    theta = np.linspace(0, np.pi / 2, 20)  # a left turn leaving at x = 50
    turn_c = np.stack([50 + 20 * np.sin(theta), 20 - 20 * np.cos(theta)], -1)
    lanes = {
        "A": straight_lane("A", 0.0, 0.0, 50.0, successors=("T", "S")),
        "S": straight_lane("S", 0.0, 50.0, 100.0, successors=("S2",)),
        "S2": straight_lane("S2", 0.0, 100.0, 200.0),
        "T": Lane("T", turn_c, turn_c, turn_c),
    }
    m = MapData(lanes=lanes)
    # the logged ego stopped at x = 10: 40 m of A are left, so S (50 m) and S2 (100 m) follow
    assert extend_route(m, ("A",), np.array([10.0, 0.0]), DEFAULT_CONFIG) == ("A", "S", "S2")
    # 120 m of road already ahead: nothing is added
    assert extend_route(m, ("S2",), np.array([100.0, 0.0]), DEFAULT_CONFIG) == ("S2",)


@pytest.mark.parametrize("name", sorted(FIXTURES))
def test_real_routes_follow_successor_links(name):
    """Crossing connectors inside intersections must not enter the route (scene-0103 had two 17-25 m
    jumps). nuScenes-0757 keeps one: its derived connectivity has no link where the car drove."""
    scene = import_fixture(name)
    r = scene.route
    unlinked = [(a, b) for a, b in zip(r, r[1:]) if b not in scene.map.lanes[a].successors]
    assert len(unlinked) == (1 if name == "nuscenes-0757" else 0), unlinked
    if unlinked:
        assert any("without a successor link" in w["text"] for w in scene.metadata["import_warnings"])
