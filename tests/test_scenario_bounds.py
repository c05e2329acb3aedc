"""Hostile scenario files: physical bounds, number tokens, nesting and geometry give one line naming the field;
what the loader repairs or accepts runs (a bow-tie drivable area, a lane cycle in reactive mode)."""

import dataclasses
import json

import numpy as np
import pytest

from core.agents import IDMAgents
from core.datatypes import Lane, MapData
from core.metrics import compute_metrics
from core.pdm_closed import PDMClosedPlanner
from core.scenario import MAX_DEPTH, ScenarioError, load_scene, save_scene
from core.simulator import SimConfig, simulate
from tests.scene_builders import straight_road_scene


@pytest.fixture()
def good(tmp_path):
    path = tmp_path / "good.json"
    save_scene(straight_road_scene(agents=(("a1", 30.0, 0.0, 5.0),)), path)
    return path


def _load(tmp_path, good, fn=None, text=None):
    data = json.loads(good.read_text())
    if fn:
        fn(data)
    path = tmp_path / "bad.json"
    path.write_text(text(json.dumps(data)) if text else json.dumps(data))
    return load_scene(path)


def _rejects(tmp_path, good, expected, fn=None, text=None):
    with pytest.raises(ScenarioError) as err:
        _load(tmp_path, good, fn, text)
    msg = str(err.value)
    assert msg.startswith(str(tmp_path / "bad.json") + ": ") and "\n" not in msg
    assert expected in msg, msg


def _ego_track(d):
    return d["ego"]["track"]


BOUNDS = [
    ("ego vx 1e200", lambda d: _ego_track(d)["vx"].__setitem__(3, 1e200), "ego.track.vx[3]: 1e+200 is outside"),
    (
        "speed norm",
        lambda d: (_ego_track(d)["vx"].__setitem__(0, 80.0), _ego_track(d)["vy"].__setitem__(0, 80.0)),
        "ego.track.vx[0]: speed 113.137 m/s",
    ),
    (
        "lane point 1e308",
        lambda d: d["map"]["lanes"][1]["centerline"][2].__setitem__(0, 1e308),
        "map.lanes[1].centerline[2][0]: 1e+308 is outside the valid range [-1e+06, 1e+06] m",
    ),
    ("agent x", lambda d: d["agents"][0]["track"]["x"].__setitem__(0, -2e6), "agents[0].track.x[0]: -2e+06 is outside"),
    (
        "speed limit 1e300",
        lambda d: d["map"]["lanes"][0].__setitem__("speed_limit", 1e300),
        "map.lanes[0].speed_limit: 1e+300 is outside the valid range (0, 70] m/s",
    ),
    (
        "speed limit 0",
        lambda d: d["map"]["lanes"][0].__setitem__("speed_limit", 0),
        "map.lanes[0].speed_limit: 0 is outside",
    ),
    (
        "agent size",
        lambda d: d["agents"][0].__setitem__("length", 0.05),
        "agents[0].length: 0.05 is outside the valid range [0.1, 30] m",
    ),
    ("ego width", lambda d: d["ego"].__setitem__("width", 31), "ego.width: 31 is outside"),
    ("rear axle", lambda d: d["ego"].__setitem__("rear_axle_to_center", 9.0), "ego.rear_axle_to_center: 9 is outside"),
    ("heading", lambda d: _ego_track(d)["heading"].__setitem__(0, 5e3), "ego.track.heading[0]: 5000 is outside"),
    (
        "zero-length centerline",
        lambda d: d["map"]["lanes"][0].__setitem__("centerline", [[1.0, 2.0]] * 5),
        "map.lanes[0].centerline: zero length",
    ),
    ("too many lanes", lambda d: d["map"].__setitem__("lanes", [0] * 10_001), "map.lanes: 10001 lanes, at most 10000"),
    ("too many agents", lambda d: d.__setitem__("agents", [0] * 5_001), "agents: 5001 agents, at most 5000"),
    (
        "long list",
        lambda d: d["map"].__setitem__("crosswalks", [0] * 100_001),
        "map.crosswalks: more than 100000 entries",
    ),
    (
        "collinear polygon",
        lambda d: d["map"].__setitem__("drivable_areas", [{"id": "a", "polygon": [[0, 0], [1, 1], [2, 2]]}]),
        "map.drivable_areas[0].polygon: polygon has no area",
    ),
]


@pytest.mark.parametrize("name,fn,expected", BOUNDS, ids=[b[0] for b in BOUNDS])
def test_out_of_range_values_name_the_field_and_the_range(tmp_path, good, name, fn, expected):
    _rejects(tmp_path, good, expected, fn=fn)


