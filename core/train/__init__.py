"""Dataset generation from the procedural families + the training loop of G_shared and G_full.

Clips: for each (family, seed) scene, ``clips_per_scene`` frames: always the start frame (where the
planner starts and the model report measures mode coverage), then frames drawn mostly BEFORE the
first decision frame (where multimodality lives), some anywhere up to the last frame with a full
8 s future, and a few later ones with a partly valid future (masked out of the loss). The dataset
is cached as safetensors under ``data_cache/``.

Training: both models in one loop on the same batches, AdamW, linear warmup + cosine decay driven by
progress = max(step / steps, elapsed / budget) (the CPU is shared, so wall time is the real budget),
EMA weights, resumable safetensors checkpoints (model + EMA + optimiser + step), CPU by default,
CUDA when present, DDP under torchrun (WORLD_SIZE set). G_full: random pivot t_b in [1 s, 6 s],
short-term conditioning dropout 0.5 (mask zero, all frames noised), and the known frames of x_h
kept noised to the current level (pivot inputs) or clean (direct assignment) with probability 0.5 each.

The package: ``config`` (DataSpec, TrainConfig), ``data`` (clips, cache, batches, the mixture target's
other outcome), ``objective`` (losses, Objective), ``checkpoint`` (train state, export), ``loop`` (train).
The command line is coplanner_viz.cli_train.
"""

from .checkpoint import export_checkpoint, git_commit, load_train_state, save_train_state
from .config import (
    CACHE_DIR,
    CLIP_FRAME_SCHEMES,
    FEATURE_KEYS,
    HALF_KEYS,
    OUTCOME_SCHEMES,
    PRECISIONS,
    REPO,
    RUNS_DIR,
    TARGET_SCHEMES,
    DataSpec,
    TrainConfig,
)
from .data import (
    OtherOutcome,
    _scene_clips,
    _scene_versions,
    append_extra_clips,
    batch_from_arrays,
    clip_families,
    clip_frames,
    decision_weights,
    draw_clips,
    extra_spec,
    family_clip_weights,
    generate_clips,
    load_or_generate,
    mixture_target,
    other_outcome,
    parse_extra_scenes,
    parse_family_weights,
    same_observation_pairs,
    start_clips,
    visible_decision_pairs,
)
from .loop import (
    BUDGET_NOTICE_STEPS,
    M_MMAP_THRESHOLD,
    M_TRIM_THRESHOLD,
    autocast_context,
    bf16_matmul_is_native,
    check_precision,
    ema_update,
    evaluate_loss,
    keep_freed_memory,
    lr_factor,
    optimiser_step,
    projected_final_step,
    train,
    training_device,
)
from .objective import Objective, _with_penalties, full_loss, shared_loss

__all__ = [
    "BUDGET_NOTICE_STEPS",
    "CACHE_DIR",
    "CLIP_FRAME_SCHEMES",
    "DataSpec",
    "FEATURE_KEYS",
    "HALF_KEYS",
    "M_MMAP_THRESHOLD",
    "M_TRIM_THRESHOLD",
    "OUTCOME_SCHEMES",
    "Objective",
    "OtherOutcome",
    "PRECISIONS",
    "REPO",
    "RUNS_DIR",
    "TARGET_SCHEMES",
    "TrainConfig",
    "_scene_clips",
    "_scene_versions",
    "_with_penalties",
    "append_extra_clips",
    "autocast_context",
    "batch_from_arrays",
    "bf16_matmul_is_native",
    "check_precision",
    "clip_families",
    "clip_frames",
    "decision_weights",
    "draw_clips",
    "ema_update",
    "evaluate_loss",
    "export_checkpoint",
    "extra_spec",
    "family_clip_weights",
    "full_loss",
    "git_commit",
    "generate_clips",
    "keep_freed_memory",
    "load_or_generate",
    "load_train_state",
    "lr_factor",
    "mixture_target",
    "optimiser_step",
    "other_outcome",
    "parse_extra_scenes",
    "parse_family_weights",
    "projected_final_step",
    "same_observation_pairs",
    "save_train_state",
    "shared_loss",
    "start_clips",
    "train",
    "training_device",
    "visible_decision_pairs",
]
