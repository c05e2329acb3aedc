"""Foundation figures: expert CLS-NR on the curated scenarios and the val split; IDM closed-loop wall time.

    .venv/bin/python bench/bench_closed_loop.py [--val N]

Prints the expert's CLS-NR per curated scenario and the val mean (>= 0.9 expected: it drives well
by construction), and the median wall time of a 150-tick IDM-planner episode (<= 1 s expected).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

from core.baselines import IDMPlanner
from core.families import generate_scene, split_items
from core.metrics import compute_metrics
from core.planners import make_planner
from core.scenario import load_scene
from core.simulator import SimConfig, simulate

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--val", type=int, default=None, help="number of val scenes (default: the whole split)")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()

    print("expert CLS-NR, curated scenarios")
    curated = sorted((ROOT / "scenarios").glob("*.json"))
    for path in curated:
        scene = load_scene(path)
        res = compute_metrics(simulate(scene, make_planner("expert"), SimConfig(mode="nr")))
        low = {k: round(v, 3) for k, v in res.metrics.items() if v < 1}
        print(f"  {path.name:32s} {res.score:.3f}  {low if low else ''}")

    items = split_items("val", args.val)
    scores = []
    for family, seed in items:
        res = compute_metrics(simulate(generate_scene(family, seed), make_planner("expert"), SimConfig(mode="nr")))
        scores.append(res.score)
    print(f"expert CLS-NR, val ({len(items)} scenes): mean {statistics.mean(scores):.3f}, min {min(scores):.3f}")

    scene = load_scene(ROOT / "scenarios" / "merge.json")
    walls = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        simulate(scene, IDMPlanner(), SimConfig(mode="nr"))
        walls.append(time.perf_counter() - t0)
    print(f"IDM planner, merge.json, 150 ticks NR: median {statistics.median(walls):.2f} s over {args.repeats} runs")


if __name__ == "__main__":
    main()
