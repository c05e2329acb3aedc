"""Samplers with a known-frames hook: DPM-Solver++(2M) and the ancestral sampler of Algorithm 1.

Every sampler has the same signature (k-diffusion style)::

    sampler(denoise, x, times, schedule, correct=None, generator=None, callback=None) -> x0

``denoise(x, h) -> x0_hat`` with x (B, A, T, D) and h (B,); ``x`` is the initial state at level
``times[0]``; ``times`` (S,) decreasing evaluation times; the last step goes to the clean level
(sigma = 0), so S model calls give the sample. After every step (and once on the initial state)
``correct(x, alpha, sigma, generator)`` may overwrite frames (dpm-solver's ``correcting_xt_fn``);
``KnownFrames`` implements the three strategies. ``callback(event)`` is called after every step with
``step, num_steps, h, alpha, sigma, x_t, x0`` (the state after the step and its x0 estimate).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import torch

from .diffusion import VPSchedule
from .noise import Noise

STRATEGIES = ("pivot", "direct", "regular")


@dataclass(frozen=True)
class SamplerConfig:
    steps: int = 10  # S model evaluations
    t_max: float = 1.0  # first evaluation time
    t_last: float = 0.02  # last evaluation time (then one step to the clean level)
    skip: str = "logsnr"  # "logsnr" (uniform in lambda) or "time" (uniform in h)


def time_grid(schedule: VPSchedule, steps: int, t_max: float = 1.0, t_last: float = 0.02, skip: str = "logsnr"):
    """(S,) decreasing evaluation times from t_max to t_last."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if steps == 1:
        return torch.tensor([t_max], dtype=torch.float64)
    if skip == "time":
        return torch.linspace(t_max, t_last, steps, dtype=torch.float64)
    if skip == "logsnr":
        lo = schedule.lam(torch.tensor(t_max, dtype=torch.float64))
        hi = schedule.lam(torch.tensor(t_last, dtype=torch.float64))
        return schedule.inverse_lambda(torch.linspace(float(lo), float(hi), steps, dtype=torch.float64))
    raise ValueError(f"unknown skip type {skip!r} (allowed: logsnr, time)")


@dataclass(frozen=True)
class BoundaryShift:
    """Continuity at the branching frame for a known prefix [0, tb).

    A conditioned model's own estimate of the known frames misses the anchor by a little (G_full: ~0.2 m
    at t_b), and its continuation follows its estimate, so overwriting the prefix leaves a step at t_b.
    Given the final x0 (whose prefix is the model's estimate), this moves the continuation by the miss at
    frame tb - 1: in the agent's own frame, positions by the same offset in metres (model units are
    metres / ``scale[t]``), headings by the same angle (channels k (cos - 1), k sin, k = heading_scale).
    """

    scale: torch.Tensor  # (T,) s(tau) of the position channels [m per model unit]
    heading_scale: float = 1.0

    def __call__(self, x: torch.Tensor, anchor: torch.Tensor, tb: int) -> torch.Tensor:
        """x, anchor (B, A, T, D); returns x with frames [tb, T) moved (the prefix is left as it is)."""
        if tb >= x.shape[2]:
            return x
        out = x.clone()
        s = self.scale.to(x.dtype)
        miss = (anchor[:, :, tb - 1, 0:2] - x[:, :, tb - 1, 0:2]) * s[tb - 1]  # (B, A, 2) metres
        out[:, :, tb:, 0:2] += miss[:, :, None, :] / s[tb:, None]  # (B, A, T - tb, 2)
        k = self.heading_scale
        turn = self._heading(anchor[:, :, tb - 1]) - self._heading(x[:, :, tb - 1])  # (B, A) rad
        dpsi = self._heading(out[:, :, tb:]) + turn[:, :, None]  # (B, A, T - tb)
        out[:, :, tb:, 2], out[:, :, tb:, 3] = k * (torch.cos(dpsi) - 1.0), k * torch.sin(dpsi)
        return out

    def _heading(self, v: torch.Tensor) -> torch.Tensor:
        """Heading change [rad] from the channels k (cos - 1), k sin."""
        k = self.heading_scale
        return torch.atan2(v[..., 3] / k, v[..., 2] / k + 1.0)


