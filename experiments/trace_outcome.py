"""Figure: where a generator's samples lose the decision's probability, solver step by solver step.

    .venv/bin/python experiments/trace_outcome.py [--checkpoint core/checkpoints ...] [--per-family 40]

On start frames of "both"-outcome training clips (``train --outcomes both`` builds the cache) whose two
outcome futures differ, the difference d = mu_a - mu_b of the outcomes' futures (model units, elements
valid in both) defines a projection w(x) = <x - mu_b, d> / |d|^2: 1 is outcome a's future, 0 outcome b's.
For 64 regular G_full samples per scene (10 DPM-Solver++ steps) it prints, per family, the MAE against
the true probability p of

* the mean of w over the samples' x0 estimate at each solver step: an exact denoiser's estimates are a
  martingale, so every column would equal p (the first, at h = 1, is the model's mixture mean), and
* the share of samples with w > 0.5 at the end (a geometric stand-in for the model report's outcome
  classifier), with its mean signed error.

Scenes from 14,000 on (the last 2,000 of the 16,000-scene cache, those ``probe_outcome.py`` holds out).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.families import FAMILIES
from core.generator import CHECKPOINT_DIR, Generator
from core.train import DataSpec, batch_from_arrays, load_or_generate, start_clips


def trace(gen: Generator, data, first: np.ndarray, samples: int, steps: int, seed: int = 0):
    """Per scene (n, steps) mean projection of each step's x0 estimate, (n,) final share; NaN if d ~ 0."""
    n = len(first)
    means, share = np.full((n, steps), np.nan), np.full(n, np.nan)
    g = torch.Generator().manual_seed(seed)
    with torch.inference_mode():
        for i, j in enumerate(first):
            feats, ta, va = batch_from_arrays(data, np.array([j]))
            _, tb, vb = batch_from_arrays(data, np.array([j + 1]))
            both = (va[0] & vb[0] & feats.gen_mask[0][:, None]).float()[..., None]  # (A, T, 1)
            d = (ta[0] - tb[0]) * both
            dd = float((d * d).sum())
            if dd < 1e-3:  # the outcomes' futures (nearly) agree: nothing to tell apart
                continue

            def proj(x, mu_b=tb[0], d=d, dd=dd):
                return ((x - mu_b) * d).sum((-1, -2, -3)) / dd

            events = []
            ctx = gen.encode(feats)
            x = gen.sample_full(ctx, None, samples, 80, steps, "regular", generator=g, callback=events.append)[0]
            means[i] = [float(proj(e["x0"]).mean()) for e in events]
            share[i] = float((proj(x) > 0.5).float().mean())
    return means, share


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", type=Path, nargs="+", default=[CHECKPOINT_DIR])
    ap.add_argument("--per-family", type=int, default=40)
    ap.add_argument("--samples", type=int, default=64)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    spec = DataSpec(num_scenes=16000, clips_per_scene=3, outcomes="both")
    data = load_or_generate(spec)
    scenes = np.arange(14000, 14000 + len(FAMILIES) * a.per_family)
    try:
        first = start_clips(data, spec, scenes)  # each scene's start frame, first outcome (its pair follows)
    except ValueError as err:
        sys.exit(str(err))
    p = data["outcome_p"][first].astype(np.float64)
    family = scenes % len(FAMILIES)
    for ck in a.checkpoint:
        means, share = trace(Generator.load(ck), data, first, a.samples, a.steps)
        print(f"\n{ck}: MAE vs p of the mean projection of the x0 estimate at solver steps 1..{a.steps}; final share")
        print("| family | " + " | ".join(str(k + 1) for k in range(a.steps)) + " | share MAE | share bias | n |")
        print("|---|" + "---|" * (a.steps + 3))
        for k, name in enumerate(FAMILIES):
            s = (family == k) & ~np.isnan(share)
            cols = " | ".join(f"{np.abs(means[s, j] - p[s]).mean():.3f}" for j in range(a.steps))
            err = share[s] - p[s]
            print(f"| {name} | {cols} | {np.abs(err).mean():.3f} | {err.mean():+.3f} | {int(s.sum())} |")


if __name__ == "__main__":
    main()
