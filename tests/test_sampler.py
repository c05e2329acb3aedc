"""Samplers: DPM-Solver++ against diffusers, the pivot condition, determinism."""

from __future__ import annotations

import pytest
import torch

from core.diffusion import VPSchedule
from core.sampler import KnownFrames, sample_ancestral, sample_dpmpp_2m, time_grid

SCHEDULE = VPSchedule()


def _toy_denoiser():
    """A fixed smooth nonlinear x0 predictor of (x, h)."""
    g = torch.Generator().manual_seed(0)
    w = torch.randn(4, 4, generator=g, dtype=torch.float64) * 0.3
    target = torch.randn(1, 3, 12, 4, generator=g, dtype=torch.float64)

    def denoise(x, h):
        hh = h.view(-1, 1, 1, 1)
        return torch.tanh(x @ w) * hh + (1 - hh) * target + 0.1 * torch.sin(x)

    return denoise


def test_dpmpp_matches_diffusers():
    diffusers = pytest.importorskip("diffusers")
    n = 1000
    ac = SCHEDULE.discrete_alphas_cumprod(n)
    betas = 1.0 - ac / torch.cat([torch.ones(1, dtype=torch.float64), ac[:-1]])
    sched = diffusers.DPMSolverMultistepScheduler(
        num_train_timesteps=n,
        trained_betas=betas.numpy(),
        algorithm_type="dpmsolver++",
        prediction_type="sample",
        solver_order=2,
    )
    steps = 10
    sched.set_timesteps(steps)
    times = (sched.timesteps.to(torch.float64) + 1.0) / n  # discrete index i <-> h = (i + 1) / n
    denoise = _toy_denoiser()
    x_init = torch.randn(2, 3, 12, 4, generator=torch.Generator().manual_seed(1), dtype=torch.float64)

    ours = sample_dpmpp_2m(denoise, x_init.clone(), times, SCHEDULE)
    x = x_init.clone() * sched.init_noise_sigma
    for t in sched.timesteps:
        h = torch.full((2,), (float(t) + 1.0) / n, dtype=torch.float64)
        x = sched.step(denoise(x, h), t, x).prev_sample
    assert torch.allclose(ours, x.to(torch.float64), atol=1e-4, rtol=1e-4), (ours - x).abs().max()


def _anchor_setup(B=3, T=12):
    g = torch.Generator().manual_seed(5)
    anchor = torch.randn(B, 3, T, 4, generator=g, dtype=torch.float64)
    mask = torch.zeros(T, dtype=torch.bool)
    mask[:5] = True
    return anchor, mask


def test_pivot_hook_renoises_anchor_to_the_level():
    anchor, mask = _anchor_setup()
    hook = KnownFrames(mask, anchor, "pivot")
    x = torch.zeros_like(anchor)
    out = hook(x, 0.6, 0.8, torch.Generator().manual_seed(3))
    # a prefix mask draws noise for the known frames only (B, A, 5, D)
    eps = torch.randn((*x.shape[:2], 5, x.shape[3]), generator=torch.Generator().manual_seed(3), dtype=x.dtype)
    assert torch.equal(out[:, :, :5], 0.6 * anchor[:, :, :5] + 0.8 * eps)
    assert torch.equal(out[:, :, 5:], x[:, :, 5:])
    assert torch.equal(x, torch.zeros_like(anchor))  # the input state is not modified in place
    # any other mask (here frames 2..6 and one per-sample row pattern) takes the general path
    for other in (torch.arange(mask.numel()).ge(2) & torch.arange(mask.numel()).lt(7), mask.expand(len(anchor), -1)):
        out = KnownFrames(other, anchor, "pivot")(x, 0.6, 0.8, torch.Generator().manual_seed(3))
        eps = torch.randn(x.shape, generator=torch.Generator().manual_seed(3), dtype=x.dtype)
        m = other.view(1, 1, -1, 1) if other.dim() == 1 else other[:, None, :, None]
        assert torch.equal(out, torch.where(m, 0.6 * anchor + 0.8 * eps, x))
    assert torch.equal(KnownFrames(mask, anchor, "direct")(x, 0.6, 0.8)[:, :, :5], anchor[:, :, :5])
    assert torch.equal(hook(x, 1.0, 0.0)[:, :, :5], anchor[:, :, :5])


