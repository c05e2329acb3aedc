"""CoPlannerConfig.plan_output: "reference" outputs the chosen ego branch, whose rollout Stage 2 scored."""

from pathlib import Path

import numpy as np
import pytest

from core.coplanner import CoPlanner, CoPlannerConfig
from core.errors import ConfigError
from core.simulator import SimConfig, Simulation
from core.tracking import simulate_plans
from tests.scene_builders import straight_road_scene

CHECKPOINT = Path(__file__).resolve().parents[1] / "core" / "checkpoints" / "G_full.safetensors"


@pytest.fixture(scope="module")
def gen():
    if not CHECKPOINT.exists():
        pytest.skip("no shipped generator checkpoint in core/checkpoints/")
    from core.generator import Generator

    return Generator.load()


def test_reference_output_is_the_branch_whose_rollout_was_scored(gen):
    scene = straight_road_scene(ego_speed=10.0, agents=(("lead", 40.0, 0.0, 8.0),))
    sim = Simulation(scene, CoPlanner(CoPlannerConfig(plan_output="reference"), gen), SimConfig(ticks=2))
    res = sim.plan()
    rec = res.info["record"]
    k, n = rec.chosen
    np.testing.assert_allclose(res.trajectory, rec.branches[k, n, 0])
    # tracking the output from the current state gives exactly the scored candidate (no second tracking)
    np.testing.assert_allclose(simulate_plans(sim.ego_state, res.trajectory[None])[0], rec.candidates[k, n])
    tracked = Simulation(scene, CoPlanner(CoPlannerConfig(), gen), SimConfig(ticks=2)).plan()
    np.testing.assert_allclose(tracked.trajectory, tracked.info["record"].candidates[k, n, :, :3])
    with pytest.raises(ConfigError, match="plan_output"):
        CoPlannerConfig(plan_output="raw")