@dataclass(frozen=True)
class KnownFrames:
    """Known-frames condition. mask (T,) or (B, T) bool; anchor (B, A, T, D) clean values there.

    pivot: re-noise the anchor to the state's level, alpha * anchor + sigma * eps, and overwrite
    (Algorithm 1, lines 5 and 7); direct: overwrite with the clean anchor; regular: no-op.
    At sigma = 0 both give the clean anchor exactly; with ``shift`` (a prefix mask only), the frames after
    the prefix are first moved to continue from the anchor (``BoundaryShift``).
    """

    mask: torch.Tensor
    anchor: torch.Tensor
    strategy: str = "pivot"
    shift: BoundaryShift | None = None

    def __post_init__(self):
        if self.strategy not in STRATEGIES:
            raise ValueError(f"unknown strategy {self.strategy!r} (allowed: {', '.join(STRATEGIES)})")

    def __call__(self, x: torch.Tensor, alpha: float, sigma: float, generator: torch.Generator | None = None):
        if self.strategy == "regular":
            return x
        if sigma == 0.0 and self.shift is not None:  # x is the final x0: its prefix is the model's estimate
            tb = self._prefix
            if tb is None:
                raise ValueError("a boundary shift needs a known prefix [0, tb) as mask")
            x = self.shift(x, self.anchor, tb)
        m = self.mask.view(1, 1, -1, 1) if self.mask.dim() == 1 else self.mask[:, None, :, None]  # (B|1, 1, T, 1)
        if self.strategy == "direct" or sigma == 0.0:
            return torch.where(m, self.anchor, x)
        tb = self._prefix
        if tb is not None:  # known frames [0, tb) (the pivot): noise is drawn for those frames only
            out = x.clone()
            eps = _randn((*x.shape[:2], tb, x.shape[3]), generator, x)
            out[:, :, :tb] = alpha * self.anchor[:, :, :tb] + sigma * eps  # (B, A, tb, D)
            return out
        eps = _randn(x.shape, generator, x)
        return torch.where(m, alpha * self.anchor + sigma * eps, x)

    @cached_property
    def _prefix(self) -> int | None:
        """tb when the mask is one (T,) prefix [0, tb), else None."""
        if self.mask.dim() != 1:
            return None
        tb = int(self.mask.sum())
        return tb if bool(self.mask[:tb].all()) else None


def _randn(shape, generator: torch.Generator | None, like: torch.Tensor) -> torch.Tensor:
    """Noise drawn from ``generator``'s stream on its own device (the CPU's for a CPU generator driving a GPU
    sampler: the same numbers either way), returned on ``like``'s device and dtype. A ``core.noise.Noise`` is that
    CPU stream drawn without torch (the CoPlanner's)."""
    if isinstance(generator, Noise):
        return torch.from_numpy(generator.randn(shape)).to(like.device, like.dtype)
    device = like.device if generator is None else generator.device
    return torch.randn(shape, generator=generator, dtype=like.dtype, device=device).to(like.device)


Denoise = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
Correct = Callable[[torch.Tensor, float, float, "torch.Generator | None"], torch.Tensor]


def _levels(schedule: VPSchedule, times: torch.Tensor):
    """Per grid point (S + 1, the last is clean): alpha, sigma, lambda as python floats (new lists on every
    call), computed once per (schedule, grid): a tick's stages use the same grid (~0.1 ms a stage)."""
    key = (schedule, tuple(times.tolist()), times.dtype)
    hit = _levels_memo.get(key)
    if hit is None:
        t = times.to(torch.float64)
        hit = (schedule.alpha(t).tolist() + [1.0], schedule.sigma(t).tolist() + [0.0])
        hit += (schedule.lam(t).tolist() + [float("inf")],)
        if len(_levels_memo) >= 64:
            _levels_memo.clear()
        _levels_memo[key] = hit
    return tuple(list(v) for v in hit)


_levels_memo: dict[tuple, tuple] = {}  # (schedule, grid times, dtype) -> (alphas, sigmas, lams)


