"""Closed-loop simulator: log shapes, observer events, NR vs R agents, baseline planners."""

from pathlib import Path

import numpy as np
import pytest

from core.baselines import PLANNERS, ConstantVelocityPlanner
from core.datatypes import PlanResult, StateIndex
from core.simulator import PlanError, SimConfig, SimObserver, Simulation, simulate
from tests.scene_builders import straight_road_scene


class Recorder(SimObserver):
    def __init__(self):
        self.events = []

    def on_start(self, sim):
        self.events.append(("start", sim.tick))

    def on_tick_start(self, sim, tick, obs):
        self.events.append(("tick", tick))

    def on_plan(self, sim, tick, obs, plan, wall_s):
        self.events.append(("plan", tick))

    def on_state(self, sim, tick):
        self.events.append(("state", tick))

    def on_end(self, sim, log):
        self.events.append(("end", log.num_ticks))


def test_log_shapes_and_event_order():
    scene = straight_road_scene(agents=(("a", 40.0, 3.6, 8.0),))
    rec = Recorder()
    log = simulate(scene, ConstantVelocityPlanner(), SimConfig(ticks=5), observers=[rec])
    assert log.ego_states.shape == (6, 11)
    assert log.agents.xy.shape == (6, 1, 2)
    assert len(log.plans) == 5 and log.plans[0].shape == (81, 3)
    assert rec.events[:4] == [("start", 0), ("tick", 0), ("plan", 0), ("state", 1)]
    assert rec.events[-1] == ("end", 5)


def test_default_run_is_150_ticks_and_constant_velocity_keeps_speed():
    scene = straight_road_scene(ego_speed=10.0)
    log = simulate(scene, ConstantVelocityPlanner())
    assert log.num_ticks == 150
    assert np.allclose(log.ego_states[:, StateIndex.VX], 10.0, atol=1e-6)
    assert log.ego_states[-1, 0] - log.ego_states[0, 0] == pytest.approx(150.0, abs=1e-6)


def test_nr_replays_the_log_and_r_reacts_to_the_ego():
    # a follower 35 m behind a standing ego: replayed in NR it drives through, in R it stops
    scene = straight_road_scene(ego_speed=0.0, agents=(("follower", -60.0, 0.0, 8.0),))

    class Stand:
        name = "stand"

        def reset(self, scene):
            pass

        def plan(self, obs):
            return PlanResult(np.repeat(obs.ego_state[None, :3], 81, 0))

    nr = simulate(scene, Stand(), SimConfig(mode="nr"))
    r = simulate(scene, Stand(), SimConfig(mode="r"))
    ego_rear_x = nr.ego_states[-1, 0]
    assert nr.agents.xy[-1, 0, 0] > ego_rear_x  # passed through the ego: log replay ignores it
    gap = ego_rear_x - (r.agents.xy[-1, 0, 0] + 2.4)
    assert 0.3 < gap < 4.0  # IDM follower stopped behind the ego's rear bumper region
    assert np.hypot(*r.agents.velocity[-1, 0]) < 0.2


def test_replan_and_reset():
    scene = straight_road_scene()
    sim = Simulation(scene, PLANNERS["idm"](), SimConfig(ticks=3))
    first = sim.plan().trajectory
    again = sim.plan().trajectory
    assert np.allclose(first, again) and sim.tick == 0
    sim.step()
    assert sim.tick == 1
    sim.reset()
    assert sim.tick == 0 and len(sim.plans) == 0
    log = sim.run()
    assert log.num_ticks == 3


def test_bad_plan_is_rejected():
    class Broken:
        name = "broken"

        def reset(self, scene):
            pass

        def plan(self, obs):
            return PlanResult(np.full((81, 3), np.nan))

    with pytest.raises(PlanError, match="broken.*NaN"):
        simulate(straight_road_scene(), Broken(), SimConfig(ticks=2))


def test_unknown_mode():
    with pytest.raises(ValueError, match="mode: unknown value 'x'"):
        SimConfig(mode="x")


CURATED = sorted((Path(__file__).resolve().parents[1] / "scenarios").glob("*.json"))


@pytest.mark.parametrize("path", CURATED, ids=[p.stem for p in CURATED])
def test_every_curated_scenario_simulates(path):
    from core.metrics import compute_metrics
    from core.scenario import load_scene

    scene = load_scene(path)
    expert = compute_metrics(simulate(scene, PLANNERS["expert"](), SimConfig(mode="nr")))
    assert expert.score >= 0.9, expert.metrics
    for mode in ("nr", "r"):
        log = simulate(scene, PLANNERS["idm"](), SimConfig(mode=mode, ticks=30))
        assert log.num_ticks == 30 and np.isfinite(log.ego_states).all()