def test_values_at_the_bounds_are_accepted(tmp_path, good):
    def edge(d):
        _ego_track(d)["vx"][0] = 100.0
        _ego_track(d)["vy"][0] = 0.0
        d["map"]["lanes"][0]["speed_limit"] = 70.0
        d["agents"][0]["length"] = 30.0
        d["agents"][0]["width"] = 0.1

    scene = _load(tmp_path, good, edge)
    assert scene.map.lanes["l0"].speed_limit == 70.0 and scene.agents[0].width == 0.1


TOKENS = [
    (
        "NaN names its field",
        lambda t: t.replace('"heading": [0.0', '"heading": [NaN', 1),
        "ego.track.heading[0]: NaN is not valid JSON",
    ),
    (
        "-Infinity",
        lambda t: t.replace('"speed_limit": 15.0', '"speed_limit": -Infinity', 1),
        "map.lanes[0].speed_limit: -Infinity is not valid JSON",
    ),
    (
        "1e400",
        lambda t: t.replace('"width": 2.0', '"width": 1e400', 1),
        "agents[0].width: number 1e400 is beyond the float range",
    ),
    (
        "400-digit integer",
        lambda t: t.replace('"start_frame": 20', '"start_frame": ' + "9" * 400, 1),
        "start_frame: integer literal of 400 digits",
    ),
    (
        "5000-digit integer",
        lambda t: t.replace('"width": 2.0', '"width": ' + "9" * 5000, 1),
        "agents[0].width: integer literal of 5000 digits",
    ),
    (
        "integer beyond a float",
        lambda t: t.replace('"width": 2.0', '"width": 2' + "0" * 308, 1),
        "agents[0].width: number too large for a float",
    ),
]


@pytest.mark.parametrize("name,text,expected", TOKENS, ids=[t[0] for t in TOKENS])
def test_forbidden_number_tokens_name_the_field(tmp_path, good, name, text, expected):
    _rejects(tmp_path, good, expected, text=text)


@pytest.mark.parametrize("depth", [MAX_DEPTH + 1, 1_000, 200_000])
def test_deep_nesting_is_one_line(tmp_path, good, depth):
    nested = "[" * depth + "1" + "]" * depth
    _rejects(
        tmp_path,
        good,
        f"nested deeper than {MAX_DEPTH} levels",
        text=lambda t: t.replace('"source": "test"', '"source": ' + nested, 1),
    )


def test_bow_tie_drivable_area_is_repaired_and_the_episode_scores(tmp_path, good):
    # a square with two corners swapped: make_valid splits it into its two triangles
    bow_tie = [[-20, -10], [60, 10], [60, -10], [-20, 10]]
    scene = _load(tmp_path, good, lambda d: d["map"].__setitem__("drivable_areas", [{"id": "box", "polygon": bow_tie}]))
    ids = [a.id for a in scene.map.drivable_areas]
    assert ids == ["box#0", "box#1"]
    import shapely

    areas = sorted(shapely.Polygon(a.polygon).area for a in scene.map.drivable_areas)
    assert areas == pytest.approx([400.0, 400.0])  # two triangles of base 20 m and height 40 m
    res = compute_metrics(simulate(scene, PDMClosedPlanner(), SimConfig(ticks=3)))
    assert 0.0 <= res.score <= 1.0


def test_reactive_agents_on_a_lane_cycle_with_a_huge_speed_limit_finish(tmp_path):
    # built in code (the loader refuses 1e300): two 10 m lanes forming a loop. Before the cap, path extension
    # went round the loop until it covered 1e300 m * headway and never returned.
    scene = straight_road_scene(agents=(("a1", 15.0, 50.0, 5.0),))
    x = np.linspace(20.0, 30.0, 3)
    c = np.stack([x, np.full(3, 50.0)], -1)
    loop_a = Lane("ca", c, c + [0, 1.8], c - [0, 1.8], successors=("cb",), speed_limit=1e300)
    loop_b = Lane("cb", c[::-1], c[::-1] - [0, 1.8], c[::-1] + [0, 1.8], successors=("ca",), speed_limit=1e300)
    lanes = {"ca": loop_a, "cb": loop_b, **scene.map.lanes}
    scene = dataclasses.replace(scene, map=MapData(lanes=lanes))
    agents = IDMAgents(scene)
    (ag,) = agents.agents
    assert ag.lanes[:3] == ["ca", "cb", "ca"] and len(ag.lanes) == 1 + agents.cfg.max_extend_lanes
    agents.step(np.array([0.0, 0.0]), 0.0, 0.0)
    assert np.isfinite(agents.frame().xy).all()
