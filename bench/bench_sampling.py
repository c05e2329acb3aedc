"""Figure: one CoPlanner sampling round on CPU (features, encode, K anchors, K x N branches).

    .venv/bin/python bench/bench_sampling.py [--rounds 30] [--threads 2] [--checkpoint core/checkpoints]
    .venv/bin/python bench/bench_sampling.py --guidance 1 --family pedestrian_crossing

One round = build_features + encode once + sample_shared(K=3, 10 steps) + sample_full(3 x 3, 10 steps).
Prints the median of each part in ms. Target: round <= 60 ms on the 2-core CPU. With --guidance, rounds
with and without collision guidance alternate in the same run and both medians are printed (the
guidance only costs where generated boxes overlap, so the scene matters).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.generator import Generator
from core.observation import observation_from_log
from core.plausibility import Guidance


def _scene(family: str):
    try:
        from core.families import generate_scene

        return generate_scene(family, 0)
    except Exception as err:  # noqa: BLE001 - families not available: the hand-made test scene
        from tests.test_features import tiny_scene

        print(f"family {family!r} unavailable ({err!r}); using the hand-made test scene")
        return tiny_scene(0)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--rounds", type=int, default=30)
    p.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on a loaded 2-core CPU)")
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--K", type=int, default=3)
    p.add_argument("--N", type=int, default=3)
    p.add_argument("--tb", type=int, default=40, help="pivot in frames")
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--sampler", default="dpmpp_2m")
    p.add_argument("--family", default="unprotected_left")
    p.add_argument("--guidance", type=float, default=0.0, help="also time rounds with guidance of this strength")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    gen = Generator.load(a.checkpoint, sampler=a.sampler)
    scene = _scene(a.family)
    obs = observation_from_log(scene, scene.start_frame)
    g = torch.Generator().manual_seed(0)
    variants = {"": None}
    if a.guidance > 0:
        variants[f"guided {a.guidance:g}"] = Guidance(strength=a.guidance)
    parts = {v: {"features": [], "encode": [], "shared": [], "full": [], "round": []} for v in variants}
    for r in range(a.rounds + 3):
        for name, guidance in variants.items():
            t0 = time.perf_counter()
            feats = gen.build_features(obs)
            t1 = time.perf_counter()
            ctx = gen.encode(feats)
            t2 = time.perf_counter()
            anchors = gen.sample_shared(ctx, a.K, a.tb, a.steps, generator=g, guidance=guidance)
            t3 = time.perf_counter()
            gen.sample_full(ctx, anchors, a.N, a.tb, a.steps, generator=g, guidance=guidance)
            t4 = time.perf_counter()
            if r >= 3:  # warm-up rounds
                for k, v in zip(parts[name], (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t4 - t0)):
                    parts[name][k].append(v * 1e3)
    print(f"scene {scene.name}, K={a.K} N={a.N} steps={a.steps} tb={a.tb} threads={a.threads} sampler={a.sampler}")
    for name in variants:
        med = {k: statistics.median(v) for k, v in parts[name].items()}
        print((f"{name}: " if name else "") + " | ".join(f"{k} {v:.1f} ms" for k, v in med.items()))
        verdict = "PASS" if med["round"] <= 60 else "FAIL"
        print(f"{name or 'round'} median {med['round']:.1f} ms (target <= 60 ms): {verdict}")


if __name__ == "__main__":
    main()
