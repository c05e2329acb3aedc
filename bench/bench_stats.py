"""Bench: what the statistics add to a 1,000-episode benchmark table (target < 5 s).

Times ``write_reports`` on synthetic episodes with and without the statistics (``table_stats``), for two
table shapes of ~1,000 episodes: 5 planners x 2 modes x 100 scenes, and Table I + II's 13 columns x 2
modes x 40 scenes (78 pairs per mode).

.venv/bin/python bench/bench_stats.py
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from coplanner_viz import benchmark  # noqa: E402
from coplanner_viz.stats import table_stats  # noqa: E402


def episodes(planners: int, modes: list[str], scenes: int, seed: int = 0) -> tuple[list[dict], list[str]]:
    rng = np.random.default_rng(seed)
    labels = [f"planner{i}" for i in range(planners)]
    out = []
    for label in labels:
        for mode in modes:
            for s in range(scenes):
                score = float(np.clip(rng.normal(0.9, 0.15), 0, 1))
                out.append(
                    {
                        "scenario": f"scene{s}", "item": f"fam:{s}", "planner": label, "mode": mode,
                        "score": score, "metrics": {"ego_progress_along_expert_route": score},
                        "planner_ms_median": 50.0, "wall_s": 10.0, "weights": "0123456789ab",
                    }
                )  # fmt: skip
    return out, labels


def main() -> None:
    modes = ["nr", "r"]
    for planners, scenes in ((5, 100), (13, 40)):
        eps, labels = episodes(planners, modes, scenes)
        t0 = time.perf_counter()
        table_stats(eps, labels, modes)
        stats_s = time.perf_counter() - t0
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            benchmark.write_reports(eps, Path(d), labels, modes, meta={"split": "synthetic", "command": "x"})
            total_s = time.perf_counter() - t0
        pairs = len(modes) * planners * (planners - 1) // 2
        print(
            f"{len(eps)} episodes ({planners} planners x 2 modes x {scenes} scenes, {pairs} pairs): "
            f"table_stats {stats_s:.2f} s (target < 5 s), whole write_reports {total_s:.2f} s"
        )


if __name__ == "__main__":
    main()