def _start(x, times, schedule, correct, generator):
    alphas, sigmas, lams = _levels(schedule, times)
    if correct is not None:
        x = correct(x, alphas[0], sigmas[0], generator)
    return x, alphas, sigmas, lams


def _emit(callback, i, S, times, alpha, sigma, x, x0):
    if callback is not None:
        h = float(times[i + 1]) if i + 1 < S else 0.0
        callback({"step": i, "num_steps": S, "h": h, "alpha": alpha, "sigma": sigma, "x_t": x, "x0": x0})


def sample_dpmpp_2m(
    denoise: Denoise,
    x: torch.Tensor,
    times: torch.Tensor,
    schedule: VPSchedule,
    correct: Correct | None = None,
    generator: torch.Generator | None = None,
    callback: Callable[[dict], None] | None = None,
) -> torch.Tensor:
    """DPM-Solver++(2M), data prediction, midpoint form; first order on the first and last step
    (as diffusers' ``lower_order_final``), the last step lands on x0 (sigma = 0)."""
    S = len(times)
    x, alphas, sigmas, lams = _start(x, times, schedule, correct, generator)
    x0_prev, h_prev = None, None
    for i in range(S):
        hb = torch.full((x.shape[0],), float(times[i]), dtype=x.dtype, device=x.device)
        x0 = denoise(x, hb)  # (B, A, T, D)
        if i == S - 1:
            x_new = x0
        else:
            h = lams[i + 1] - lams[i]
            if x0_prev is None:
                d = x0
            else:
                r = h_prev / h
                d = (1.0 + 0.5 / r) * x0 - (0.5 / r) * x0_prev
            phi = torch.expm1(torch.tensor(-h, dtype=torch.float64)).item()
            x_new = (sigmas[i + 1] / sigmas[i]) * x - alphas[i + 1] * phi * d
            h_prev = h
        if correct is not None:
            x_new = correct(x_new, alphas[i + 1], sigmas[i + 1], generator)
        x, x0_prev = x_new, x0
        _emit(callback, i, S, times, alphas[i + 1], sigmas[i + 1], x, x0)
    return x


def sample_ancestral(
    denoise: Denoise,
    x: torch.Tensor,
    times: torch.Tensor,
    schedule: VPSchedule,
    correct: Correct | None = None,
    generator: torch.Generator | None = None,
    callback: Callable[[dict], None] | None = None,
) -> torch.Tensor:
    """Ancestral (DDPM posterior) sampling, Algorithm 1: x_{t} ~ q(x_t | x_s, x0_hat) between grid points."""
    S = len(times)
    x, alphas, sigmas, _ = _start(x, times, schedule, correct, generator)
    for i in range(S):
        hb = torch.full((x.shape[0],), float(times[i]), dtype=x.dtype, device=x.device)
        x0 = denoise(x, hb)  # (B, A, T, D)
        if i == S - 1:
            x_new = x0
        else:
            # from level s = i (noisier) to t = i + 1: x_s = a_st x_t + noise of variance var_st, so
            # q(x_t | x_s, x0) has mean (a_st s_t^2 x_s + a_t var_st x0) / s_s^2, variance var_st s_t^2 / s_s^2
            a_s, s_s, a_t, s_t = alphas[i], sigmas[i], alphas[i + 1], sigmas[i + 1]
            a_st = a_s / a_t
            var_st = s_s**2 - a_st**2 * s_t**2
            mean = (a_st * s_t**2 / s_s**2) * x + (a_t * var_st / s_s**2) * x0
            std = (max(var_st, 0.0) ** 0.5) * s_t / s_s
            z = _randn(x.shape, generator, x)
            x_new = mean + std * z
        if correct is not None:
            x_new = correct(x_new, alphas[i + 1], sigmas[i + 1], generator)
        x = x_new
        _emit(callback, i, S, times, alphas[i + 1], sigmas[i + 1], x, x0)
    return x


SAMPLERS = {"dpmpp_2m": sample_dpmpp_2m, "ancestral": sample_ancestral}
