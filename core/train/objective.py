"""The training objective of G_shared and G_full: x0 losses, the plausibility penalties, the Objective module."""

from __future__ import annotations

import torch

from ..diffusion import VPSchedule, add_noise, sample_times, x0_loss
from ..model import TrajectoryDiT
from ..plausibility import collision_penalty, offroad_penalty
from .config import TrainConfig
from .data import OtherOutcome, decision_weights, mixture_target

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
