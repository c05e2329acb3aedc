"""Commands ``simulate`` (one scenario, one planner, one mode) and ``benchmark`` (a split, many planners)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from .errors import UserError

KNOB_HELP = {
    "K": "number of short-term anchors (CoPlanner), 1..16",
    "N": "branches per anchor (CoPlanner), 1..16",
    "tb": "branching time t_b in seconds, 1..6",
    "steps": "denoising solver steps, 1..100",
    "strategy": "branch sampling strategy: pivot | direct | regular",
    "continuity": "pivot / direct: move each branch after t_b to continue from its anchor's last frame (default off)",
    "guidance": "collision guidance of the sampler's x0 estimates at this strength, 0..10 (1 = the default "
    "Guidance; default 0 = off, as in Tables I and II)",
    "aggregator": "score aggregation over futures: mean | min | cvar",
    "cvar_alpha": "CVaR level (share of worst futures averaged), (0, 1]",
    "seed": "random seed of the sampler",
    "score_window": "Stage-2 PDM window T in seconds, 1..8",
    "refine_centerline": "refine (coplanner-refine): PDM-Closed's centreline proposals compete too (default on)",
    "refine_observed": "refine: also score against the observed world, CV forecast over 4 s (default on)",
    "refine_observed_weight": "refine: weight w of the observed-world score, w * observed + (1 - w) * aggregate "
    "of the generated futures, 0..1 (default: one future among E + 1)",
}


def add_planner_knobs(p: argparse.ArgumentParser) -> None:
    """The CoPlanner knobs as CLI options (defaults come from CoPlannerConfig)."""
    g = p.add_argument_group("planner knobs (CoPlanner and the diffusion baseline)")
    g.add_argument("--K", type=int, help=KNOB_HELP["K"])
    g.add_argument("--N", type=int, help=KNOB_HELP["N"])
    g.add_argument("--tb", type=float, help=KNOB_HELP["tb"])
    g.add_argument("--steps", type=int, help=KNOB_HELP["steps"])
    g.add_argument("--strategy", help=KNOB_HELP["strategy"])
    g.add_argument("--guidance", type=float, help=KNOB_HELP["guidance"])
    g.add_argument("--aggregator", help=KNOB_HELP["aggregator"])
    g.add_argument("--cvar-alpha", dest="cvar_alpha", type=float, help=KNOB_HELP["cvar_alpha"])
    g.add_argument("--seed", type=int, help=KNOB_HELP["seed"])
    g.add_argument("--score-window", dest="score_window", type=float, help=KNOB_HELP["score_window"])
    for name in ("continuity", "refine_centerline", "refine_observed"):
        g.add_argument(
            "--" + name.replace("_", "-"), dest=name, action=argparse.BooleanOptionalAction, help=KNOB_HELP[name]
        )
    g.add_argument(
        "--refine-observed-weight", dest="refine_observed_weight", type=float, help=KNOB_HELP["refine_observed_weight"]
    )
    g.add_argument("--checkpoint", help="generator checkpoint folder (default: the shipped one)")
    g.add_argument("--device", help="where the generator runs: cpu (default), cuda or cuda:N")


def knobs_from_args(args: argparse.Namespace) -> dict:
    keys = ("K", "N", "tb", "steps", "strategy", "guidance", "continuity", "aggregator", "cvar_alpha", "seed")
    keys += ("score_window",)
    keys += ("refine_centerline", "refine_observed", "refine_observed_weight", "checkpoint", "device")
    return {k: getattr(args, k) for k in keys if getattr(args, k, None) is not None}


def add_parser(sub) -> None:
    from core.planners import PLANNER_NAMES

    p = sub.add_parser("simulate", help="run one closed-loop episode and print its closed-loop score")
    p.add_argument("scenario", help="scenario .json file")
    p.add_argument("--planner", default="idm", help=f"one of: {', '.join(PLANNER_NAMES)} (default idm)")
    p.add_argument("--mode", default="nr", help="nr (log-replay agents) or r (reactive IDM agents)")
    p.add_argument("--ticks", type=int, help="number of 0.1 s ticks (default: the whole log, up to 150)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    add_planner_knobs(p)
    p.set_defaults(func=cmd_simulate)

    b = sub.add_parser("benchmark", help="closed-loop benchmark of planners over a split, in parallel")
    from .benchmark import add_benchmark_args

    add_benchmark_args(b)
    add_planner_knobs(b)


def run_episode(scenario: str, planner: str, mode: str, ticks: int | None = None, knobs: dict | None = None) -> dict:
    """Simulate one episode and score it: the JSON-ready result of ``simulate``."""
    from core.planners import make_planner
    from core.scenario import load_scene
    from core.simulator import SimConfig, simulate

    if mode not in ("nr", "r"):
        raise UserError(f"--mode: unknown value {mode!r} (allowed: nr, r)")
    if ticks is not None and ticks < 1:
        raise UserError(f"--ticks: must be >= 1, got {ticks}")
    scene = load_scene(scenario)
    plan = make_planner(planner, **(knobs or {}))
    t0 = time.perf_counter()
    log = simulate(scene, plan, SimConfig(mode=mode, ticks=ticks))
    wall = time.perf_counter() - t0
    from core.metrics import compute_metrics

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
    import numpy as np

    return float(np.median(x)) if len(x) else 0.0


def cmd_simulate(args: argparse.Namespace) -> int:
    out = run_episode(args.scenario, args.planner, args.mode, args.ticks, knobs_from_args(args))
    if args.json:
        print(json.dumps({k: out[k] for k in ("scenario", "planner", "mode", "score", "metrics")}))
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
