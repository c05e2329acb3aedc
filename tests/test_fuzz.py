"""Fuzzing the scenario loader and everything downstream of a loaded scene.

A seeded mutator (tests/fuzz_mutator.py) damages the 8 curated scenarios; every case must end as a loaded
scene that runs (a few ticks of closed loop and the metrics) or a one-line rejection naming the file: never a
traceback, never past 10 s. bench/fuzz.py runs 5,000 of them. Property tests (hypothesis) put arbitrary JSON
values and numbers into the fields of a good file.
"""

import json
import random
import subprocess
import sys
from collections import Counter

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from core.scenario import ScenarioError, load_scene, save_scene, scene_from_dict
from tests.fuzz_mutator import curated, mutate, run_case
from tests.scene_builders import straight_road_scene

CASES = 300


def test_mutated_curated_scenarios_load_and_run_or_are_rejected_in_one_line(tmp_path):
    rng = random.Random(39)
    bases = curated()
    assert len(bases) == 8
    counts, failures = Counter(), []
    for i in range(CASES):
        text, kind = mutate(rng, rng.choice(bases))
        path = tmp_path / f"case{i}.json"
        path.write_text(text)
        outcome, detail = run_case(
            path, ticks=2, mode=rng.choice(("nr", "r")), planner=rng.choice(("pdm-closed", "idm"))
        )
        counts[outcome] += 1
        if outcome in ("traceback", "hang"):
            failures.append(f"case {i} ({kind}): {outcome}: {detail}")
        path.unlink()
    assert not failures, "\n".join(failures[:5])
    # the mutator must exercise both sides (a mutator that only breaks JSON would test nothing downstream)
    assert counts["accepted"] >= 50 and counts["rejected"] >= 100, counts


def test_cli_ends_with_exit_0_or_2_on_mutated_files(tmp_path):
    rng = random.Random(7)
    bases = curated()
    codes = []
    for i in range(3):
        text, _ = mutate(rng, rng.choice(bases))
        path = tmp_path / f"cli{i}.json"
        path.write_text(text)
        proc = subprocess.run(
            [sys.executable, "-m", "coplanner_viz", "simulate", str(path), "--planner", "idm", "--ticks", "2"],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert proc.returncode in (0, 2), proc.stderr
        assert "Traceback" not in proc.stderr
        if proc.returncode == 2:
            assert len(proc.stderr.strip().splitlines()) == 1 and str(path) in proc.stderr
        codes.append(proc.returncode)
    assert codes


@pytest.fixture(scope="module")
def good_dict():
    return json.loads(json.dumps(_scene_dict()))


def _scene_dict():
    from core.scenario import scene_to_dict

    return scene_to_dict(straight_road_scene(agents=(("a1", 30.0, 0.0, 5.0),)))


# every field the loader reads, as a path into the file
FIELDS = [
    ("dt",),
    ("start_frame",),
    ("timestamps_s",),
    ("route",),
    ("metadata", "name"),
    ("ego", "length"),
    ("ego", "width"),
    ("ego", "wheelbase"),
    ("ego", "rear_axle_to_center"),
    ("ego", "track", "x"),
    ("ego", "track", "vx", 5),
    ("ego", "track", "heading", 0),
    ("agents", 0, "length"),
    ("agents", 0, "type"),
    ("agents", 0, "track", "y", 30),
    ("agents", 0, "track", "valid"),
    ("map", "lanes", 0, "speed_limit"),
    ("map", "lanes", 0, "centerline"),
    ("map", "lanes", 0, "centerline", 3, 0),
    ("map", "lanes", 1, "successors"),
    ("map", "drivable_areas"),
]

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=5),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=3), inner, max_size=3),
    max_leaves=10,
)


def _put(data, path, value):
    node = data
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value


def _load_text(tmp_path, text):
    path = tmp_path / "prop.json"
    path.write_text(text)
    return path, load_scene(path)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(field=st.sampled_from(FIELDS), value=json_values)
def test_any_value_in_any_field_loads_or_names_the_field(tmp_path, good_dict, field, value):
    data = json.loads(json.dumps(good_dict))
    _put(data, field, value)
    path = tmp_path / "prop.json"
    path.write_text(json.dumps(data, allow_nan=True))
    try:
        scene = load_scene(path)
    except ScenarioError as err:
        msg = str(err)
        assert msg.startswith(f"{path}: ") and "\n" not in msg
        return
    # accepted: the values it holds are within the documented ranges
    assert scene.ego.track.speed.max() <= 100.0
    assert abs(scene.ego.track.xy).max() <= 1e6
    assert all(0.1 <= a.length <= 30.0 for a in (scene.ego, *scene.agents))


@settings(max_examples=100, deadline=None)
@given(x=st.floats(-1e6, 1e6), v=st.floats(-100, 100), limit=st.floats(0.0, 70.0, exclude_min=True))
def test_in_range_numbers_are_accepted_and_round_trip(x, v, limit):
    data = _scene_dict()
    data["ego"]["track"]["x"][0] = x
    data["ego"]["track"]["vx"][0] = v
    data["ego"]["track"]["vy"][0] = 0.0
    data["map"]["lanes"][0]["speed_limit"] = limit
    scene = scene_from_dict(data)
    assert scene.ego.track.xy[0, 0] == x and scene.ego.track.velocity[0, 0] == v
    assert scene.map.lanes["l0"].speed_limit == limit


@settings(max_examples=100, deadline=None)
@given(
    x=st.one_of(st.floats(1e6, exclude_min=True), st.floats(max_value=-1e6, exclude_max=True)),
    limit=st.one_of(st.floats(70.0, exclude_min=True), st.floats(max_value=0.0)),
)
def test_out_of_range_numbers_are_rejected(x, limit):
    for key, path, value in (
        (("ego", "track", "x", 0), "ego.track.x[0]", x),
        (("map", "lanes", 0, "speed_limit"), "map.lanes[0].speed_limit", limit),
    ):
        data = _scene_dict()
        _put(data, key, value)
        with pytest.raises(ScenarioError) as err:
            scene_from_dict(data, source="f.json")
        assert str(err.value).startswith(f"f.json: {path}: ")


def test_saved_scene_loads_again(tmp_path):
    path = tmp_path / "s.json"
    save_scene(straight_road_scene(), path)
    assert load_scene(path).num_frames == 171
