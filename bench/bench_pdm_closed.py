"""Bench: one PDM-Closed tick on a 4-lane road with 20 agents (target <= 40 ms median).

.venv/bin/python bench/bench_pdm_closed.py [--repeats 30] [--agents 20]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

from bench_scorer import road_observation  # noqa: E402

from core.pdm_closed import PDMClosedPlanner  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--agents", type=int, default=20)
    ap.add_argument("--family", default=None, help="use generate_scene(family, 0) at its start frame instead")
    args = ap.parse_args()
    if args.family:
        from core.families import generate_scene
        from core.observation import observation_from_log

        scene = generate_scene(args.family, 0)
        obs = observation_from_log(scene, scene.start_frame)
    else:
        obs = road_observation(args.agents, seed=0)
    planner = PDMClosedPlanner()
    planner.reset(None)
    first = planner.plan(obs)  # iteration 0 builds the centerline and paths
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        res = planner.plan(obs)
        times.append(time.perf_counter() - t0)
    sc = res.info["scores"]
    print(f"agents {obs.agents.num_agents}, chosen {res.info['labels'][res.info['chosen']]!r}, "
          f"score {sc.total[sc.best]:.3f}, brake {first.emergency_brake}")  # fmt: skip
    print(f"PDM-Closed tick (15 proposals, 4 s scored, 8 s output): median {1e3 * np.median(times):.2f} ms")


if __name__ == "__main__":
    main()
