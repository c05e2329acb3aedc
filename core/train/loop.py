"""The training loop of both models: AdamW, warmup + cosine lr driven by steps or wall time, EMA, DDP, precision."""

from __future__ import annotations

import contextlib
import copy
import ctypes
import ctypes.util
import json
import math
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from safetensors import SafetensorError
from torch.nn.parallel import DistributedDataParallel as DDP
from tqdm import tqdm

from ..augment import PerturbConfig, perturb_ego
from ..diffusion import VPSchedule
from ..errors import ConfigError
from ..generator import load_model
from ..model import MODEL_CONFIGS, ModelConfig, TrajectoryDiT
from .checkpoint import export_checkpoint, load_train_state, save_train_state
from .config import PRECISIONS, TrainConfig
from .data import batch_from_arrays, draw_clips, other_outcome, same_observation_pairs
from .objective import Objective, full_loss, shared_loss

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc mallopt parameters (malloc.h)


def keep_freed_memory(mmap_threshold: int = 32 << 20, trim_threshold: int = 1 << 30) -> bool:
    """Make glibc's malloc keep the memory a training step frees for the next step (Linux only; True if set).

    By default glibc serves each allocation over its adaptive mmap threshold with a fresh mmap and
    unmaps it on free, so every step's activations and gradients (1-8 MB tensors at batch 128) are
    page-faulted in anew, and zero-filled or copied into at that cost. Serving them from the heap up to
    ``mmap_threshold`` (glibc's maximum, 32 MB) and trimming the heap only past ``trim_threshold`` keeps
    those pages mapped. Values and results are unchanged; ``bench/bench_train_step.py`` measures it."""
    if not sys.platform.startswith("linux"):
        return False

    try:
        mallopt = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return mallopt(M_MMAP_THRESHOLD, mmap_threshold) == 1 and mallopt(M_TRIM_THRESHOLD, trim_threshold) == 1


# ----------------------------------------------------------------------------- loop


def lr_factor(progress: float, step: int, cfg: TrainConfig) -> float:
    if step < cfg.warmup:
        return (step + 1) / cfg.warmup
    p = min(max(progress, 0.0), 1.0)
    return cfg.lr_floor + (1 - cfg.lr_floor) * 0.5 * (1 + math.cos(math.pi * p))


BUDGET_NOTICE_STEPS = 50  # after this many steps of a (re)started run, train says if --minutes will cut it short


def projected_final_step(step0: int, step: int, seconds: float, elapsed_s: float, budget_s: float, steps: int) -> int:
    """Where the schedule will end: ``steps``, or earlier if the wall-clock budget runs out first at the
    rate this process has run so far (``step - step0`` steps in ``seconds``; ``elapsed_s`` of the budget's
    ``budget_s`` used, resumed time included)."""
    rate = (step - step0) / max(seconds, 1e-9)
    return min(steps, int(step + rate * max(budget_s - elapsed_s, 0.0)))


@torch.no_grad()
def ema_update(ema: torch.nn.Module, model: torch.nn.Module, decay: float):
    for pe, pm in zip(ema.parameters(), model.parameters()):
        pe.lerp_(pm.detach(), 1.0 - decay)


def bf16_matmul_is_native(device: torch.device) -> bool:
    """Whether ``device`` multiplies bfloat16 in hardware: a CUDA GPU that supports it, or a CPU with
    AVX512-BF16 or AMX. Elsewhere autocast emulates bfloat16 and the step is an order of magnitude slower
    than fp32's (an AVX2-only EPYC: 8.7 s against 0.69 s in ``bench/bench_train_step.py``, 12.5x)."""
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    probes = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")  # torch.cpu's (private) ISA probes
    return any(bool(getattr(torch.cpu, name, lambda: False)()) for name in probes)


TRAIN_DEVICES = ("auto", "cpu", "cuda")


def training_device(name: str = "auto") -> torch.device:
    """The device ``train`` runs on (``train --device``): "auto" this rank's CUDA GPU (``LOCAL_RANK`` under
    torchrun) where there is one, else the CPU; "cuda" that GPU or a one-line ConfigError; "cpu" the CPU."""
    if name not in TRAIN_DEVICES:
        raise ConfigError(f"--device: unknown device {name!r} (allowed: {', '.join(TRAIN_DEVICES)})")
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"--device cuda: CUDA is not available here (torch {torch.__version__})")
    if name == "cpu" or not torch.cuda.is_available():
        return torch.device("cpu")
    return torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}")


