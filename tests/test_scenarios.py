"""The curated library: every file loads, its expert is good driving, its route is connected, and the
files are exactly what scenarios/make_curated.py writes."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from core.families import check_expert, classify_outcome
from core.scenario import load_scene

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
FILES = sorted(SCENARIOS.glob("*.json"))
REQUIRED = {
    "merge",
    "unprotected_left",
    "cut_in",
    "lead_brake",
    "pedestrian_crossing",
    "lane_change",
    "signalised_intersection",
    "narrow_passing",
}
MAX_BYTES = 300_000


def _make_curated():
    spec = importlib.util.spec_from_file_location("make_curated", SCENARIOS / "make_curated.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up while the file executes
    spec.loader.exec_module(mod)
    return mod


def test_library_has_the_required_files():
    assert REQUIRED <= {p.stem for p in FILES}


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.stem)
def test_file_loads_and_its_expert_is_valid(path):
    sc = load_scene(path)
    assert path.stat().st_size < MAX_BYTES
    assert sc.name == path.stem and sc.metadata["source"].startswith("curated:")
    assert len(sc.metadata["description"]) > 80
    assert check_expert(sc) == []


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.stem)
def test_route_is_connected(path):
    sc = load_scene(path)
    assert len(sc.route) >= 1
    for a, b in zip(sc.route, sc.route[1:]):
        la, lb = sc.map.lanes[a], sc.map.lanes[b]
        assert b in la.successors or (la.roadblock is not None and la.roadblock == lb.roadblock), (a, b)


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.stem)
def test_logged_decision_matches_its_label(path):
    sc = load_scene(path)
    d = sc.metadata["decisions"][0]
    agent = next(a for a in sc.agents if a.id == d["agent_id"])
    S = sc.start_frame
    assert classify_outcome(sc, d, agent.track.xy[S + 1 : S + 81], S) == d["outcome"]
    assert 0.0 < d["probability"][d["outcomes"][0]] < 1.0


def test_signalised_file_changes_lights_during_the_log():
    sc = load_scene(SCENARIOS / "signalised_intersection.json")
    states = sc.traffic_lights["S_N"]
    assert len({s.value for s in states}) == 3  # green, yellow and red all occur
    assert states[sc.start_frame].value == "green" and states[-1].value == "green"


def test_files_are_exactly_what_make_curated_writes(tmp_path):
    written = _make_curated().main(tmp_path)
    assert {p.name for p in written} <= {p.name for p in FILES}
    for p in written:
        assert p.read_bytes() == (SCENARIOS / p.name).read_bytes(), p.name


def test_narrow_passing_parked_car_is_static_and_in_the_ego_lane():
    sc = load_scene(SCENARIOS / "narrow_passing.json")
    parked = next(a for a in sc.agents if a.id == "parked")
    assert parked.type.value == "static" and np.ptp(parked.track.xy, axis=0).max() == 0.0
    assert sc.map.drivable_areas, "the parking strip must be drivable area"
