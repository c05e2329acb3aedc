"""Soak: many closed-loop episodes in one process; the resident memory must stay flat.

Cycles through the curated scenarios (loaded from file each time), NR and R, PDM-Closed, with a short
CoPlanner episode every ``--coplanner-every`` episodes, and scores each with the metrics. Prints the RSS after
episode 1, 20 and every 20 after, and the growth after the first 20 (the warm-up: JIT compiles, caches,
the generator load); exits 1 if that growth exceeds ``--max-growth``.

    nice python bench/soak.py --episodes 200
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def rss_mib() -> float:
    """Current resident set size [MiB] (not the peak)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--ticks", type=int, default=50, help="ticks per PDM-Closed episode")
    ap.add_argument("--coplanner-every", type=int, default=10, help="every n-th episode is CoPlanner (0: none)")
    ap.add_argument("--coplanner-ticks", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=20, help="growth is measured from this episode on")
    ap.add_argument("--max-growth", type=float, default=0.10)
    args = ap.parse_args()

    import torch

    from core.metrics import compute_metrics
    from core.planners import make_planner
    from core.scenario import load_scene
    from core.simulator import SimConfig, simulate

    torch.set_num_threads(1)
    files = sorted((ROOT / "scenarios").glob("*.json"))
    coplanner = None
    rss, t0 = {}, time.perf_counter()
    for i in range(1, args.episodes + 1):
        scene = load_scene(files[i % len(files)])
        mode = ("nr", "r")[(i // len(files)) % 2]
        if args.coplanner_every and i % args.coplanner_every == 0:
            coplanner = coplanner or make_planner("coplanner", K=2, N=2)  # one generator, reused like a worker
            planner, ticks = coplanner, args.coplanner_ticks
        else:
            planner, ticks = make_planner("pdm-closed"), args.ticks
        compute_metrics(simulate(scene, planner, SimConfig(mode=mode, ticks=ticks)))
        del scene
        gc.collect()
        rss[i] = rss_mib()
        if i == 1 or i % 20 == 0:
            print(f"  episode {i:4d}: RSS {rss[i]:7.1f} MiB  ({time.perf_counter() - t0:6.0f} s)", flush=True)
    base = rss[min(args.warmup, args.episodes)]
    growth = (rss[args.episodes] - base) / base
    peak = max(v for k, v in rss.items() if k >= args.warmup)
    print(
        f"soak: {args.episodes} episodes in {time.perf_counter() - t0:.0f} s; RSS after episode {args.warmup} "
        f"{base:.1f} MiB, at the end {rss[args.episodes]:.1f} MiB (growth {100 * growth:+.1f} %, "
        f"peak after warm-up {peak:.1f} MiB)"
    )
    return 0 if growth <= args.max_growth else 1


if __name__ == "__main__":
    sys.exit(main())
