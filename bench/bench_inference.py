"""What the inference shortcuts pay: the sampling round with ``core.model.FAST_INFERENCE`` on and off, interleaved.

    .venv/bin/python bench/bench_inference.py [--rounds 40] [--threads 1] [--scenario scenarios/merge.json]

One round = build_features + encode + K = 3 anchors + 9 branches (10 steps each). Variants, interleaved
round by round in one process: "plain" (FAST_INFERENCE off), "fast" (on), and "fast, F.gelu" (on, but the
tanh GELU through F.gelu), so the GELU's share shows apart from the rest. Prints each variant's median
[min-max] and its per-round ratio to the plain round.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import core.model  # noqa: E402
from core.generator import Generator  # noqa: E402
from core.observation import observation_from_log  # noqa: E402
from core.scenario import load_scene  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=40)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "merge.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    gen = Generator.load()
    scene = load_scene(args.scenario)
    obs = observation_from_log(scene, scene.start_frame)
    fast_gelu = core.model.gelu_tanh

    def round_(fast: bool, gelu) -> float:
        core.model.FAST_INFERENCE, core.model.gelu_tanh = fast, gelu
        g = torch.Generator().manual_seed(0)
        t0 = time.perf_counter()
        ctx = gen.encode(gen.build_features(obs))
        anchors = gen.sample_shared(ctx, 3, 40, 10, generator=g)
        gen.sample_full(ctx, anchors, 3, 40, 10, generator=g)
        return (time.perf_counter() - t0) * 1e3

    variants = {
        "plain": (False, fast_gelu),
        "fast": (True, fast_gelu),
        "fast, F.gelu": (True, lambda x: F.gelu(x, approximate="tanh")),
    }
    times: dict[str, list[float]] = {k: [] for k in variants}
    try:
        for v in variants.values():  # warm-up
            round_(*v)
        for _ in range(args.rounds):
            for name, v in variants.items():
                times[name].append(round_(*v))
    finally:
        core.model.FAST_INFERENCE, core.model.gelu_tanh = True, fast_gelu
    print(f"sampling round (3 + 9 samples, 10 steps), {args.rounds} interleaved rounds, {args.threads} thread(s)")
    for name, xs in times.items():
        r = [x / p for x, p in zip(xs, times["plain"])]
        print(
            f"  {name:14s} {statistics.median(xs):7.1f} ms [{min(xs):.1f}-{max(xs):.1f}]   "
            f"/ plain {statistics.median(r):.3f} [{min(r):.3f}-{max(r):.3f}]"
        )


if __name__ == "__main__":
    main()
