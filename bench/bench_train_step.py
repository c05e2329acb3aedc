"""Figure: the wall time of one training step (G_shared + G_full, forward, backward, clip, AdamW, EMA).

    .venv/bin/python bench/bench_train_step.py [--steps 30] [--rounds 3] [--threads 2] [--batch 128]

The shipped recipe's loss (mixture target, decision weight 3) on real clips (a small "both"-outcome
cache, made on first use under data_cache/). Each variant runs in its own process, the variants
alternate for ``--rounds`` rounds (this VM's speed drifts by 10-25 % within minutes, so only ratios
within one run compare), and each prints the median step after 5 warm-up steps:

* ``index``: the cross-attention keys / values taken as ``kv[0], kv[1]`` (before 2026-12-21), glibc's
  default malloc;
* ``unbind``: ``kv.unbind(0)`` (``core.model.Attention.project_kv``; the same values and gradients);
* ``unbind+keep``: and ``core.train.keep_freed_memory`` (what ``train`` runs with);
* ``chunked``: and the context encoder run on chunks of 32 clips sorted by token count, each cut to its
  own fullest clip (``core.model.ContextEncoder.CHUNK_ROWS``, 2026-12-22; the earlier variants encode
  the batch whole);
* ``bf16``: and ``train --precision bf16`` (``core.train.autocast_context``: bfloat16 matmuls under
  ``torch.autocast``, attention kept in fp32). ``train`` refuses bf16 on a CPU without AVX512-BF16 or
  AMX (``core.train.bf16_matmul_is_native``); this variant still runs there, to measure what that saves.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

VARIANTS = ("index", "unbind", "unbind+keep", "chunked", "bf16")


def child(variant: str, steps: int, threads: int, batch: int) -> dict:
    import numpy as np
    import torch

    from core import model as M
    from core import train as T

    torch.set_num_threads(threads)
    if variant == "index":

        def project_kv(self, ctx):
            B, N, C = ctx.shape
            kv = self.kv(ctx).view(B, N, 2, self.heads, C // self.heads).permute(2, 0, 3, 1, 4)
            return kv[0], kv[1]

        M.Attention.project_kv = project_kv
    kept = T.keep_freed_memory() if variant in ("unbind+keep", "chunked", "bf16") else False
    if variant not in ("chunked", "bf16"):
        M.ContextEncoder.CHUNK_ROWS = 0
    s = setup(steps, batch, "bf16" if variant == "bf16" else "fp32")
    times = []
    for _ in range(steps + 5):
        t0 = time.perf_counter()
        s.step(s.next_batch())
        times.append(time.perf_counter() - t0)
    return {"variant": variant, "keep_freed_memory": kept, "median_s": float(np.median(times[5:]))}


def setup(steps: int, batch: int, precision: str = "fp32") -> SimpleNamespace:
    """Both models, their EMA and AdamW, the shipped recipe's loss (mixture target, decision weight 3) on
    the small "both"-outcome cache (made under data_cache/ on first use): ``next_batch()`` draws a batch,
    ``step(batch, names)`` runs ``core.train.optimiser_step`` on it for those models (default both)."""
    import copy

    import numpy as np
    import torch

    from core import model as M
    from core import train as T
    from core.diffusion import VPSchedule

    data = T.load_or_generate(T.DataSpec(num_scenes=160, clips_per_scene=2, seed=0, outcomes="both"), workers=2)
    cfg = T.TrainConfig(steps=steps, batch=batch, target="mixture", decision_weight=3.0, precision=precision)
    same_obs = T.same_observation_pairs(data)
    torch.manual_seed(0)
    schedule = VPSchedule()
    models = {n: M.TrajectoryDiT(M.MODEL_CONFIGS[n]) for n in ("G_shared", "G_full")}
    emas = {n: copy.deepcopy(m).requires_grad_(False) for n, m in models.items()}
    opts = {
        n: torch.optim.AdamW(m.parameters(), lr=1e-4, weight_decay=0.01, betas=(0.9, 0.99)) for n, m in models.items()
    }
    objectives = {n: T.Objective(m, n, schedule, cfg) for n, m in models.items()}
    rng, gen = np.random.default_rng(0), torch.Generator().manual_seed(0)

    def next_batch():
        idx = T.draw_clips(data, rng, batch)
        feats, tgt, valid = T.batch_from_arrays(data, idx)
        return feats, tgt, valid, T.other_outcome(data, idx, same_obs)

    def step(b, names=tuple(models)):
        T.optimiser_step({n: objectives[n] for n in names}, models, emas, opts, b, gen, cfg, 1e-4, cfg.warmup + 1)

    return SimpleNamespace(models=models, next_batch=next_batch, step=step)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument(
        "--variants", default=",".join(VARIANTS), help="comma-separated subset; ratios are to the first (default: all)"
    )
    ap.add_argument("--child", choices=VARIANTS, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args.child, args.steps, args.threads, args.batch)))
        return
    child_args = ["--steps", str(args.steps), "--threads", str(args.threads), "--batch", str(args.batch)]
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    if not variants or not set(variants) <= set(VARIANTS):
        ap.error(f"--variants: {args.variants!r} names none or others than {', '.join(VARIANTS)}")
    if "bf16" in variants:
        import torch

        from core.train import bf16_matmul_is_native

        native = bf16_matmul_is_native(torch.device("cpu"))
        print(
            f"this CPU: {torch.backends.cpu.get_cpu_capability()}, bfloat16 matmuls {'native' if native else 'emulated'}"
        )
    results: dict[str, list[float]] = {v: [] for v in variants}
    for r in range(args.rounds):
        for v in variants:
            out = subprocess.run(
                [sys.executable, __file__, "--child", v, *child_args], capture_output=True, text=True, check=True
            ).stdout
            res = json.loads(out.strip().splitlines()[-1])
            results[v].append(res["median_s"])
            print(f"round {r + 1} {v:12s} {1000 * res['median_s']:7.1f} ms a step", flush=True)
    medians = {v: sorted(ts)[len(ts) // 2] for v, ts in results.items()}
    base_name = variants[0]
    for v, med in medians.items():
        print(
            f"{v:12s} median {1000 * med:7.1f} ms a step ({60 / med:5.1f} steps/min), "
            f"{med / medians[base_name]:.3f} x {base_name}"
        )


if __name__ == "__main__":
    main()
