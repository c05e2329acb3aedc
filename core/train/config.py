"""What a training run is made of: the data spec (DataSpec) and the recipe (TrainConfig)."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

from ..families import FAMILIES, split_items
from ..families.common import GENERATOR_VERSION
from ..families.splits import SEED_BASE
from ..features import FeatureConfig

REPO = Path(__file__).resolve().parents[2]
CACHE_DIR = REPO / "data_cache"
RUNS_DIR = REPO / "runs"
FEATURE_KEYS = (
    "agents", "agents_attr", "agents_mask", "lanes", "lanes_attr", "lanes_mask", "route", "route_mask",
    "gen_current", "gen_mask", "gen_sizes", "gen_types",
)  # fmt: skip
HALF_KEYS = ("agents", "lanes", "route")  # stored as float16 (context only; targets stay float32)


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
