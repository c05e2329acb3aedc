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
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import math
import os
import subprocess
import sys
import time
import zlib
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from .augment import PerturbConfig, perturb_ego
from .diffusion import VPSchedule, add_noise, sample_times, x0_loss
from .errors import ConfigError
from .families.common import GENERATOR_VERSION
from .features import FeatureConfig, Features, build_training_clip
from .model import MODEL_CONFIGS, ModelConfig, TrajectoryDiT
from .observation import ego_states_from_log
from .plausibility import collision_penalty, offroad_penalty

REPO = Path(__file__).resolve().parent.parent
CACHE_DIR = REPO / "data_cache"
RUNS_DIR = REPO / "runs"
FEATURE_KEYS = (
    "agents", "agents_attr", "agents_mask", "lanes", "lanes_attr", "lanes_mask", "route", "route_mask",
    "gen_current", "gen_mask", "gen_sizes", "gen_types",
)  # fmt: skip
HALF_KEYS = ("agents", "lanes", "route")  # stored as float16 (context only; targets stay float32)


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
    import ctypes
    import ctypes.util

    try:
        mallopt = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return mallopt(M_MMAP_THRESHOLD, mmap_threshold) == 1 and mallopt(M_TRIM_THRESHOLD, trim_threshold) == 1


CLIP_FRAME_SCHEMES = ("start", "uniform")
OUTCOME_SCHEMES = ("logged", "both")
TARGET_SCHEMES = ("drawn", "mixture")
PRECISIONS = ("fp32", "bf16")


