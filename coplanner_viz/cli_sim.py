"""Command ``simulate``: one scenario, one planner, one mode (``benchmark``, a split and many planners, is
coplanner_viz.benchmark)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from core.metrics import compute_metrics
from core.planners import make_planner
from core.scenario import load_scene
from core.simulator import SimConfig, Simulation

from .cli_knobs import (
    HelpFormatter,
    add_knob_options,
    add_planner_option,
    add_threads_option,
    apply_threads,
    knobs_from_args,
)
from .errors import UserError
from .progress import TickProgress
from .startup import paused_gc


def add_parser(sub) -> None:
    p = sub.add_parser(
        "simulate",
        help="run one closed-loop episode and print its closed-loop score",
        formatter_class=HelpFormatter,
        description="Run one closed-loop episode and print its closed-loop score and sub-metrics.",
    )
    p.add_argument("scenario", help="scenario .json file")
    add_planner_option(p)
    p.add_argument("--mode", default="nr", help="nr (log-replay agents) or r (reactive IDM agents)")
    p.add_argument("--ticks", type=int, help="number of 0.1 s ticks (default: the whole log, up to 150)")
    p.add_argument(
        "--json",
        action="store_true",
        help="print one JSON object (score, metrics, ticks, wall time, planner median ms a tick) instead of a "
        "table; no progress bar",
    )
    add_threads_option(p)
    add_knob_options(p)
    p.set_defaults(func=cmd_simulate)


def run_episode(
    scenario: str, planner: str, mode: str, ticks: int | None = None, knobs: dict | None = None, progress: bool = False
) -> dict:
    """Simulate one episode and score it: the JSON-ready result of ``simulate``."""
    if mode not in ("nr", "r"):
        raise UserError(f"--mode: unknown value {mode!r} (allowed: nr, r)")
    if ticks is not None and ticks < 1:
        raise UserError(f"--ticks: must be >= 1, got {ticks}")
    scene = load_scene(scenario)
    config = SimConfig(mode=mode, ticks=ticks)
    with TickProgress(progress, scene.name) as bar:
        with paused_gc():  # start-up: the planner's imports (torch), its checkpoint, numba's start (reset)
            plan = make_planner(planner, **(knobs or {}))
            t0 = time.perf_counter()
            sim = Simulation(scene, plan, config, observers=bar.observers())
        log = sim.run()
    wall = time.perf_counter() - t0

    result = compute_metrics(log)
    return {
        "scenario": scene.name,
        "planner": planner,
        "mode": mode,
        "score": float(result.score),
        "metrics": {k: float(v) for k, v in result.metrics.items()},
        "ticks": log.num_ticks,
        "wall_s": round(wall, 3),
        "planner_ms_median": round(float(_median(log.tick_wall_s) * 1e3), 2),
        "details": result.details if hasattr(result, "details") else {},
    }


def _median(x) -> float:
    return float(np.median(x)) if len(x) else 0.0


JSON_FIELDS = ("scenario", "planner", "mode", "score", "metrics", "ticks", "wall_s", "planner_ms_median")


def cmd_simulate(args: argparse.Namespace) -> int:
    knobs = knobs_from_args(args)  # bad knobs fail before the scene loads
    apply_threads(args.threads)
    out = run_episode(args.scenario, args.planner, args.mode, args.ticks, knobs, progress=not args.json)
    if args.json:
        print(json.dumps({k: out[k] for k in JSON_FIELDS}))
        return 0
    print(f"scenario  {out['scenario']}  ({Path(args.scenario).name})")
    print(
        f"planner   {out['planner']}   mode {out['mode']}   ticks {out['ticks']}   wall {out['wall_s']:.2f} s   "
        f"planner median {out['planner_ms_median']:.1f} ms/tick"
    )
    width = max(len(k) for k in out["metrics"])
    for k, v in out["metrics"].items():
        print(f"  {k:<{width}}  {v:6.3f}")
    print(f"  {'score':<{width}}  {out['score']:6.3f}")
    sys.stdout.flush()
    return 0
