"""Anchor carry-over (core/carry.py, CoPlannerConfig.carry_anchor): hand-computed shift, and in the planner."""

from pathlib import Path

import numpy as np
import pytest

from core.carry import carried_anchor
from core.coplanner import CoPlanner, CoPlannerConfig, temporal_consistency
from core.simulator import SimConfig, Simulation
from tests.scene_builders import straight_road_scene

CHECKPOINT = Path(__file__).resolve().parents[1] / "core" / "checkpoints" / "G_full.safetensors"


def test_carried_anchor_shifts_by_one_tick_and_fills_new_agents_at_constant_velocity():
    tb = 4
    t = np.arange(tb + 1)
    ego = np.stack([1.0 * t, np.zeros(tb + 1), np.zeros(tb + 1)], -1)  # 1 m per frame along x
    car = np.stack([50.0 - 0.5 * t, 3.5 + 0 * t, np.full(tb + 1, np.pi)], -1)
    prev = np.stack([ego, car])  # rows: ego, "car"
    now = np.array([[1.1, 0.05, 0.0], [49.5, 3.5, np.pi], [20.0, -3.0, 0.0]])  # ego slightly off its plan
    vel = np.array([[10.0, 0.0], [-5.0, 0.0], [2.0, 0.0]])
    out = carried_anchor(prev, ("", "car"), ("", "car", "new"), now, vel, tb)
    assert out.shape == (3, tb + 1, 3)
    np.testing.assert_allclose(out[:, 0], now)  # frame 0 is the current pose
    np.testing.assert_allclose(out[0, 1:, 0], [2.0, 3.0, 4.0, 5.0])  # previous frames 2..4, then extrapolated
    np.testing.assert_allclose(out[1, 1:, 0], [49.0, 48.5, 48.0, 47.5])
    np.testing.assert_allclose(np.abs(out[1, :, 2]), np.pi)
    np.testing.assert_allclose(out[2, :, 0], 20.0 + 2.0 * 0.1 * t)  # not in the previous tick: CV
    np.testing.assert_allclose(out[2, :, 1], -3.0)
    with pytest.raises(ValueError, match="previous anchor"):
        carried_anchor(prev[:, :2], ("", "car"), ("",), now[:1], vel[:1], tb)


@pytest.fixture(scope="module")
def gen():
    if not CHECKPOINT.exists():
        pytest.skip("no shipped generator checkpoint in core/checkpoints/")
    from core.generator import Generator

    return Generator.load()


def test_carry_puts_last_ticks_chosen_anchor_first(gen):
    scene = straight_road_scene(ego_speed=10.0, agents=(("lead", 40.0, 0.0, 8.0),))
    planner = CoPlanner(CoPlannerConfig(carry_anchor=True), gen)
    sim = Simulation(scene, planner, SimConfig(ticks=3))
    sim.step()
    sim.step()
    first, second = planner._history[-2:]
    assert first.chosen is not None and second.anchors.shape[0] == 3
    tb = int(round(first.config["tb"] * 10))
    prev = first.anchors[first.chosen[0]]
    # ego row: previous frames 2..t_b (through the model units and back) as this tick's frames 1..t_b - 1
    np.testing.assert_allclose(second.anchors[0, 0, 1:tb], prev[0, 2:], atol=1e-3)
    assert "consistency_switch_chance" in temporal_consistency(planner._history, tb)
