"""Start-up to the first tick and a whole CoPlanner episode, as fresh processes (wall and CPU seconds).

    .venv/bin/python bench/bench_startup.py [--runs 5] [--scenario scenarios/merge.json] [--episode]

Each run starts ``python -m coplanner_viz simulate SCENARIO --ticks 1`` (``--planner idm``, then
``--planner coplanner``) and, with ``--episode``, the whole 150-tick CoPlanner episode, the commands
interleaved run by run. Wall time depends on what else the machine runs; the children's CPU time (user +
sys) is printed beside it. Targets (issue 38): first tick <= 2 s; a 150-tick CoPlanner episode <= 8 s
wall, start-up included. ``python -X importtime -m coplanner_viz simulate ...`` shows where imports go.
COPLANNER_GRAPH=0 in the environment times the torch path (core.graph_denoiser) for comparison.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run(cmd: list[str]) -> tuple[float, float]:
    """(wall, CPU) seconds of one child process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(cmd, cwd=ROOT, check=True, stdout=subprocess.DEVNULL, env={**os.environ, "OMP_NUM_THREADS": "1"})
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--scenario", default="scenarios/merge.json")
    ap.add_argument("--episode", action="store_true", help="also the whole 150-tick CoPlanner episode")
    args = ap.parse_args()
    base = [sys.executable, "-m", "coplanner_viz", "simulate", args.scenario]
    cmds = {
        "first tick, idm": base + ["--ticks", "1", "--planner", "idm"],
        "first tick, coplanner": base + ["--ticks", "1", "--planner", "coplanner"],
    }
    if args.episode:
        cmds["150-tick episode, coplanner"] = base + ["--ticks", "150", "--planner", "coplanner"]
    run(cmds["first tick, coplanner"])  # warm the file cache, numba's on-disk cache and the ONNX graph cache
    out: dict[str, list[tuple[float, float]]] = {k: [] for k in cmds}
    for _ in range(args.runs):
        for name, cmd in cmds.items():
            out[name].append(run(cmd))
    print(f"{args.runs} runs each, interleaved; {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")
    for name, xs in out.items():
        wall, cpu = [w for w, _ in xs], [c for _, c in xs]
        print(
            f"  {name:30s} wall {statistics.median(wall):6.2f} s [{min(wall):.2f}-{max(wall):.2f}]   "
            f"CPU {statistics.median(cpu):6.2f} s [{min(cpu):.2f}-{max(cpu):.2f}]"
        )


if __name__ == "__main__":
    main()
