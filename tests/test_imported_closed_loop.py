"""Imported real logs are first-class scenes: the expert scores >= 0.90 CLS-NR, planners run in NR and R.

Every fixture of ../shared/data is named in tests/real_data.py (extra/ included). One log falls short of
0.90 because of the recording itself, and the test says how: nuScenes scene-0061's driver passes static
objects 1.4 m to the side at 4.4 m/s (TTC 0.8 s < 0.95 s). (Its longitudinal jerk came from a 0.33 m
pose jump at the start, which the ego's despiked velocity now removes: tests/test_inferred_stops.py.)
"""

import pytest

from core.metrics import compute_metrics
from core.planners import make_planner
from core.scenario import scene_from_dict, scene_to_dict
from core.simulator import SimConfig, simulate
from tests.real_data import FIXTURES, import_fixture

DATA_LIMITED = {"nuscenes-0061": {"time_to_collision_within_bound"}}


def _scene(name):
    return scene_from_dict(scene_to_dict(import_fixture(name)))  # through the file format, as a user would


@pytest.mark.parametrize("name", sorted(FIXTURES))
def test_expert_scores_well_on_real_logs(name):
    res = compute_metrics(simulate(_scene(name), make_planner("expert"), SimConfig(mode="nr")))
    failing = {k for k, v in res.metrics.items() if v < 1.0 and k != "ego_progress_along_expert_route"}
    if name in DATA_LIMITED:
        assert failing == DATA_LIMITED[name], res.metrics  # the recording's, not the importer's
        assert res.metrics["drivable_area_compliance"] == 1.0 and res.metrics["no_ego_at_fault_collisions"] == 1.0
    else:
        assert res.score >= 0.90, res.metrics


@pytest.mark.parametrize("name", sorted(FIXTURES))
@pytest.mark.parametrize("mode", ["nr", "r"])
def test_baselines_run_on_real_logs(name, mode):
    scene = _scene(name)
    for planner in ("constant-velocity", "idm", "pdm-closed"):
        log = simulate(scene, make_planner(planner), SimConfig(mode=mode, ticks=20))
        assert log.num_ticks == 20
        res = compute_metrics(log)
        assert 0.0 <= res.score <= 1.0