@dataclass(frozen=True)
class DataSpec:
    split: str = "train"
    num_scenes: int = 12000
    clips_per_scene: int = 3
    before_decision: float = 0.6  # share of extra clips drawn before the first decision frame
    late: float = 0.1  # share of extra clips after frame F - 81 (future partly valid)
    history_back: int = 10  # [frames] earliest clip frame = start_frame - history_back
    seed: int = 0
    # "start": the start frame is always a clip, the others as above (every shipped generator so far);
    # "uniform": every clip frame uniform over the closed-loop range [start - history_back, F - 41]
    # (the start-frame scheme over-samples the start frame ~20x, docs/model.md)
    frames: str = "start"
    # "logged": each scene's clips show the outcome its seed drew (every shipped generator so far);
    # "both": each clip is stored under both outcomes of the scene's decision, with the probability of
    # each, and training draws one of the two afresh at every visit (``draw_clips``), so a scene seen
    # E times over the run shows its outcomes at frequency ~p instead of one drawn label E times
    outcomes: str = "logged"
    # "": every family, interleaved (``split_items``); a family name: that family's scenes only, seeds
    # ``first_seed``, ``first_seed + 1``, ... of the split (``train --extra-scenes``: more scenes of one
    # family than the interleaved split holds, with seeds after the main cache's)
    family: str = ""
    first_seed: int = 0

    def __post_init__(self):
        if self.family:
            from .families import FAMILIES

            if self.family not in FAMILIES:
                raise ValueError(f"family {self.family!r}: expected one of {', '.join(FAMILIES)}")
        elif self.first_seed:
            raise ValueError("first_seed needs a family (the interleaved split starts at seed 0)")
        if self.frames not in CLIP_FRAME_SCHEMES:
            raise ValueError(f"clip frames {self.frames!r}: expected one of {', '.join(CLIP_FRAME_SCHEMES)}")
        if self.outcomes not in OUTCOME_SCHEMES:
            raise ValueError(f"outcomes {self.outcomes!r}: expected one of {', '.join(OUTCOME_SCHEMES)}")

    def key(self) -> str:
        d = asdict(self)
        for field, default in (("frames", "start"), ("outcomes", "logged"), ("family", ""), ("first_seed", 0)):
            if d[field] == default:  # added later: the defaults keep the earlier caches' keys
                d.pop(field)
        blob = json.dumps(d, sort_keys=True) + json.dumps(asdict(FeatureConfig()), sort_keys=True)
        blob += GENERATOR_VERSION  # scenes change with the families' version
        name = f"{self.split}-{self.family}" if self.family else self.split
        return f"{name}-{self.num_scenes}x{self.clips_per_scene}-{hashlib.sha1(blob.encode()).hexdigest()[:8]}"

    def items(self) -> list[tuple[str, int]]:
        """The (family, seed) pairs whose clips this spec stores, in the cache's order."""
        from .families import split_items
        from .families.splits import SEED_BASE

        if not self.family:
            return split_items(self.split, self.num_scenes)
        return [(self.family, SEED_BASE[self.split] + self.first_seed + i) for i in range(self.num_scenes)]


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 20000  # optimiser steps per model (upper bound; the time budget usually ends first)
    budget_min: float = 80.0  # [min] wall-time budget of the schedule
    batch: int = 128
    lr: float = 1e-3
    weight_decay: float = 0.01
    warmup: int = 300  # [steps]
    lr_floor: float = 0.05  # final lr as a fraction of lr
    ema: float = 0.999
    grad_clip: float = 1.0
    p_drop_cond: float = 0.5  # G_full short-term conditioning dropout
    p_noisy_known: float = 0.5  # known frames of x_h re-noised (pivot) instead of clean (direct)
    tb_min: int = 10  # [frames] 1 s
    tb_max: int = 60  # [frames] 6 s
    # weight of the ego-agent overlap penalty on x0_hat (``collision_penalty``); 0 = plain x0 loss
    # (every shipped generator up to the third)
    collision_weight: float = 0.0
    # who the overlap penalty's gradient moves: "ego" (the agents' futures stay pure predictions) or "both"
    collision_moves: str = "ego"
    # weight of the ego's off-road penalty on x0_hat beyond the logged future's (``offroad_penalty``)
    offroad_weight: float = 0.0
    collision_alpha_power: float = 2.0  # both penalties are weighted by alpha(h)^this (higher: lower noise only)
    # x0 target: "drawn" = the clip's own future (every shipped generator so far); "mixture" (needs
    # "both"-outcome data) = the exact posterior mean of x0 under the pair's two outcomes given the noisy
    # state, E[x0 | x_h, obs] = w mu_drawn + (1 - w) mu_other (``mixture_target``): the same minimiser,
    # without the coin flip of the drawn outcome in the target
    target: str = "drawn"
    known_sd: float = 0.05  # [model units] "mixture": how finely G_full's clean known frames tell the outcomes apart
    # x0 loss weight of the elements where a pair's two outcomes differ (the decision: the ego and the
    # deciding agent after it), as 1 + this (``decision_weights``; needs target "mixture"); 0 = plain
    # (every shipped generator up to the fourth). The weight is a function of the observation, so the
    # loss's minimiser, E[x0 | x_h, obs], stays the same; only the share of the loss that says p grows
    decision_weight: float = 0.0
    decision_threshold: float = 0.1  # [model units] rms difference of a frame that counts as "differs"
    # share of each batch's clips whose ego is moved off its logged path and shown the way back
    # (``core.augment.perturb_ego``, closed-loop recovery); 0 = off (every shipped generator so far)
    ego_perturb: float = 0.0
    # per family, how much more often its clips are drawn than a uniform draw would ("cut_in" -> 2.0:
    # twice as often); families not named keep 1 (``family_clip_weights``); () = uniform (every shipped
    # generator before the seventh)
    family_weights: tuple[tuple[str, float], ...] = ()
    # per family, the extra factor on its pairs whose deciding agent is generated (``visible_decision_pairs``;
    # "narrow_passing" -> 4.0: those pairs drawn 4x as often as the family's other pairs); () = off (every
    # shipped generator so far)
    visible_weights: tuple[tuple[str, float], ...] = ()
    # arithmetic of the forward pass: "fp32", or "bf16" = autocast's bfloat16 matmuls (fp32 weights, optimiser,
    # attention and loss; ``autocast_context``); every shipped generator so far: fp32
    precision: str = "fp32"
    ckpt_every_min: float = 4.0  # [min]
    log_every: int = 50  # [steps]
    seed: int = 0


# ----------------------------------------------------------------------------- data


def _families():
    try:
        from . import families

        return families
    except ImportError:
        return None


def clip_frames(scene, n: int, spec: DataSpec, rng: np.random.Generator) -> list[int]:
    """n clip frames for one scene: the start frame, then mostly before the first decision
    (``spec.frames == "start"``), or all uniform over the closed-loop range (``"uniform"``)."""
    F = scene.num_frames
    lo = max(scene.start_frame - spec.history_back, 0)
    hi = F - 1 - 80
    if spec.frames == "uniform":
        return [int(f) for f in rng.integers(lo, max(F - 41, lo) + 1, size=n)]
    decs = [d.get("decision_frame") for d in scene.metadata.get("decisions", []) if d.get("decision_frame") is not None]
    dec = int(min(decs)) if decs else hi
    frames = [min(scene.start_frame, hi)]
    for _ in range(n - 1):
        u = rng.random()
        if u < spec.before_decision:
            frames.append(int(rng.integers(lo, max(min(dec, hi), lo) + 1)))
        elif u < spec.before_decision + spec.late:
            frames.append(int(rng.integers(hi, max(F - 41, hi) + 1)))
        else:
            frames.append(int(rng.integers(lo, hi + 1)))
    return frames


