"""Figure: is CoPlanner's generated ego slow on the real logs? (issue 35, the w/o-refine gap)

    .venv/bin/python experiments/real_ego_speed.py [--ticks 0,40] [--horizon 4]

On each real log's own replay (expert, NR: every observation is the logged state), at the given ticks,
one CoPlanner tick (no refine) is planned; the distance covered in the next ``--horizon`` seconds by the
generated ego (mean over the kept K x N branches) and by the candidate Stage 2 chose is divided by the
logged expert's. Ratios well below 1 where the expert drives on are the generator's domain gap: it was
trained on procedural scenes only. Ticks where the expert covers under 2 m are skipped (no ratio).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from coplanner_viz.real_logs import real_items  # noqa: E402
from core.baselines import ExpertPlanner  # noqa: E402
from core.coplanner import CoPlanner, CoPlannerConfig  # noqa: E402
from core.datatypes import DT  # noqa: E402
from core.scenario import load_scene  # noqa: E402
from core.simulator import SimConfig, Simulation  # noqa: E402
from experiments.ego_speed import travelled  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--ticks", default="0,40")
    ap.add_argument("--horizon", type=float, default=4.0)
    args = ap.parse_args()
    ticks = [int(t) for t in args.ticks.split(",")]
    h = int(round(args.horizon / DT))
    planner = CoPlanner(CoPlannerConfig())
    rows = []
    print("| log | tick | expert [m] | generated / expert | chosen / expert |")
    print("|---|---|---|---|---|")
    for item in real_items():
        scene = load_scene(item)
        sim = Simulation(scene, ExpertPlanner(), SimConfig(mode="nr", ticks=max(ticks) + 1))
        planner.reset(scene)
        for tick in range(max(ticks) + 1):
            if tick in ticks:
                rec = planner.plan(sim.observation()).info["record"]
                exp = float(travelled(scene.ego.track.xy[scene.start_frame + tick :], h))
                if rec.chosen is not None and exp >= 2.0:
                    kept = rec.branches[np.flatnonzero(rec.kept)]  # (K', N, A, T + 1, 3)
                    gen = float(travelled(kept[:, :, 0], h).mean()) / exp
                    chosen = float(travelled(rec.candidates[rec.chosen][None], h)[0]) / exp
                    rows.append((gen, chosen))
                    print(f"| {scene.name} | {tick} | {exp:.1f} | {gen:.2f} | {chosen:.2f} |", flush=True)
            sim.step()
    a = np.array(rows)
    print(
        f"\nmean over {len(a)} (log, tick): generated / expert {a[:, 0].mean():.2f}, chosen / expert {a[:, 1].mean():.2f}"
    )


if __name__ == "__main__":
    main()
