"""Bench: PDM scorer. Two scenes:

* the merge scene (issue 38 figure, target <= 8 ms): what CoPlanner scores in a tick, K = N = 3, i.e. the
  pre-filter (3 anchors x 41 frames against their 3 segments' agents) + Stage 2 (3 groups x 3 candidates x
  81 frames against each group's 3 futures), on the scorer inputs of ``--ticks`` CoPlanner ticks of
  scenarios/merge.json (recorded once; torch threads 1). ``--baseline REV`` loads REV's core/scorer.py
  from git and times it interleaved with the working tree's in the same process (same load), after
  checking that both return bitwise-equal results;
* a synthetic road: 27 candidates x 81 frames against 32 agents with explicit futures (target <= 10 ms).

.venv/bin/python bench/bench_scorer.py [--repeats 50] [--ticks 8] [--baseline 48f2f41]
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import core.coplanner as cp  # noqa: E402
import core.scorer  # noqa: E402
from core.datatypes import AgentType, MapData  # noqa: E402
from core.forecast import Forecast  # noqa: E402
from core.generator import Generator  # noqa: E402
from core.scenario import load_scene  # noqa: E402
from core.scorer import ScoringContext, score_against_futures, score_candidates  # noqa: E402
from core.simulator import SimConfig, simulate  # noqa: E402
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


def merge_calls(ticks: int) -> tuple[list[dict], dict]:
    """Per CoPlanner tick of merge, its scorer calls {function name: (args, kwargs)}, and the ticks' own
    median "prefilter" and "score" stage timers [ms] (they also build the forecasts and track the anchors)."""
    torch.set_num_threads(1)
    planner = cp.CoPlanner(cp.CoPlannerConfig(), Generator.load())
    calls: dict[int, dict] = {}

    def recorder(name):
        fn = getattr(cp, name)

        def record(*a, **k):
            calls.setdefault(len(planner._history), {})[name] = (a, k)
            return fn(*a, **k)

        return record

    saved = {n: getattr(cp, n) for n in ("score_against_futures", "score_groups")}
    try:
        for n in saved:
            setattr(cp, n, recorder(n))
        simulate(load_scene(ROOT / "scenarios" / "merge.json"), planner, SimConfig(mode="nr", ticks=ticks))
    finally:
        for n, fn in saved.items():
            setattr(cp, n, fn)
    stages = {
        s: float(np.median([r.timings_ms.get(s, np.nan) for r in planner._history])) for s in ("prefilter", "score")
    }
    return [c for c in calls.values() if len(c) == 2], stages  # ticks with a pre-filter and a Stage 2


def baseline_scorer(rev: str):
    """core/scorer.py at git revision ``rev`` as a module of the core package (its relative imports resolve)."""
    text = subprocess.run(["git", "show", f"{rev}:core/scorer.py"], cwd=ROOT, check=True, capture_output=True).stdout
    path = Path(tempfile.mkdtemp()) / "scorer_baseline.py"
    path.write_bytes(text)
    spec = importlib.util.spec_from_file_location("core._scorer_baseline", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def same_results(a, b) -> bool:
    """Bitwise-equal ScoreResults (or lists of them)."""
    if isinstance(a, list):
        return len(a) == len(b) and all(same_results(x, y) for x, y in zip(a, b))
    for name, x in a.as_dict().items():
        y = b.as_dict()[name]
        if not isinstance(x, np.ndarray):
            if x != y:
                return False
        elif (
            x.shape != y.shape
            or x.dtype != y.dtype
            or (x.tobytes() != y.tobytes() if x.dtype.kind == "f" else not np.array_equal(x, y))
        ):
            return False
    return True


def merge_bench(ticks: int, repeats: int, baseline: str | None) -> None:
    per_tick, stages = merge_calls(ticks)
    parts = {"score_against_futures": "pre-filter", "score_groups": "Stage 2"}
    mods = {"this tree": core.scorer}
    if baseline:
        mods[baseline] = baseline_scorer(baseline)
        same = all(
            same_results(getattr(mods[baseline], n)(*a, **k), getattr(core.scorer, n)(*a, **k))
            for tick in per_tick
            for n, (a, k) in tick.items()
        )
        print(
            f"merge: {baseline} and this tree return bitwise-equal results on every call of {len(per_tick)} ticks: {same}"
        )
    wall = {m: {p: [] for p in parts.values()} for m in mods}
    cpu = {m: {p: [] for p in parts.values()} for m in mods}
    for r in range(repeats):
        order = list(mods) if r % 2 == 0 else list(mods)[::-1]  # interleaved, alternating who goes first
        for tick in per_tick:
            for m in order:
                for name, (a, k) in tick.items():
                    t0, c0 = time.perf_counter(), time.thread_time()
                    getattr(mods[m], name)(*a, **k)
                    wall[m][parts[name]].append(time.perf_counter() - t0)
                    cpu[m][parts[name]].append(time.thread_time() - c0)
    print(
        f"merge, K = N = 3, {len(per_tick)} ticks x {repeats} rounds, load average {os.getloadavg()[0]:.2f} "
        f"({os.cpu_count()} CPUs), per tick, median ms wall (CPU time of this thread):"
    )
    for m in mods:
        (pw, sw), (pc, scpu) = ([1e3 * np.asarray(t[p]) for p in parts.values()] for t in (wall[m], cpu[m]))
        print(
            f"  {m:>10}: scoring (pre-filter + Stage 2) {np.median(pw + sw):.2f} ({np.median(pc + scpu):.2f})  "
            f"[pre-filter {np.median(pw):.2f} ({np.median(pc):.2f}), Stage 2 {np.median(sw):.2f} ({np.median(scpu):.2f})]"
        )
    print(
        f"  this tree's tick stage timers (the episode that recorded the inputs, median): prefilter "
        f"{stages['prefilter']:.2f} + score {stages['score']:.2f} = {stages['prefilter'] + stages['score']:.2f} ms"
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--ticks", type=int, default=8, help="CoPlanner ticks of merge whose scorer inputs are timed")
    ap.add_argument("--baseline", default=None, help="git revision whose core/scorer.py is timed alongside")
    ap.add_argument("--no-merge", action="store_true", help="only the synthetic road")
    args = ap.parse_args()
    if not args.no_merge:
        merge_bench(args.ticks, max(args.repeats // 5, 5), args.baseline)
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