def check_precision(precision: str, device: torch.device) -> None:
    """Refuse an unknown precision (ValueError), and bf16 where ``device`` would only emulate it (ConfigError)."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision {precision!r} is not one of {', '.join(PRECISIONS)}")
    if precision == "bf16" and not bf16_matmul_is_native(device):
        raise ConfigError(
            f"--precision bf16: this {device.type} has no bfloat16 matmul unit (AVX512-BF16 or AMX), so autocast "
            "would emulate it at ~12x the fp32 step time; use --precision fp32"
        )


def autocast_context(cfg: TrainConfig, device: torch.device):
    """The forward pass's precision: ``cfg.precision`` "bf16" runs the linear layers' matmuls in bfloat16
    (``torch.autocast``; on an AVX512-BF16 CPU they are ~3.5x faster than fp32, and
    ``core.model.Attention`` keeps attention in fp32); "fp32" changes nothing. The weights, their gradients,
    AdamW and EMA stay fp32."""
    if cfg.precision == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


def optimiser_step(objectives, models, emas, opts, batch, gen: torch.Generator, cfg: TrainConfig, lr: float, step: int):
    """One training step of every model on one batch ``(feats, target, valid, other)``: the loss, backward,
    grad clip, AdamW at ``lr``, EMA (0.9 during warm-up). Returns each model's loss."""
    feats, tgt, val_mask, other = batch
    losses = {}
    for n, objective in objectives.items():
        for g in opts[n].param_groups:
            g["lr"] = lr
        with autocast_context(cfg, tgt.device):
            loss = objective(feats, tgt, val_mask, gen, other)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"non-finite {n} loss at step {step}")
        opts[n].zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(models[n].parameters(), cfg.grad_clip)
        opts[n].step()
        ema_update(emas[n], models[n], cfg.ema if step > cfg.warmup else 0.9)
        losses[n] = float(loss.detach())
    return losses


@torch.no_grad()
def evaluate_loss(models, schedule, data, cfg: TrainConfig, device, n: int = 512) -> dict[str, float]:
    gen = torch.Generator().manual_seed(1234)
    idx = np.arange(min(n, len(data["target"])))
    plain = replace(cfg, collision_weight=0.0, offroad_weight=0.0)  # the x0 loss, comparable across penalties
    out = {}
    for name, m in models.items():
        m.eval()
        losses = []
        for s in range(0, len(idx), 128):
            feats, tgt, val = batch_from_arrays(data, idx[s : s + 128], device)
            if name == "G_shared":
                losses.append(float(shared_loss(m, schedule, feats, tgt, val, gen)))
            else:
                losses.append(float(full_loss(m, schedule, feats, tgt, val, gen, plain)))
        out[name] = float(np.mean(losses))
        m.train()
    return out