def _scene_versions(fam, family: str, seed: int, spec: DataSpec) -> list[tuple[object, float]]:
    """(scene, probability of the outcome it shows) pairs: the logged scene with probability 1 ("logged"),
    or the scene under each outcome of its decision with that outcome's probability ("both")."""
    if spec.outcomes == "logged":
        return [(fam.generate_scene(family, seed), 1.0)]
    scenes = fam.generate_scene_outcomes(family, seed)
    probability = next(iter(scenes.values())).metadata["decisions"][0]["probability"]
    return [(s, float(probability[o])) for o, s in scenes.items()]


def _scene_clips(args) -> dict[str, np.ndarray]:
    family, seed, spec = args
    torch.set_num_threads(1)
    fam = _families()
    try:
        versions = _scene_versions(fam, family, seed, spec)
    except Exception as err:  # noqa: BLE001 - a family that cannot build this seed is skipped (counted)
        return {"error": f"{family} {seed}: {err!r}"[:300]}
    rng = np.random.default_rng([spec.seed, seed, zlib.crc32(family.encode())])
    frames = clip_frames(versions[0][0], spec.clips_per_scene, spec, rng)
    extra = ("outcome_p",) if spec.outcomes == "both" else ()
    out: dict[str, list] = {k: [] for k in FEATURE_KEYS + ("target", "valid") + extra}
    ego_states = [ego_states_from_log(scene) for scene, _ in versions]
    for f in frames:  # "both": the clips of one frame are consecutive, one per outcome (see draw_clips)
        for (scene, prob), es in zip(versions, ego_states):
            clip = build_training_clip(scene, f, ego_states=es)
            for k in FEATURE_KEYS:
                out[k].append(getattr(clip.features, k)[0].numpy())
            out["target"].append(clip.target.numpy())
            out["valid"].append(clip.valid.numpy())
            if extra:
                out["outcome_p"].append(np.float32(prob))
    return {k: np.stack(v) for k, v in out.items()}


