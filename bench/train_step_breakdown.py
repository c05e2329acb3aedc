"""Figure: where a training step's time goes, per model: the context encoder against the rest.

    .venv/bin/python bench/train_step_breakdown.py [--steps 20] [--threads 2] [--batch 128]

For each of G_shared and G_full, on real clips and the shipped recipe's loss (``bench_train_step.setup``:
the small "both"-outcome cache, mixture target, decision weight 3), alternating within one process so the VM's drift hits every figure alike:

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
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "bench")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=128)
    args = ap.parse_args()

    import torch
    from bench_train_step import setup

    from core import model as M
    from core import train as T

    torch.set_num_threads(args.threads)
    T.keep_freed_memory()
    s = setup(args.steps, args.batch)
    names = tuple(s.models)
    proj = torch.randn(M.MODEL_CONFIGS["G_full"].d_model, generator=torch.Generator().manual_seed(1))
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
        batch = s.next_batch()
        feats = batch[0]
        tokens_valid.append(
            float((feats.agents_mask.sum(1) + feats.lanes_mask.sum(1) + feats.route_mask.sum(1)).float().mean())
        )
        (_, na, nl), *chunks = s.models["G_full"].encoder.chunk_plan(feats)  # what the encoder runs
        route = feats.route_mask.shape[1]
        tokens_whole.append(na + nl + route)
        runs = [(len(idx), ca + cl) for idx, ca, cl in chunks] or [(feats.batch_size, na + nl)]
        tokens_chunked.append(sum(b * n for b, n in runs) / feats.batch_size + route)
        for n in names:
            t0 = time.perf_counter()
            s.step(batch, (n,))
            t1 = time.perf_counter()
            enc, whole = encoder_pass(s.models[n], feats, rows), encoder_pass(s.models[n], feats, 0)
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