def train(
    data: dict[str, np.ndarray],
    val: dict[str, np.ndarray] | None,
    cfg: TrainConfig,
    run_dir: Path,
    export_dir: Path | None,
    meta: dict,
    resume: bool = True,
    progress: bool = True,
    model_names: tuple[str, ...] = ("G_shared", "G_full"),
    init: Path | None = None,
    model_configs: dict[str, ModelConfig] | None = None,
    clip_weights: np.ndarray | None = None,
    device: str = "auto",
) -> dict:
    """Train the models on clip arrays; returns a summary dict. Checkpoints land in run_dir.

    ``init``: an exported checkpoint folder whose weights start both the models and their EMA (a
    fine-tune; ignored when resuming from run_dir's train state). ``model_configs``: per model name, an
    architecture other than ``MODEL_CONFIGS``' (the exported files record the one trained). ``clip_weights``:
    per stored clip, its sampling weight (``draw_clips``; None = uniform). ``device``: ``training_device``'s."""
    ddp = int(os.environ.get("WORLD_SIZE", "1")) > 1
    rank = int(os.environ.get("RANK", "0"))
    if ddp:
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    device = training_device(device)
    check_precision(cfg.precision, device)
    torch.manual_seed(cfg.seed)
    schedule = VPSchedule()
    archs = {n: (model_configs or {}).get(n, MODEL_CONFIGS[n]) for n in model_names}
    models = {n: TrajectoryDiT(archs[n]).to(device) for n in model_names}
    emas = {n: copy.deepcopy(m).eval().requires_grad_(False) for n, m in models.items()}
    opts = {
        n: torch.optim.AdamW(m.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, betas=(0.9, 0.99))
        for n, m in models.items()
    }

    state_path = run_dir / "train_state.safetensors"
    step, elapsed0 = 0, 0.0
    if resume and state_path.exists():
        try:
            step, elapsed0 = load_train_state(state_path, models, emas, opts)
        except (RuntimeError, KeyError, SafetensorError) as err:  # a missing tensor or a shape mismatch
            raise ConfigError(
                f"{state_path}: the saved train state does not fit the models to train (another architecture, "
                f"e.g. --dit-blocks?); resume with the same options or pass --no-resume ({str(err).splitlines()[0]})"
            ) from None
        print(f"resumed from {state_path} at step {step} ({elapsed0 / 60:.1f} min)", flush=True)
    elif init is not None:
        for n in model_names:
            start_model = load_model(Path(init) / f"{n}.safetensors", n)
            if start_model.cfg != archs[n]:
                raise ConfigError(
                    f"--init: {Path(init) / f'{n}.safetensors'} has another architecture than the {n} trained "
                    f"(dit_blocks {start_model.cfg.dit_blocks} vs {archs[n].dit_blocks}, or another field)"
                )
            start = start_model.state_dict()
            models[n].load_state_dict(start)
            emas[n].load_state_dict(start)
        print(f"initialised from {init}", flush=True)
    objectives = {n: Objective(m, n, schedule, cfg) for n, m in models.items()}
    if ddp:  # the loss runs inside DDP's forward so that gradients are all-reduced
        ids = [device.index] if device.type == "cuda" else None
        objectives = {n: DDP(o, device_ids=ids) for n, o in objectives.items()}
    world = int(os.environ.get("WORLD_SIZE", "1"))
    same_obs = None
    if cfg.decision_weight > 0 and cfg.target != "mixture":
        raise ValueError("decision_weight needs target 'mixture' (it weighs where a pair's two outcomes differ)")
    if cfg.target == "mixture":
        if "outcome_p" not in data:
            raise ValueError("target 'mixture' needs clips stored under both outcomes (--outcomes both)")
        same_obs = same_observation_pairs(data)
        if rank == 0:
            print(f"mixture target: {int(same_obs.sum())} of {len(same_obs)} clip pairs share their observation")
    rng = np.random.default_rng([cfg.seed, rank, step])
    gen = torch.Generator().manual_seed(cfg.seed * 1000 + rank * 17 + step)
    t0 = time.time()
    last_ckpt = time.time()
    log_path = run_dir / "log.jsonl"
    run_dir.mkdir(parents=True, exist_ok=True)
    ema_loss = {n: None for n in models}
    bar = tqdm(total=cfg.steps, initial=step, desc="train", disable=not progress or rank != 0, mininterval=5.0)
    step0 = step

    def checkpoint(final: bool = False):
        if rank != 0:
            return
        el = elapsed0 + time.time() - t0
        info = dict(meta, train_time_min=round(el / 60, 2), steps=step)
        save_train_state(state_path, models, emas, opts, step, el, info)
        if export_dir is not None:
            ended = {"ended_by": ended_by()} if final else {}
            export_checkpoint(export_dir, emas, dict(info, final=final, last_loss=ema_loss, **ended))

    def ended_by() -> str:  # what ended the lr schedule: --steps, or the wall-clock budget (--minutes)
        return "steps" if step >= cfg.steps else "budget"

    while step < cfg.steps:
        elapsed = elapsed0 + time.time() - t0
        progress_frac = max(step / cfg.steps, elapsed / (cfg.budget_min * 60))
        if progress_frac >= 1.0:
            break
        fac = lr_factor(progress_frac, step, cfg)
        idx = draw_clips(data, rng, cfg.batch // world, clip_weights)
        feats, tgt, val_mask = batch_from_arrays(data, idx, device)
        other = None if same_obs is None else other_outcome(data, idx, same_obs, device)
        if cfg.ego_perturb > 0:
            aug_gen = torch.Generator().manual_seed(cfg.seed * 1000 + rank * 17 + step + 7919)
            feats, tgt, other_tgt, _ = perturb_ego(
                feats, tgt, val_mask, None if other is None else other.target, None if other is None else other.valid,
                aug_gen, PerturbConfig(prob=cfg.ego_perturb),
            )  # fmt: skip
            if other is not None:
                other = replace(other, target=other_tgt)
        losses = optimiser_step(
            objectives, models, emas, opts, (feats, tgt, val_mask, other), gen, cfg, cfg.lr * fac, step
        )
        for n, v in losses.items():
            ema_loss[n] = v if ema_loss[n] is None else 0.98 * ema_loss[n] + 0.02 * v
        step += 1
        bar.update()
        if step - step0 == BUDGET_NOTICE_STEPS and rank == 0:
            secs = time.time() - t0
            end = projected_final_step(step0, step, secs, elapsed0 + secs, cfg.budget_min * 60, cfg.steps)
            if end < cfg.steps:  # the wall-clock budget, not --steps, will end this run's lr schedule
                bar.write(
                    f"budget: at {60 * (step - step0) / secs:.0f} steps/min the {cfg.budget_min:g}-minute "
                    f"budget (--minutes) ends the schedule near step {end:,} of {cfg.steps:,}"
                )
        if step % cfg.log_every == 0 and rank == 0:
            rec = {"step": step, "min": round((elapsed0 + time.time() - t0) / 60, 2), "lr": cfg.lr * fac}
            rec.update({f"loss_{n}": round(v, 5) for n, v in ema_loss.items()})
            bar.set_postfix({n: f"{v:.4f}" for n, v in ema_loss.items()})
            if val is not None and step % (cfg.log_every * 10) == 0:
                rec.update(
                    {f"val_{n}": round(v, 5) for n, v in evaluate_loss(emas, schedule, val, cfg, device).items()}
                )
            with open(log_path, "a") as fh:
                fh.write(json.dumps(rec) + "\n")
        if time.time() - last_ckpt > cfg.ckpt_every_min * 60:
            checkpoint()
            last_ckpt = time.time()
    bar.close()
    checkpoint(final=True)
    summary = {
        "steps": step,
        "ended_by": ended_by(),
        "train_time_min": round((elapsed0 + time.time() - t0) / 60, 2),
        "loss": ema_loss,
    }
    if val is not None and rank == 0:
        summary["val"] = evaluate_loss(emas, schedule, val, cfg, device)
    if ddp:
        dist.destroy_process_group()
    return summary
