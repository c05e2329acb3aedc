"""CoPlanner speed: median tick (K=3, N=3, 10 solver steps, tracking and scoring included) and a
150-tick closed-loop episode on scenarios/merge.json, with the per-stage split.

    .venv/bin/python bench/bench_coplanner.py [--ticks 150] [--strategy pivot]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from core.coplanner import CoPlanner, CoPlannerConfig
from core.generator import Generator
from core.scenario import load_scene
from core.simulator import SimConfig, simulate

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "merge.json"))
    ap.add_argument("--strategy", default="pivot")
    ap.add_argument("--ticks", type=int, default=150)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1: what each benchmark worker uses)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    gen = Generator.load()
    scene = load_scene(args.scenario)
    for refine in (False, True):
        planner = CoPlanner(CoPlannerConfig(strategy=args.strategy, refine=refine), gen)
        t0 = time.perf_counter()
        log = simulate(scene, planner, SimConfig(mode="nr", ticks=args.ticks))
        wall = time.perf_counter() - t0
        stages = {}
        for rec in planner._history:
            for k, v in rec.timings_ms.items():
                stages.setdefault(k, []).append(v)
        brakes = sum(r.emergency_brake for r in planner._history)
        print(
            f"{planner.name} ({args.strategy}) on {Path(args.scenario).name}: tick median "
            f"{np.median(log.tick_wall_s) * 1e3:.1f} ms (p90 {np.percentile(log.tick_wall_s, 90) * 1e3:.1f}), "
            f"{log.num_ticks}-tick episode {wall:.1f} s, emergency brakes {brakes}"
        )
        print("  stages (median ms): " + ", ".join(f"{k} {statistics.median(v):.1f}" for k, v in stages.items()))


if __name__ == "__main__":
    main()
