"""Imported real logs are first-class scenes: the expert scores >= 0.85 CLS-NR, planners run in NR and R."""

from pathlib import Path

import pytest

from core.metrics import compute_metrics
from core.planners import make_planner
from core.scenario import scene_from_dict, scene_to_dict
from core.simulator import SimConfig, simulate

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
FIXTURES = {
    "av2-sensor": ("av2", DATA / "av2" / "sensor_log_adcf7d18"),
    "av2-forecasting": ("av2", DATA / "av2" / "forecasting_0a1e6f0a"),
    "nuscenes-0553": ("scenarionet", DATA / "scenarionet" / "sd_nuscenes_v1.0-mini_scene-0553.pkl"),
    "nuscenes-1100": ("scenarionet", DATA / "scenarionet" / "sd_nuscenes_v1.0-mini_scene-1100.pkl"),
}


def _scene(name):
    kind, path = FIXTURES[name]
    if not path.exists():
        pytest.skip(f"real-data fixture {path} is absent (see ../shared/data/NOTICE.md)")
    from core.importers import import_av2, import_scenarionet

    scene = (import_av2 if kind == "av2" else import_scenarionet)(path)
    return scene_from_dict(scene_to_dict(scene))  # through the file format, as a user would


@pytest.mark.parametrize("name", sorted(FIXTURES))
def test_expert_scores_well_on_real_logs(name):
    scene = _scene(name)
    res = compute_metrics(simulate(scene, make_planner("expert"), SimConfig(mode="nr")))
    assert res.score >= 0.85, res.metrics


@pytest.mark.parametrize("name", sorted(FIXTURES))
@pytest.mark.parametrize("mode", ["nr", "r"])
def test_baselines_run_on_real_logs(name, mode):
    scene = _scene(name)
    for planner in ("constant-velocity", "idm", "pdm-closed"):
        log = simulate(scene, make_planner(planner), SimConfig(mode=mode, ticks=20))
        assert log.num_ticks == 20
        res = compute_metrics(log)
        assert 0.0 <= res.score <= 1.0
