"""Command ``train``: its options and the run (core.train does the work)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import torch

from core.augment import PerturbConfig
from core.errors import ConfigError
from core.families import FAMILIES
from core.families.common import GENERATOR_VERSION
from core.features import FeatureConfig
from core.model import MODEL_CONFIGS, ModelConfig
from core.train import git_commit
from core.train.config import (
    CLIP_FRAME_SCHEMES,
    OUTCOME_SCHEMES,
    PRECISIONS,
    RUNS_DIR,
    TARGET_SCHEMES,
    DataSpec,
    TrainConfig,
)
from core.train.data import (
    append_extra_clips,
    clip_families,
    extra_spec,
    family_clip_weights,
    load_or_generate,
    parse_extra_scenes,
    parse_family_weights,
    visible_decision_pairs,
)
from core.train.loop import TRAIN_DEVICES, check_precision, keep_freed_memory, train, training_device

from .cli_knobs import one_blas_thread

# ----------------------------------------------------------------------------- CLI


# TrainConfig fields of the loss, the batches and the arithmetic -> their option's type / choices and help
LOSS_OPTIONS = {
    "collision_weight": dict(type=float, help="weight of the ego-agent overlap penalty on the predicted x0 (0 = off)"),
    "collision_moves": dict(
        choices=("ego", "both"),
        help="whose predicted future the overlap penalty pushes: the ego's only, or the ego's and the agents'",
    ),
    "offroad_weight": dict(
        type=float, help="weight of the ego's off-road penalty (beyond the logged future's) on the predicted x0"
    ),
    "collision_alpha_power": dict(
        type=float, help="both penalties are weighted by alpha(h)^this (higher: only the low-noise estimates pay)"
    ),
    "decision_weight": dict(
        type=float,
        help="x0 loss weight 1 + this where the two outcomes of a clip's decision differ (needs --target "
        "mixture; 0 = off)",
    ),
    "ego_perturb": dict(
        type=float,
        help="share of clips whose ego is moved up to 1.5 m / 0.08 rad off its logged path, its future rejoining "
        "it over 2-4 s (core.augment; 0 = off)",
    ),
    "precision": dict(
        choices=PRECISIONS,
        help="fp32, or bf16: the forward pass's matmuls in bfloat16 under torch.autocast (fp32 weights, optimiser, "
        "attention and loss; ~0.6x the step time on an AVX512-BF16 CPU; refused on a CPU without AVX512-BF16 or AMX)",
    ),
}


def add_train_args(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    d, t = DataSpec(), TrainConfig()
    parser.add_argument("--scenes", type=int, default=d.num_scenes, help="training scenes (train split)")
    parser.add_argument("--clips-per-scene", type=int, default=d.clips_per_scene)
    parser.add_argument("--val-scenes", type=int, default=200)
    parser.add_argument("--steps", type=int, default=t.steps, help="max optimiser steps per model")
    parser.add_argument("--minutes", type=float, default=t.budget_min, help="wall-time budget of the lr schedule")
    parser.add_argument("--batch", type=int, default=t.batch)
    parser.add_argument("--lr", type=float, default=t.lr)
    parser.add_argument("--seed", type=int, default=t.seed)
    parser.add_argument("--workers", type=int, default=2, help="processes for clip generation")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1; 0 = torch's default)")
    parser.add_argument(
        "--device",
        choices=TRAIN_DEVICES,
        default="auto",
        help="where the models train: auto (default) a CUDA GPU where there is one, else the CPU; cuda (refused "
        "without one); cpu. Clip generation runs on the CPU (--workers) either way",
    )
    parser.add_argument("--run-dir", type=Path, default=RUNS_DIR / "generator")
    parser.add_argument(
        "--export",
        type=Path,
        default=None,
        help="where the EMA weights are exported (default: RUN_DIR/export; core/checkpoints replaces the shipped "
        "generator)",
    )
    for field, kw in LOSS_OPTIONS.items():  # TrainConfig fields, one option each
        parser.add_argument("--" + field.replace("_", "-"), default=getattr(t, field), **kw)
    parser.add_argument(
        "--init", type=Path, default=None, help="start from this exported checkpoint folder's weights (fine-tune)"
    )
    parser.add_argument(
        "--dit-blocks",
        default=f"{MODEL_CONFIGS['G_shared'].dit_blocks},{MODEL_CONFIGS['G_full'].dit_blocks}",
        metavar="SHARED,FULL",
        help="DiT blocks of G_shared and G_full (default %(default)s)",
    )
    parser.add_argument(
        "--bottleneck-features",
        action="store_true",
        help="append features.bottleneck_features to both models' agent tokens (untried in a shipped generator)",
    )
    parser.add_argument(
        "--family-weights",
        default="",
        metavar="FAMILY=W,...",
        help="draw these families' clips W times as often as a uniform draw (e.g. cut_in=2,narrow_passing=2; "
        "the others keep 1; default uniform)",
    )
    parser.add_argument(
        "--visible-weights",
        default="",
        metavar="FAMILY=W,...",
        help="on top of --family-weights, draw these families' pairs whose deciding agent is generated W times "
        "as often (core.train.visible_decision_pairs; needs --outcomes both; default off, as every shipped "
        "generator)",
    )
    parser.add_argument(
        "--extra-scenes",
        default="",
        metavar="FAMILY=N,...",
        help="add N more scenes of these families (their seeds after the main cache's; cached in data_cache/ "
        "like it) to the training clips; --family-weights and --visible-weights apply to them as to the "
        "family's other clips (default none, as every shipped generator)",
    )
    parser.add_argument(
        "--extra-pairs",
        choices=("visible", "all"),
        default="visible",
        help="of the --extra-scenes clips, keep only the pairs whose deciding agent is generated "
        "(core.train.visible_decision_pairs; needs --outcomes both) or all of them (default %(default)s)",
    )
    parser.add_argument("--no-resume", action="store_true")
    parser.add_argument("--regenerate", action="store_true", help="rebuild the cached clips (e.g. new families)")
    parser.add_argument("--ckpt-every-min", type=float, default=t.ckpt_every_min)
    parser.add_argument(
        "--clip-frames",
        choices=CLIP_FRAME_SCHEMES,
        default=d.frames,
        help="start: every scene's start frame is a clip, the others mostly before its decision (the shipped "
        "model); uniform: clip frames uniform over the closed-loop range (tried: worse, docs/model.md)",
    )
    parser.add_argument(
        "--outcomes",
        choices=OUTCOME_SCHEMES,
        default=d.outcomes,
        help="logged: each scene's clips show the outcome its seed drew (the shipped model); both: store every "
        "clip under both outcomes of its decision and draw one with its probability at each visit",
    )
    parser.add_argument(
        "--target",
        choices=TARGET_SCHEMES,
        default=t.target,
        help="drawn: the x0 target is the clip's own future (the shipped model); mixture (needs --outcomes both): "
        "the exact posterior mean of x0 under both outcomes of the clip's decision given the noisy state",
    )
    return parser


def parse_dit_blocks(text: str) -> dict[str, ModelConfig]:
    """``--dit-blocks`` "SHARED,FULL" (e.g. "2,3") -> the two models' architectures."""
    parts = [p.strip() for p in str(text).split(",")]
    if len(parts) != 2 or not all(p.isdigit() and 1 <= int(p) <= 12 for p in parts):
        raise ConfigError(f"--dit-blocks: {text!r} is not two block counts 1-12 as SHARED,FULL (e.g. 2,3)")
    return {n: replace(MODEL_CONFIGS[n], dit_blocks=int(b)) for n, b in zip(("G_shared", "G_full"), parts, strict=True)}


