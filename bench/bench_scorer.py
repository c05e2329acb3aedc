"""Bench: PDM scorer, 27 candidates x 81 frames against 32 agents with explicit futures (target <= 10 ms median).

.venv/bin/python bench/bench_scorer.py [--repeats 50]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.datatypes import AgentType, MapData  # noqa: E402
from core.forecast import Forecast  # noqa: E402
from core.scorer import ScoringContext, score_against_futures, score_candidates  # noqa: E402
from core.tracking import simulate_plans  # noqa: E402
from tests.roads import centerline, ego_state, observation, straight_lane  # noqa: E402


def road_observation(num_agents: int = 32, seed: int = 0):
    """A 4-lane road (2 each way), ego at 10 m/s in lane r0, agents all around it within 50 m."""
    rng = np.random.default_rng(seed)
    lanes = {
        "r0": straight_lane("r0", 0.0, -100.0, 400.0, roadblock="rb"),
        "r1": straight_lane("r1", 3.5, -100.0, 400.0, roadblock="rb"),
        "o0": straight_lane("o0", 7.0, 400.0, -100.0, roadblock="ob"),
        "o1": straight_lane("o1", 10.5, 400.0, -100.0, roadblock="ob"),
    }
    agents = []
    for i in range(num_agents):
        lane = rng.integers(0, 4)
        x = rng.uniform(-40.0, 45.0)
        if lane == 0 and -12 < x < 14:
            x += 28.0
        agents.append((f"a{i}", AgentType.VEHICLE, x, 3.5 * lane, 0.0 if lane < 2 else np.pi, rng.uniform(0.0, 12.0)))
    return observation(MapData(lanes=lanes), ego_state(v=10.0), agents, route=("r0", "r1"))


def scene(num_agents: int = 32, frames: int = 81, seed: int = 0):
    """Observation, explicit-future forecast and 27 tracked candidates (3 offsets x 9 speed profiles)."""
    rng = np.random.default_rng(seed + 1)
    obs = road_observation(num_agents, seed)
    ego = obs.ego_state
    cv = Forecast.constant_velocity(obs, frames)
    wiggle = rng.normal(0.0, 0.3, (cv.num_agents, 1, 2)) * np.linspace(0, 1, frames)[None, :, None] ** 2
    poses = cv.poses.copy()
    poses[..., :2] += wiggle * 4.0
    fc = Forecast.with_explicit(obs, cv.ids, poses, frames)
    # 27 candidates: 3 lateral offsets x 9 speed profiles, tracked like real plans
    t = np.arange(frames) * 0.1
    plans = []
    for dy in (-1.0, 0.0, 1.0):
        for acc in np.linspace(-2.0, 1.0, 9):
            v = np.clip(10.0 + acc * t, 0.0, None)
            s = np.concatenate([[0.0], np.cumsum(v[:-1] * 0.1)])
            ramp = np.clip(t / 3.0, 0, 1)
            plans.append(np.stack([s, dy * ramp, np.zeros(frames)], -1))
    states = simulate_plans(ego, np.array(plans))
    ctx = ScoringContext.from_observation(obs, centerline(0.0, -100.0, 400.0))
    return states, fc, ctx


def median_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=50)
    args = ap.parse_args()
    states, fc, ctx = scene()
    res = score_candidates(states, fc, ctx)
    print(
        f"candidates {states.shape}, agents {fc.num_agents}, totals min/max {res.total.min():.3f}/{res.total.max():.3f}"
    )
    print(
        f"score_candidates 27x81 vs 32 explicit agents: median {median_ms(lambda: score_candidates(states, fc, ctx), args.repeats):.2f} ms"
    )
    print(
        f"score_candidates window 40 (PDM_tb 4 s):      median {median_ms(lambda: score_candidates(states, fc, ctx, window=40), args.repeats):.2f} ms"
    )
    futures = [fc] * 8
    ms = median_ms(lambda: score_against_futures(states, futures, ctx), max(args.repeats // 5, 5))
    print(f"score_against_futures 27 x 8 futures:         median {ms:.2f} ms")


if __name__ == "__main__":
    main()
