"""Figure: where a training step's time goes, per model: the context encoder against the rest.

    .venv/bin/python bench/train_step_breakdown.py [--steps 20] [--threads 2] [--batch 128]

For each of G_shared and G_full, on real clips (the small "both"-outcome cache of
``bench_train_step.py``, made under data_cache/ on first use) and the shipped recipe's loss (mixture
target, decision weight 3), alternating within one process so the VM's drift hits every figure alike:

* ``step``: one whole optimiser step of that model alone (``core.train.optimiser_step``: loss,
  backward, grad clip, AdamW, EMA);
* ``encoder``: the context encoder's forward and backward alone on the same batch (a fixed random
  projection of its tokens as the loss), i.e. the part of the step that depends only on the
  observation, which G_shared and G_full each compute on the identical context; as ``train`` runs it
  (in chunks of ``ContextEncoder.CHUNK_ROWS`` clips sorted by token count) and on the batch whole
  (``CHUNK_ROWS = 0``, before 2026-12-22).

It also prints how many context tokens the batches carry against the ones the encoder runs on, whole
(cut to the batch's fullest clip) and chunked (each chunk cut to its own). Medians after 3 warm-up steps.
"""

from __future__ import annotations

import argparse
import copy
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=128)
    args = ap.parse_args()

    import numpy as np
    import torch

    from core import model as M
    from core import train as T
    from core.diffusion import VPSchedule

    torch.set_num_threads(args.threads)
    T.keep_freed_memory()
    data = T.load_or_generate(T.DataSpec(num_scenes=160, clips_per_scene=2, seed=0, outcomes="both"), workers=2)
    cfg = T.TrainConfig(steps=args.steps, batch=args.batch, target="mixture", decision_weight=3.0)
    same_obs = T.same_observation_pairs(data)
    torch.manual_seed(0)
    schedule = VPSchedule()
    names = ("G_shared", "G_full")
    models = {n: M.TrajectoryDiT(M.MODEL_CONFIGS[n]) for n in names}
    emas = {n: copy.deepcopy(m).requires_grad_(False) for n, m in models.items()}
    opts = {
        n: torch.optim.AdamW(m.parameters(), lr=1e-4, weight_decay=0.01, betas=(0.9, 0.99)) for n, m in models.items()
    }
    objectives = {n: T.Objective(m, n, schedule, cfg) for n, m in models.items()}
    proj = torch.randn(M.MODEL_CONFIGS["G_full"].d_model, generator=torch.Generator().manual_seed(1))
    rng, gen = np.random.default_rng(0), torch.Generator().manual_seed(0)
    kinds = ("step", "encoder", "encoder_whole")
    times: dict[tuple[str, str], list[float]] = {(n, k): [] for n in names for k in kinds}
    tokens_valid, tokens_whole, tokens_chunked = [], [], []
    rows = M.ContextEncoder.CHUNK_ROWS

    def encoder_pass(model, feats, chunk_rows: int) -> float:
        M.ContextEncoder.CHUNK_ROWS = chunk_rows
        t0 = time.perf_counter()
        tok, _ = model.encoder(feats)
        (tok @ proj).square().mean().backward()
        model.zero_grad(set_to_none=True)
        M.ContextEncoder.CHUNK_ROWS = rows
        return time.perf_counter() - t0

    for i in range(args.steps + 3):
        idx = T.draw_clips(data, rng, args.batch)
        feats, tgt, valid = T.batch_from_arrays(data, idx)
        other = T.other_outcome(data, idx, same_obs)
        am, lm, rm = feats.agents_mask, feats.lanes_mask, feats.route_mask
        tokens_valid.append(float((am.sum(1) + lm.sum(1) + rm.sum(1)).float().mean()))
        n_tok = am.sum(1).clamp(min=feats.gen_mask.shape[1]) + lm.sum(1).clamp(min=1)  # (B,) the encoder's
        tokens_whole.append(float(n_tok.max()) + rm.shape[1])
        chunks = torch.sort(n_tok).values.split(rows) if rows > 0 and args.batch >= 2 * rows else [n_tok]
        tokens_chunked.append(sum(float(c.max()) * len(c) for c in chunks) / args.batch + rm.shape[1])
        for n in names:
            t0 = time.perf_counter()
            T.optimiser_step({n: objectives[n]}, models, emas, opts, (feats, tgt, valid, other), gen, cfg, 1e-4, 400)
            t1 = time.perf_counter()
            enc, whole = encoder_pass(models[n], feats, rows), encoder_pass(models[n], feats, 0)
            if i >= 3:
                times[(n, "step")].append(t1 - t0)
                times[(n, "encoder")].append(enc)
                times[(n, "encoder_whole")].append(whole)
    print(f"{args.threads} torch threads, batch {args.batch}, {args.steps} steps after 3 warm-up, chunks of {rows}")
    total = 0.0
    for n in names:
        step, enc, whole = (statistics.median(times[(n, k)]) for k in kinds)
        total += step
        print(
            f"{n:8s} step {1000 * step:7.1f} ms, of which the encoder's forward + backward {1000 * enc:7.1f} ms "
            f"({100 * enc / step:4.1f} %); the encoder on the batch whole {1000 * whole:7.1f} ms ({enc / whole:.2f} x)"
        )
    print(f"both     {1000 * total:7.1f} ms a step ({60 / total:.0f} steps/min)")
    print(
        f"context tokens a clip: {statistics.mean(tokens_valid):.1f} valid on average; the encoder runs "
        f"{statistics.mean(tokens_whole):.1f} on the batch whole (its fullest clip), "
        f"{statistics.mean(tokens_chunked):.1f} in chunks (each chunk's fullest; the route's slots included)"
    )


if __name__ == "__main__":
    main()