def export_dir_of(args: argparse.Namespace) -> Path:
    """Where ``train`` exports: ``--export``, else the run dir's ``export/`` (never the shipped
    ``core/checkpoints`` unless asked: a short trial run would replace the planner's default weights)."""
    return Path(args.export) if args.export is not None else Path(args.run_dir) / "export"


def run_train(args: argparse.Namespace) -> dict:
    one_blas_thread()  # the clip workers' simulations too (forked after this)
    if args.threads:
        torch.set_num_threads(args.threads)
    malloc_kept = keep_freed_memory()
    spec = DataSpec(
        num_scenes=args.scenes,
        clips_per_scene=args.clips_per_scene,
        seed=args.seed,
        frames=args.clip_frames,
        outcomes=args.outcomes,
    )
    if args.target == "mixture" and args.outcomes != "both":
        raise ConfigError("--target: 'mixture' needs --outcomes both (the clips of both outcomes of each decision)")
    if args.decision_weight < 0:
        raise ConfigError(f"--decision-weight: {args.decision_weight} is negative (a loss weight is 1 + this)")
    if not 0.0 <= args.ego_perturb <= 1.0:
        raise ConfigError(f"--ego-perturb: {args.ego_perturb} is not a share in [0, 1]")
    if args.decision_weight > 0 and args.target != "mixture":
        raise ConfigError("--decision-weight: needs --target mixture (it weighs where a pair's two outcomes differ)")
    archs = parse_dit_blocks(args.dit_blocks)
    family_weights = parse_family_weights(args.family_weights)
    visible_weights = parse_family_weights(args.visible_weights, "--visible-weights")
    if visible_weights and args.outcomes != "both":
        raise ConfigError(
            "--visible-weights: needs --outcomes both (a pair's two stored futures show whether its deciding "
            "agent is generated)"
        )
    if args.bottleneck_features:
        archs = {n: replace(c, bottleneck_features=True) for n, c in archs.items()}
    extras = parse_extra_scenes(args.extra_scenes)
    if extras and args.extra_pairs == "visible" and args.outcomes != "both":
        raise ConfigError("--extra-pairs visible: needs --outcomes both (a pair's two futures show its deciding agent)")
    check_precision(args.precision, training_device(args.device))  # before the data: a missing GPU, an emulated bf16
    t0 = time.time()
    data = load_or_generate(spec, args.workers)
    extra_meta, extra_blocks = [], []  # the --extra-scenes clips, appended after the main cache's
    for family, n in extras:
        espec = extra_spec(spec, family, n)
        extra = load_or_generate(espec, args.workers)
        data, kept = append_extra_clips(data, extra, args.extra_pairs)
        first = espec.first_seed
        print(
            f"extra: {n} {family} scenes (seeds {first}-{first + n - 1}): {kept} of {len(extra['target'])} clips "
            f"kept ({args.extra_pairs} pairs)",
            flush=True,
        )
        extra_blocks.append((family, kept))
        extra_meta.append(
            {"family": family, "num_scenes": n, "first_seed": first, "data_key": espec.key(), "pairs": args.extra_pairs,
             "clips_kept": kept}
        )  # fmt: skip
        del extra
    val = load_or_generate(
        DataSpec(split="val", num_scenes=args.val_scenes, clips_per_scene=2, seed=args.seed), args.workers
    )
    data_min = (time.time() - t0) / 60
    print(f"data: {len(data['target'])} train clips, {len(val['target'])} val clips ({data_min:.1f} min)", flush=True)
    cfg = TrainConfig(
        steps=args.steps,
        budget_min=args.minutes,
        batch=args.batch,
        lr=args.lr,
        seed=args.seed,
        ckpt_every_min=args.ckpt_every_min,
        target=args.target,
        family_weights=family_weights,
        visible_weights=visible_weights,
        **{field: getattr(args, field) for field in LOSS_OPTIONS},
    )
    clip_weights = None
    if family_weights or visible_weights:
        fams = clip_families(data, spec, tuple(extra_blocks))
        clip_weights = family_clip_weights(fams, family_weights)
        if visible_weights:
            visible = visible_decision_pairs(data, cfg.decision_threshold)
            clip_weights = clip_weights * family_clip_weights(fams, visible_weights, where=visible)
            seen = {n: round(float(visible[fams == i].mean()), 3) for i, n in enumerate(FAMILIES)}
            print(f"pairs whose deciding agent is generated, per family: {seen}", flush=True)
        share = {n: round(float(clip_weights[fams == i].sum() / clip_weights.sum()), 3) for i, n in enumerate(FAMILIES)}
        print(
            f"family weights {dict(family_weights)}, visible weights {dict(visible_weights)}: clip shares {share}",
            flush=True,
        )
    meta = {
        "argv": sys.argv,
        "seed": args.seed,
        "data": asdict(spec),
        "data_key": spec.key(),
        "num_clips": int(len(data["target"])),
        **({"extra_data": extra_meta} if extra_meta else {}),
        "num_failed_scenes": int(data["num_failed"][0]) if "num_failed" in data else 0,
        "data_gen_min": round(data_min, 2),
        "train": asdict(cfg),
        "ego_perturb": asdict(PerturbConfig(prob=cfg.ego_perturb)) if cfg.ego_perturb > 0 else None,
        "features": asdict(FeatureConfig()),
        "git_commit": git_commit(),
        "generator_version": GENERATOR_VERSION,  # the procedural families that made the clips
        "torch": torch.__version__,
        "device": str(training_device(args.device)),
        "keep_freed_memory": malloc_kept,
    }
    if args.init is not None:  # what the fine-tune started from (its steps and time add to this run's)
        init_cfg = Path(args.init) / "config.json"
        start = json.loads(init_cfg.read_text()) if init_cfg.is_file() else {}
        meta["init"] = {
            "path": str(args.init),
            **{k: start.get(k) for k in ("steps", "train_time_min", "git_commit", "seed")},
        }
    summary = train(
        data, val, cfg, Path(args.run_dir), export_dir_of(args), meta,
        resume=not args.no_resume, init=args.init, model_configs=archs, clip_weights=clip_weights, device=args.device,
    )  # fmt: skip
    print(json.dumps(summary, indent=2), flush=True)
    return summary


def main(argv: list[str] | None = None) -> dict:
    return run_train(add_train_args(argparse.ArgumentParser(description="train G_shared and G_full")).parse_args(argv))


if __name__ == "__main__":
    main()