@pytest.mark.parametrize("sampler", [sample_dpmpp_2m, sample_ancestral])
def test_pivot_sampler_state_is_renoised_anchor_and_output_is_exact(sampler):
    anchor, mask = _anchor_setup(B=64)
    denoise = _toy_denoiser()
    events = []
    x = torch.randn(anchor.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    times = time_grid(SCHEDULE, 8)
    out = sampler(
        denoise, x, times, SCHEDULE, KnownFrames(mask, anchor, "pivot"), torch.Generator().manual_seed(2), events.append
    )
    assert [e["step"] for e in events] == list(range(8)) and all(e["num_steps"] == 8 for e in events)
    for e in events[:-1]:
        assert e["sigma"] > 0 and e["x_t"].shape == anchor.shape and e["x0"].shape == anchor.shape
        eps = (e["x_t"][:, :, :5] - e["alpha"] * anchor[:, :, :5]) / e["sigma"]  # must be fresh N(0, 1) noise
        assert abs(eps.mean()) < 0.1 and abs(eps.std() - 1.0) < 0.1
    assert events[-1]["sigma"] == 0.0 and events[-1]["h"] == 0.0
    assert torch.equal(out[:, :, :5], anchor[:, :, :5])
    assert torch.equal(events[-1]["x_t"], out)


@pytest.mark.parametrize("sampler", [sample_dpmpp_2m, sample_ancestral])
def test_sampling_is_deterministic_for_a_fixed_seed(sampler):
    anchor, mask = _anchor_setup()
    denoise = _toy_denoiser()
    times = time_grid(SCHEDULE, 6)

    def run(seed):
        g = torch.Generator().manual_seed(seed)
        x = torch.randn(anchor.shape, generator=g, dtype=torch.float64)
        return sampler(denoise, x, times, SCHEDULE, KnownFrames(mask, anchor, "pivot"), g)

    assert torch.equal(run(7), run(7))
    assert not torch.equal(run(7), run(8))


def test_time_grid_is_decreasing_and_in_range():
    for skip in ("logsnr", "time"):
        t = time_grid(SCHEDULE, 10, skip=skip)
        assert len(t) == 10 and (t[1:] < t[:-1]).all() and abs(float(t[0]) - 1.0) < 1e-6 and float(t[-1]) > 0


@pytest.mark.parametrize("strategy", ["pivot", "direct"])
def test_boundary_shift_moves_the_continuation_by_the_miss_at_tb(strategy):
    """A denoiser that always answers the same x0 c: without the shift the output is the anchor a on
    [0, tb) and c after it; with it, c's positions after tb move by the miss a - c at frame tb - 1 in
    metres (model units times the scale s), and its headings by the heading miss there."""
    from core.sampler import BoundaryShift

    g = torch.Generator().manual_seed(1)
    B, A, T, D, tb, k = 2, 3, 12, 4, 5, 4.0
    c = torch.randn(B, A, T, D, generator=g, dtype=torch.float64) * 0.1
    a = torch.randn(B, A, T, D, generator=g, dtype=torch.float64) * 0.1
    scale = 0.5 + 0.1 * (torch.arange(T, dtype=torch.float64) + 1)
    mask = torch.arange(T) < tb
    times = time_grid(SCHEDULE, 4)
    x = torch.randn(B, A, T, D, generator=g, dtype=torch.float64)

    def run(shift):
        hook = KnownFrames(mask, a, strategy, shift)
        return sample_dpmpp_2m(lambda xt, h: c.clone(), x.clone(), times, SCHEDULE, hook, torch.Generator())

    plain = run(None)
    assert torch.equal(plain[:, :, :tb], a[:, :, :tb]) and torch.equal(plain[:, :, tb:], c[:, :, tb:])
    out = run(BoundaryShift(scale, k))
    assert torch.equal(out[:, :, :tb], a[:, :, :tb])  # the anchor stays exact
    miss_m = (a[:, :, tb - 1, :2] - c[:, :, tb - 1, :2]) * scale[tb - 1]  # (B, A, 2) metres
    assert torch.allclose(
        out[:, :, tb:, :2] * scale[tb:, None], c[:, :, tb:, :2] * scale[tb:, None] + miss_m[:, :, None]
    )

    def heading(v):
        return torch.atan2(v[..., 3] / k, v[..., 2] / k + 1.0)

    turn = heading(a[:, :, tb - 1]) - heading(c[:, :, tb - 1])
    want = heading(c[:, :, tb:]) + turn[:, :, None]
    assert torch.allclose(heading(out[:, :, tb:]), torch.atan2(torch.sin(want), torch.cos(want)))
    # the continuation now starts where the anchor ends: its first step equals c's own first step
    step = (out[:, :, tb, :2] * scale[tb] - out[:, :, tb - 1, :2] * scale[tb - 1]).numpy()
    own = (c[:, :, tb, :2] * scale[tb] - c[:, :, tb - 1, :2] * scale[tb - 1]).numpy()
    assert abs(step - own).max() < 1e-12


def test_ancestral_step_is_the_ddpm_posterior_hand_computed():
    """One step from level s (alpha 0.5) to t (alpha 0.9) with a denoiser that answers c: the DDPM posterior
    q(x_t | x_s, x0 = c) has mean 0.5/0.9 * 0.19/0.75 x_s + 0.9 * v / 0.75 c, v = 0.75 - (0.5/0.9)^2 0.19,
    and standard deviation sqrt(v * 0.19 / 0.75) (here alpha^2 + sigma^2 = 1)."""
    a_s, a_t = 0.5, 0.9
    s_s2, s_t2 = 1 - a_s**2, 1 - a_t**2

    class Fixed(VPSchedule):  # alpha / sigma at the two grid points and a clean last point
        def alpha(self, h):
            return torch.where(h > 0.5, torch.full_like(h, a_s), torch.full_like(h, a_t))

        def sigma(self, h):
            return (1 - self.alpha(h) ** 2).sqrt()

    c = torch.full((1, 1, 1, 1), 0.3, dtype=torch.float64)
    x = torch.full((4000, 1, 1, 1), 2.0, dtype=torch.float64)
    events = []
    sample_ancestral(lambda xt, h: c.expand_as(xt), x, torch.tensor([0.9, 0.1], dtype=torch.float64), Fixed(),
                     generator=torch.Generator().manual_seed(0), callback=events.append)  # fmt: skip
    x_t = events[0]["x_t"].flatten()
    var = s_s2 - (a_s / a_t) ** 2 * s_t2
    mean = (a_s / a_t) * s_t2 / s_s2 * 2.0 + a_t * var / s_s2 * 0.3
    assert float(x_t.mean()) == pytest.approx(mean, abs=0.01)
    assert float(x_t.std()) == pytest.approx((var * s_t2 / s_s2) ** 0.5, rel=0.03)


@pytest.mark.parametrize("sampler,steps", [(sample_dpmpp_2m, 10), (sample_ancestral, 200)])
def test_samplers_reproduce_a_gaussian_with_its_exact_denoiser(sampler, steps):
    """Data x0 ~ N(mu, sd^2) per element has the exact x0 estimate mu + alpha sd^2 / (alpha^2 sd^2 + sigma^2)
    (x - alpha mu): both samplers must return that distribution (the ancestral one once its steps are small;
    until 2026-12-17 its posterior had alpha_s / alpha_t inverted and it returned ~the mean)."""
    mu, sd = 0.7, 0.4

    def denoise(x, h):
        a, s = SCHEDULE.alpha(h).view(-1, 1, 1, 1), SCHEDULE.sigma(h).view(-1, 1, 1, 1)
        return mu + a * sd**2 / (a**2 * sd**2 + s**2) * (x - a * mu)

    g = torch.Generator().manual_seed(0)
    x = torch.randn((4000, 1, 1, 1), generator=g, dtype=torch.float64)
    out = sampler(denoise, x, time_grid(SCHEDULE, steps, t_last=1e-3), SCHEDULE, None, g)
    assert float(out.mean()) == pytest.approx(mu, abs=0.02)
    assert float(out.std()) == pytest.approx(sd, rel=0.05)