def draw_clips(
    data: dict[str, np.ndarray], rng: np.random.Generator, n: int, weights: np.ndarray | None = None
) -> np.ndarray:
    """n clip indices drawn uniformly; for "both"-outcome data (``outcome_p``, clips in consecutive pairs of
    one scene and frame) a pair is drawn uniformly and then one of its outcomes with its probability.

    ``weights``: one sampling weight per stored clip (``family_clip_weights``; a pair is drawn with its first
    clip's weight) instead of the uniform draw."""
    both = "outcome_p" in data
    units = len(data["target"]) // 2 if both else len(data["target"])
    if weights is None:
        unit = rng.integers(0, units, n)
    else:
        cdf = np.cumsum(weights[::2] if both else weights, dtype=np.float64)
        unit = np.minimum(np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right"), units - 1)
    if not both:
        return unit
    return 2 * unit + (rng.random(n) >= data["outcome_p"][2 * unit])


def clip_families(data: dict[str, np.ndarray], spec: DataSpec, extra: tuple[tuple[str, int], ...] = ()) -> np.ndarray:
    """The family (its index in ``core.families.FAMILIES``) of every stored clip of a training cache.

    Read from the cache's layout: ``DataSpec.items`` (the split's families interleaved scene by scene), and each scene
    stores ``clips_per_scene`` frames (times its two outcomes for "both" data) as consecutive rows. ``extra``:
    (family, clips) blocks appended after the cache's rows (``append_extra_clips``), in order. A cache with
    skipped scenes has no such layout and is refused."""
    from .families import FAMILIES

    rows = spec.clips_per_scene * (2 if spec.outcomes == "both" else 1)
    failed = int(data["num_failed"][0]) if "num_failed" in data else 0
    main = len(data["target"]) - sum(n for _, n in extra)
    if failed or main != spec.num_scenes * rows:
        raise ConfigError(
            f"{spec.key()}: {main} clips where {spec.num_scenes} scenes x {rows} were expected "
            f"({failed} scenes failed to generate), so the clips' families are unknown; drop --family-weights and "
            "--visible-weights"
        )
    scene_family = np.array([FAMILIES.index(f) for f, _ in spec.items()])
    blocks = [np.repeat(scene_family, rows)] + [np.full(n, FAMILIES.index(f), dtype=np.int64) for f, n in extra]
    return np.concatenate(blocks)


def family_clip_weights(
    families: np.ndarray, weights: tuple[tuple[str, float], ...], where: np.ndarray | None = None
) -> np.ndarray:
    """Per clip, its family's weight in ``weights`` (1 for a family not named); with ``where`` (bool per
    clip), only on the clips where it is True (1 elsewhere)."""
    from .families import FAMILIES

    table = np.ones(len(FAMILIES))
    for name, w in weights:
        table[FAMILIES.index(name)] = w
    out = table[families]
    return out if where is None else np.where(where, out, 1.0)


def visible_decision_pairs(data: dict[str, np.ndarray], threshold: float = 0.1, chunk: int = 4096) -> np.ndarray:
    """Per stored clip of "both"-outcome data, whether its pair shows the deciding agent's two futures: some
    generated agent other than the ego differs between the two stored outcomes by more than ``threshold``
    model units rms over the frames valid in both. False where the deciding agent is not among the
    generated ones (e.g. an oncoming car beyond the feature radius), so the pair teaches no agent's
    decision. Both clips of a pair get the pair's flag."""
    target, valid = data["target"], data["valid"]  # (2P, A, T, D), (2P, A, T)
    out = np.zeros(len(target) // 2, dtype=bool)
    for s in range(0, len(out), chunk):
        a, b = target[2 * s : 2 * (s + chunk) : 2], target[2 * s + 1 : 2 * (s + chunk) : 2]
        v = valid[2 * s : 2 * (s + chunk) : 2] & valid[2 * s + 1 : 2 * (s + chunk) : 2]  # (p, A, T)
        sq = ((a.astype(np.float64) - b) ** 2).sum(-1) * v  # (p, A, T)
        rms = np.sqrt(sq.sum(-1) / np.maximum(v.sum(-1), 1))  # (p, A)
        out[s : s + chunk] = (rms[:, 1:] > threshold).any(1)
    return np.repeat(out, 2)


def parse_family_weights(text: str, option: str = "--family-weights") -> tuple[tuple[str, float], ...]:
    """``--family-weights`` "cut_in=2,narrow_passing=1.5" -> (("cut_in", 2.0), ("narrow_passing", 1.5)); ``option``
    names the option in the errors."""
    from .families import FAMILIES

    out = []
    for part in filter(None, (p.strip() for p in str(text).split(","))):
        name, eq, value = part.partition("=")
        name = name.strip()
        try:
            w = float(value) if eq else float("nan")
        except ValueError:
            w = float("nan")
        if name not in FAMILIES:
            raise ConfigError(f"{option}: {name!r} is not a family (one of {', '.join(FAMILIES)})")
        if not (np.isfinite(w) and w > 0):
            raise ConfigError(f"{option}: {part!r} needs a positive number after '=' (e.g. {name}=2)")
        if any(n == name for n, _ in out):
            raise ConfigError(f"{option}: {name!r} is named twice")
        out.append((name, w))
    return tuple(out)


def parse_extra_scenes(text: str) -> tuple[tuple[str, int], ...]:
    """``--extra-scenes`` "narrow_passing=16000" -> (("narrow_passing", 16000),)."""
    from .families import FAMILIES

    out = []
    for part in filter(None, (p.strip() for p in str(text).split(","))):
        name, eq, value = (x.strip() for x in part.partition("="))
        if name not in FAMILIES:
            raise ConfigError(f"--extra-scenes: {name!r} is not a family (one of {', '.join(FAMILIES)})")
        if not (eq and value.isdigit() and int(value) > 0):
            raise ConfigError(
                f"--extra-scenes: {part!r} needs a positive whole number of scenes after '=' (e.g. {name}=8000)"
            )
        if any(n == name for n, _ in out):
            raise ConfigError(f"--extra-scenes: {name!r} is named twice")
        out.append((name, int(value)))
    return tuple(out)


def extra_spec(spec: DataSpec, family: str, num_scenes: int) -> DataSpec:
    """The DataSpec of ``num_scenes`` more scenes of ``family`` for a main cache ``spec``: the same clip
    scheme, the family's seeds after the ones the main cache's interleaved split used."""
    from .families import FAMILIES

    return replace(spec, num_scenes=num_scenes, family=family, first_seed=-(-spec.num_scenes // len(FAMILIES)))


def append_extra_clips(
    data: dict[str, np.ndarray], extra: dict[str, np.ndarray], pairs: str, threshold: float = 0.1
) -> tuple[dict[str, np.ndarray], int]:
    """``data`` with ``extra``'s clips (one family's scenes, ``extra_spec``) appended: all of them (``pairs``
    "all") or only its pairs whose deciding agent is generated ("visible", ``visible_decision_pairs``; needs
    "both"-outcome data, and keeps each pair whole). Returns the new arrays and the number of clips appended
    (``clip_families``' ``extra``)."""
    if pairs == "visible":
        if "outcome_p" not in extra:
            raise ConfigError(
                "--extra-pairs visible: needs --outcomes both (a pair's two futures show its deciding agent)"
            )
        keep = np.flatnonzero(visible_decision_pairs(extra, threshold))
    elif pairs == "all":
        keep = np.arange(len(extra["target"]))
    else:
        raise ValueError(f"extra pairs {pairs!r}: expected 'visible' or 'all'")
    out = {k: (v if k == "num_failed" else np.concatenate([v, extra[k][keep]])) for k, v in data.items()}
    return out, int(len(keep))


def generate_clips(spec: DataSpec, workers: int = 2, progress: bool = True) -> dict[str, np.ndarray]:
    """All clips of a DataSpec as arrays (N, ...); scene generation + features, ``workers`` processes."""
    from tqdm import tqdm

    fam = _families()
    if fam is None:
        raise RuntimeError("core.families is not available yet: cannot generate training clips")
    items = [(f, s, spec) for f, s in spec.items()]
    parts = []
    bar = tqdm(total=len(items), desc=f"clips {spec.split}", unit="scene", disable=not progress)
    if workers > 1:
        import multiprocessing as mp

        with mp.get_context("fork").Pool(workers) as pool:
            for part in pool.imap(_scene_clips, items, chunksize=16):
                parts.append(part)
                bar.update()
    else:
        for it in items:
            parts.append(_scene_clips(it))
            bar.update()
    bar.close()
    errors = [p["error"] for p in parts if "error" in p]
    parts = [p for p in parts if "error" not in p]
    if errors:
        print(f"skipped {len(errors)} of {len(items)} scenes that failed to generate, e.g. {errors[:3]}", flush=True)
    if not parts:
        raise RuntimeError(f"no scene could be generated for {spec}")
    data = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    data["num_failed"] = np.array([len(errors)])
    for k in HALF_KEYS:
        data[k] = data[k].astype(np.float16)
    return data


def load_or_generate(spec: DataSpec, workers: int = 2, regenerate: bool = False) -> dict[str, np.ndarray]:
    from safetensors.numpy import load_file, save_file

    path = CACHE_DIR / f"{spec.key()}.safetensors"
    if path.exists() and not regenerate:
        return load_file(str(path))
    data = generate_clips(spec, workers)
    from .atomic import atomic_path

    with atomic_path(path) as tmp:
        save_file({k: np.ascontiguousarray(v) for k, v in data.items()}, str(tmp))
    return data


def batch_from_arrays(
    data: dict[str, np.ndarray], idx: np.ndarray, device="cpu"
) -> tuple[Features, torch.Tensor, torch.Tensor]:
    """Features (B, ...), target (B, A, T, D), valid (B, A, T) for clip indices idx."""
    t = {}
    for k in FEATURE_KEYS:
        v = torch.from_numpy(np.ascontiguousarray(data[k][idx]))
        t[k] = v.float() if v.dtype == torch.float16 else v
    B = len(idx)
    feats = Features(**t, origin=torch.zeros(B, 3, dtype=torch.float64), gen_ids=()).to(device)
    target = torch.from_numpy(data["target"][idx]).to(device)
    valid = torch.from_numpy(data["valid"][idx]).to(device)
    return feats, target, valid


def start_clips(data: dict[str, np.ndarray], spec: DataSpec, scenes: np.ndarray | None = None) -> np.ndarray:
    """Clip index of each scene's start frame (its first clip; under "both" outcomes the first outcome's,
    whose other outcome follows) for scene numbers ``scenes`` (default: all) of ``spec``'s split order.
    Raises ValueError when failed scenes were skipped, since the clips' scenes are then unknown."""
    per_scene = spec.clips_per_scene * (2 if spec.outcomes == "both" else 1)
    if int(data["num_failed"][0]) or len(data["target"]) != per_scene * spec.num_scenes:
        raise ValueError(f"{spec.key()}: some scenes failed to generate, so which clip is whose is unknown")
    scenes = np.arange(spec.num_scenes) if scenes is None else np.asarray(scenes)
    return scenes * per_scene


def same_observation_pairs(data: dict[str, np.ndarray], chunk: int = 4096) -> np.ndarray:
    """(N / 2,) bool per clip pair of "both"-outcome data: are the two outcomes' features identical (the
    observation does not yet reveal the outcome, so the pair is a two-point mixture for that observation)?"""
    n = len(data["target"]) // 2
    out = np.ones(n, bool)
    for s in range(0, n, chunk):
        sl = slice(2 * s, 2 * min(s + chunk, n))
        for k in FEATURE_KEYS:
            v = data[k][sl]
            out[s : s + chunk] &= (v[0::2] == v[1::2]).reshape(len(v) // 2, -1).all(1)
    return out


@dataclass(frozen=True)
class OtherOutcome:
    """For each clip of a batch, its pair's other outcome: future (B, A, T, D), valid (B, A, T), the log
    probabilities of the drawn and the other outcome (B,), and whether the pair shares its observation (B,)."""

    target: torch.Tensor
    valid: torch.Tensor
    log_p: torch.Tensor
    log_q: torch.Tensor
    mixable: torch.Tensor

    def cut(self, T: int) -> OtherOutcome:
        return replace(self, target=self.target[:, :, :T], valid=self.valid[:, :, :T])


def other_outcome(data: dict[str, np.ndarray], idx: np.ndarray, same_obs: np.ndarray, device="cpu") -> OtherOutcome:
    other = idx ^ 1  # "both" data: the two outcomes of a clip are consecutive (see draw_clips)
    p, q = data["outcome_p"][idx].astype(np.float64), data["outcome_p"][other].astype(np.float64)

    def log(v):
        return torch.from_numpy(np.log(np.maximum(v, 1e-12))).float().to(device)

    return OtherOutcome(
        target=torch.from_numpy(data["target"][other]).to(device),
        valid=torch.from_numpy(data["valid"][other]).to(device),
        log_p=log(p),
        log_q=log(q),
        mixable=torch.from_numpy(same_obs[idx // 2] & (q > 0)).to(device),
    )


@torch.no_grad()
def mixture_target(x0, valid, other: OtherOutcome, x_t, alpha, sigma, known=None, known_sd: float = 0.05):
    """E[x0 | x_t, obs] when the observation's future is one of two outcomes: the drawn x0 (B, A, T, D) with
    log-probability log_p, or other.target with log_q (both deterministic given the outcome).

    x_t (B, A, T, D) = alpha x0 + sigma eps on the unknown frames (alpha, sigma (B,)); known (B, T) bool marks
    frames the model sees clean (G_full's condition channel): they weigh the outcomes with a Gaussian of
    ``known_sd``. Elements that either outcome leaves invalid do not weigh and keep the drawn x0. Pairs that
    are not ``mixable`` (their observations differ: the outcome is already visible) keep the drawn x0."""
    both = (valid & other.valid).float()[..., None]  # (B, A, T, 1)
    a, s = alpha.view(-1, 1, 1, 1), sigma.view(-1, 1, 1, 1)
    if known is None:
        known = torch.zeros(x0.shape[0], x0.shape[2], dtype=torch.bool, device=x0.device)
    k = known[:, None, :, None].float()  # (B, 1, T, 1)

    def log_lik(mu):  # (B,) log N(obs | mu), up to a constant shared by both outcomes
        noisy = (x_t - a * mu).square() / (2.0 * s.square())  # (B, A, T, D)
        clean = (x0 - mu).square() / (2.0 * known_sd**2)  # the drawn known frames, seen clean
        return -((noisy * (1.0 - k) + clean * k) * both).sum((1, 2, 3))

    logit = other.log_q + log_lik(other.target) - other.log_p - log_lik(x0)  # (B,) log odds other : drawn
    w = torch.sigmoid(logit) * other.mixable.float()  # (B,) posterior weight of the other outcome
    return x0 + w.view(-1, 1, 1, 1) * both * (other.target - x0)  # (B, A, T, D)


def decision_weights(weight, x0, valid, other: OtherOutcome | None, cfg: TrainConfig | None):
    """The x0 loss weights (B, A, T), times 1 + cfg.decision_weight where the pair's two outcomes differ:
    both valid, rms over the coordinates above cfg.decision_threshold, and the pair shares its observation
    (``other.mixable``). Unchanged without ``other`` or with decision_weight 0."""
    if other is None or cfg is None or cfg.decision_weight <= 0:
        return weight
    diff = (other.target - x0).square().mean(-1)  # (B, A, T)
    differs = (diff > cfg.decision_threshold**2) & valid & other.valid & other.mixable[:, None, None]
    return weight * (1.0 + cfg.decision_weight * differs.float())


# ----------------------------------------------------------------------------- losses


def _with_penalties(loss, x0_hat, x0, feats, valid, schedule: VPSchedule, h, cfg: TrainConfig):
    """x0 loss + collision_weight * the overlap penalty + offroad_weight * the off-road penalty, both
    weighted by alpha(h)^collision_alpha_power (the signal share keeps them off the blurred high-noise
    estimates, whose mean over modes may overlap an agent or cut a corner)."""
    if cfg.collision_weight <= 0 and cfg.offroad_weight <= 0:
        return loss
    pen = 0.0
    if cfg.collision_weight > 0:
        move = cfg.collision_moves == "both"
        pen = pen + cfg.collision_weight * collision_penalty(x0_hat, feats, valid, move_agents=move)  # (B,)
    if cfg.offroad_weight > 0:
        pen = pen + cfg.offroad_weight * offroad_penalty(x0_hat, x0, feats, valid)  # (B,)
    return loss + (schedule.alpha(h) ** cfg.collision_alpha_power * pen).mean()


def shared_loss(model: TrajectoryDiT, schedule: VPSchedule, feats, target, valid, gen: torch.Generator,
                cfg: TrainConfig | None = None, other: OtherOutcome | None = None):  # fmt: skip
    """G_shared: x0 loss on the first ``horizon`` frames (6 s); with ``other``, against ``mixture_target``."""
    T = model.cfg.horizon
    x0, w = target[:, :, :T], valid[:, :, :T].float()  # (B, A, T, D), (B, A, T)
    h = sample_times(schedule, x0.shape[0], gen).to(x0)  # (B,)
    noise = torch.randn(x0.shape, generator=gen).to(x0)
    x_t = add_noise(schedule, x0, h, noise)  # (B, A, T, D)
    goal = x0
    if other is not None:
        other = other.cut(T)
        goal = mixture_target(x0, valid[:, :, :T], other, x_t, schedule.alpha(h), schedule.sigma(h))
        w = decision_weights(w, x0, valid[:, :, :T], other, cfg)
    ctx = model.encode(feats)
    x0_hat = model.denoise(x_t, h, ctx, feats.gen_mask, schedule)  # (B, A, T, D)
    loss = x0_loss(x0_hat, goal, w)
    return loss if cfg is None else _with_penalties(loss, x0_hat, x0, feats, valid[:, :, :T], schedule, h, cfg)


def full_loss(model: TrajectoryDiT, schedule: VPSchedule, feats, target, valid, gen: torch.Generator, cfg: TrainConfig,
              other: OtherOutcome | None = None):  # fmt: skip
    """G_full: random pivot mask (or dropped), noise after t_b only when conditioned, x0 loss on [0, T];
    with ``other``, against ``mixture_target`` (the known frames are seen clean in the condition channel)."""
    x0, w = target, valid.float()  # (B, A, T, D), (B, A, T)
    B, A, T, D = x0.shape
    tb = torch.randint(cfg.tb_min, cfg.tb_max + 1, (B,), generator=gen)  # (B,)
    keep = torch.rand(B, generator=gen) >= cfg.p_drop_cond  # (B,)
    known = (torch.arange(T)[None] < tb[:, None]) & keep[:, None]  # (B, T)
    known = known.to(x0.device)
    h = sample_times(schedule, B, gen).to(x0)  # (B,)
    noise = torch.randn(x0.shape, generator=gen).to(x0)
    x_t = add_noise(schedule, x0, h, noise)  # (B, A, T, D)
    clean = (torch.rand(B, generator=gen) >= cfg.p_noisy_known).to(x0.device)  # (B,)
    x_t = torch.where((known & clean[:, None])[:, None, :, None], x0, x_t)  # (B, A, T, D)
    goal = x0
    if other is not None:
        goal = mixture_target(x0, valid, other, x_t, schedule.alpha(h), schedule.sigma(h), known, cfg.known_sd)
        w = decision_weights(w, x0, valid, other, cfg)
    ctx = model.encode(feats)
    x0_hat = model.denoise(x_t, h, ctx, feats.gen_mask, schedule, known.float(), x0)  # (B, A, T, D)
    return _with_penalties(x0_loss(x0_hat, goal, w), x0_hat, x0, feats, valid, schedule, h, cfg)


class Objective(torch.nn.Module):
    """The training loss of one model as a module (so DDP can wrap it)."""

    def __init__(self, model: TrajectoryDiT, name: str, schedule: VPSchedule, cfg: TrainConfig):
        super().__init__()
        self.model, self.name, self.schedule, self.cfg = model, name, schedule, cfg

    def forward(self, feats, target, valid, gen, other=None):
        if self.name == "G_shared":
            return shared_loss(self.model, self.schedule, feats, target, valid, gen, self.cfg, other)
        return full_loss(self.model, self.schedule, feats, target, valid, gen, self.cfg, other)


# ----------------------------------------------------------------------------- checkpoints


def _git_commit() -> str:
    """HEAD, with "+dirty" when tracked files differ from it (the run's code is then not exactly HEAD's)."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, timeout=5)
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=5,
        )
    except Exception:  # noqa: BLE001
        return "unknown"
    commit = head.stdout.strip() or "unknown"
    return commit + ("+dirty" if status.stdout.strip() else "")


def save_train_state(path: Path, models, emas, opts, step: int, elapsed: float, meta: dict):
    from safetensors.torch import save_file

    tensors = {}
    for name in models:
        for k, v in models[name].state_dict().items():
            tensors[f"{name}.model.{k}"] = v.detach().cpu().contiguous()
        for k, v in emas[name].state_dict().items():
            tensors[f"{name}.ema.{k}"] = v.detach().cpu().contiguous()
        st = opts[name].state_dict()
        for pid, s in st["state"].items():
            for k, v in s.items():
                tensors[f"{name}.opt.{pid}.{k}"] = (
                    torch.as_tensor(v).detach().cpu().contiguous().reshape(-1)
                    if k == "step"
                    else v.detach().cpu().contiguous()
                )
    info = dict(meta, step=step, elapsed_s=elapsed)
    from .atomic import atomic_path

    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata={"info": json.dumps(info)})


def load_train_state(path: Path, models, emas, opts) -> tuple[int, float]:
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        info = json.loads(f.metadata()["info"])
        keys = set(f.keys())
        for name in models:
            for which, mod in (("model", models[name]), ("ema", emas[name])):
                sd = {k: f.get_tensor(f"{name}.{which}.{k}") for k in mod.state_dict()}
                mod.load_state_dict(sd)
            st = opts[name].state_dict()
            for pid in range(len(st["param_groups"][0]["params"])):
                prefix = f"{name}.opt.{pid}."
                sub = {k[len(prefix) :]: f.get_tensor(k) for k in keys if k.startswith(prefix)}
                if sub:
                    sub["step"] = sub["step"].reshape(())
                    st["state"][pid] = sub
            opts[name].load_state_dict(st)
    return int(info["step"]), float(info["elapsed_s"])


def export_checkpoint(out_dir: Path, emas: dict, meta: dict):
    """Shipped files: <name>.safetensors (EMA weights) per model + config.json."""
    from safetensors.torch import save_file

    from .atomic import atomic_path, atomic_write
    from .checkpoint_integrity import add_digests

    for name, ema in emas.items():
        sd = {k: v.detach().cpu().contiguous() for k, v in ema.state_dict().items()}
        with atomic_path(out_dir / f"{name}.safetensors") as tmp:
            save_file(sd, str(tmp), metadata={"model": name, "config": json.dumps(asdict(ema.cfg))})
    cfg = dict(meta, models={n: asdict(e.cfg) for n, e in emas.items()}, schedule=asdict(VPSchedule()))
    cfg = add_digests(cfg, out_dir, emas)  # sha256 per tensor file, checked by Generator.load
    atomic_write(out_dir / "config.json", json.dumps(cfg, indent=2))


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


def training_device() -> torch.device:
    """The device ``train`` runs on: this rank's CUDA GPU (``LOCAL_RANK`` under torchrun), else the CPU."""
    return torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}" if torch.cuda.is_available() else "cpu")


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
) -> dict:
    """Train the models on clip arrays; returns a summary dict. Checkpoints land in run_dir.

    ``init``: an exported checkpoint folder whose weights start both the models and their EMA (a
    fine-tune; ignored when resuming from run_dir's train state). ``model_configs``: per model name, an
    architecture other than ``MODEL_CONFIGS``' (the exported files record the one trained). ``clip_weights``:
    per stored clip, its sampling weight (``draw_clips``; None = uniform)."""
    import copy

    from tqdm import tqdm

    ddp = int(os.environ.get("WORLD_SIZE", "1")) > 1
    rank = int(os.environ.get("RANK", "0"))
    if ddp:
        import torch.distributed as dist

        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    device = training_device()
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
    from safetensors import SafetensorError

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
        from .generator import load_model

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
        from torch.nn.parallel import DistributedDataParallel as DDP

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
        import torch.distributed as dist

        dist.destroy_process_group()
    return summary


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
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch default)")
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
    check_precision(args.precision, training_device())  # before the data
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
        from .families import FAMILIES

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
        "git_commit": _git_commit(),
        "generator_version": GENERATOR_VERSION,  # the procedural families that made the clips
        "torch": torch.__version__,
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
        resume=not args.no_resume, init=args.init, model_configs=archs, clip_weights=clip_weights,
    )  # fmt: skip
    print(json.dumps(summary, indent=2), flush=True)
    return summary


def main(argv: list[str] | None = None) -> dict:
    return run_train(add_train_args(argparse.ArgumentParser(description="train G_shared and G_full")).parse_args(argv))


if __name__ == "__main__":
    main()
