"""Scenario loader/validator: round trip, and every bad-input class gives one clear line."""

import json
import subprocess
import sys

import numpy as np
import pytest

from core.scenario import ScenarioError, load_scene, save_scene, scene_from_dict, scene_to_dict
from tests.scene_builders import straight_road_scene


@pytest.fixture()
def good(tmp_path):
    scene = straight_road_scene(agents=(("a1", 30.0, 0.0, 5.0),))
    path = tmp_path / "good.json"
    save_scene(scene, path)
    return path


def _write(tmp_path, data, name="bad.json"):
    p = tmp_path / name
    p.write_text(json.dumps(data) if not isinstance(data, str) else data)
    return p


def test_round_trip(good):
    scene = load_scene(good)
    again = scene_from_dict(scene_to_dict(scene))
    assert again.num_frames == scene.num_frames == 171
    assert again.start_frame == 20
    assert np.allclose(again.agents[0].track.xy, scene.agents[0].track.xy)
    assert again.route == ("l0",)
    assert set(again.map.lanes) == {"l0", "l1"}


def _mutate(good, fn):
    data = json.loads(good.read_text())
    fn(data)
    return data


CASES = [
    ("missing field", lambda d: d["ego"].pop("track"), "ego.track: missing field"),
    (
        "wrong type",
        lambda d: d["agents"][0].__setitem__("length", "long"),
        "agents[0].length: expected a number, got str",
    ),
    ("unknown route lane", lambda d: d.__setitem__("route", ["l0", "nope"]), "route[1]: unknown lane id 'nope'"),
    (
        "short track",
        lambda d: d["agents"][0]["track"].__setitem__("x", d["agents"][0]["track"]["x"][:50]),
        "agents[0].track.x: track shorter than the scene: 50 of 171 frames",
    ),
    (
        "non-monotonic time",
        lambda d: d["timestamps_s"].__setitem__(5, 0.1),
        "timestamps_s[5]: time is not strictly increasing",
    ),
    ("unknown type", lambda d: d["agents"][0].__setitem__("type", "tank"), "agents[0].type: unknown value 'tank'"),
    (
        "unknown successor",
        lambda d: d["map"]["lanes"][0].__setitem__("successors", ["zz"]),
        "map.lanes[0].successors[0]: unknown lane id 'zz'",
    ),
    ("no history", lambda d: d.__setitem__("start_frame", 5), "start_frame: needs >= 20 history frames"),
]


@pytest.mark.parametrize("name,fn,expected", CASES, ids=[c[0] for c in CASES])
def test_bad_input_names_file_field_reason(tmp_path, good, name, fn, expected):
    path = _write(tmp_path, _mutate(good, fn))
    with pytest.raises(ScenarioError) as err:
        load_scene(path)
    msg = str(err.value)
    assert msg.startswith(str(path) + ": ")
    assert expected in msg
    assert "\n" not in msg


def test_nan_is_rejected(tmp_path, good):
    text = good.read_text().replace('"heading":[0.0', '"heading":[NaN', 1)
    path = _write(tmp_path, text)
    with pytest.raises(ScenarioError, match="NaN is not valid JSON"):
        load_scene(path)


def test_malformed_json(tmp_path):
    path = _write(tmp_path, '{"format_version": 1,')
    with pytest.raises(ScenarioError, match=r"malformed JSON at line 1 column \d+"):
        load_scene(path)


def test_missing_file(tmp_path):
    with pytest.raises(ScenarioError, match="file not found"):
        load_scene(tmp_path / "nope.json")


def test_cli_exit_code_two_and_one_line(tmp_path, good):
    path = _write(tmp_path, _mutate(good, lambda d: d.__setitem__("route", ["x"])))
    proc = subprocess.run(
        [sys.executable, "-m", "coplanner_viz", "simulate", str(path), "--planner", "idm"],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "route[0]: unknown lane id 'x'" in lines[0]
    assert "Traceback" not in proc.stderr
