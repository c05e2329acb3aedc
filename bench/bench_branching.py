"""Figures: how the branches continue their anchor, and how far apart the strategies' branches are.

    .venv/bin/python bench/bench_branching.py [--seeds 3] [--checkpoint core/checkpoints]

On ``--seeds`` val scenes per family (8 families), K = 3 anchors from G_shared (t_b = 4 s) and 3 x 3
branches from G_full (10 steps), all in world metres over the generated agents (ego included); prints
medians over the scenes of:

* step at t_b: the second difference |p[tb] - 2 p[tb-1] + p[tb-2]| of the positions at the first branch
  frame, plain and with ``continuity`` (a smooth path has the interior figure, also printed);
* strategy gap: the mean distance after t_b between pivot and direct branches drawn with the SAME noise,
  against the distance between pivot branches of two noise seeds (the sampling spread);
* both again with the anchor withheld from G_full's conditioning channel (``condition=False``), where
  only the strategy's overwrite of the noisy state carries the anchor, as in the paper's Algorithm 1.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.families import FAMILIES, generate_scene
from core.families.splits import split_items
from core.features import build_training_clip
from core.generator import Generator

TB = 40  # frames (4 s)


def second_difference(w: np.ndarray, i: int) -> float:
    """Mean |w[i] - 2 w[i-1] + w[i-2]| over samples and agents; w (S, A, T, 2)."""
    return float(np.linalg.norm(w[:, :, i] - 2 * w[:, :, i - 1] + w[:, :, i - 2], axis=-1).mean())


def scene_figures(gen: Generator, family: str, seed: int) -> list[float]:
    """[step at t_b plain, with continuity, interior step; pivot-direct gap, pivot-pivot spread] (m)."""
    scene = generate_scene(family, seed)
    feats = build_training_clip(scene, scene.start_frame, gen.feature_config).features
    ctx, m = gen.encode(feats), feats.gen_mask[0].numpy()
    anchors = gen.sample_shared(ctx, 3, TB, 10, generator=torch.Generator().manual_seed(1))

    def branches(strategy: str, noise_seed: int, continuity: bool = False, condition: bool = True) -> np.ndarray:
        g = torch.Generator().manual_seed(noise_seed)
        x = gen.sample_full(ctx, anchors, 3, TB, 10, strategy, g, continuity=continuity, condition=condition)
        return gen.to_world(x.flatten(0, 1), feats)[:, m, :, :2]  # (9, A, T, 2)

    def after(a: np.ndarray, b: np.ndarray) -> float:
        return float(np.linalg.norm(a[:, :, TB:] - b[:, :, TB:], axis=-1).mean())

    pivot, direct, pivot2 = branches("pivot", 2), branches("direct", 2), branches("pivot", 3)
    cont = branches("pivot", 2, continuity=True)
    hook = [branches(s, n, condition=False) for s, n in (("pivot", 2), ("direct", 2), ("pivot", 3))]
    return [
        second_difference(pivot, TB),
        second_difference(cont, TB),
        second_difference(pivot, TB + 20),
        after(pivot, direct),
        after(pivot, pivot2),
        second_difference(hook[0], TB),
        second_difference(hook[1], TB),
        after(hook[0], hook[1]),
        after(hook[0], hook[2]),
    ]


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--seeds", type=int, default=3, help="val scenes per family")
    p.add_argument("--checkpoint", default=None)
    args = p.parse_args()
    torch.set_num_threads(1)
    gen = Generator.load(args.checkpoint)
    rows = [scene_figures(gen, f, s) for f, s in split_items("val", len(FAMILIES) * args.seeds)]
    r = np.median(np.array(rows), 0)
    print(f"{len(rows)} val scenes ({args.seeds} per family), K=3, N=3, t_b=4 s, 10 steps, medians:")
    print(f"step at t_b:   plain {r[0]:.3f} m   continuity {r[1]:.3f} m   (interior, 2 s later: {r[2]:.3f} m)")
    print(f"strategy gap:  pivot vs direct, same noise {r[3]:.3f} m   pivot vs pivot, other noise {r[4]:.3f} m")
    print("anchor withheld from G_full's conditioning (the strategy's overwrite alone enforces it):")
    print(f"  step at t_b: pivot {r[5]:.3f} m   direct {r[6]:.3f} m")
    print(f"  strategy gap: pivot vs direct, same noise {r[7]:.3f} m   pivot vs pivot, other noise {r[8]:.3f} m")


if __name__ == "__main__":
    main()
