"""Continuous VP diffusion: schedule, forward noising, x0 parameterisation and training loss.

Schedule (linear beta, as in DDPM / DPM-Solver's ``NoiseScheduleVP('linear')``), h in [0, 1]:

    log alpha(h) = -(beta_1 - beta_0) h^2 / 4 - beta_0 h / 2,   sigma(h) = sqrt(1 - alpha^2),
    lambda(h) = log alpha - log sigma                            (half log-SNR)

Its discretisation into ``num_train_steps`` steps (alpha_bar_i = alpha(h_i)^2 with h_i = (i + 1) / n)
is exactly the discrete schedule a DDPM-style sampler sees (paper Sec. III-B, "train-test
consistency"); ``discrete_alphas_cumprod`` returns it for the diffusers reference check.

Denoiser parameterisation (x0 prediction with a skip, EDM-style for VP):

    x0_hat = c_skip(h) * x_h + c_out(h) * F(c_in(h) * x_h, h, C),   c_in = 1 / sqrt(alpha^2 sd^2 + sigma^2)
    c_skip = alpha sd^2 / (alpha^2 sd^2 + sigma^2),  c_out = sigma sd / sqrt(alpha^2 sd^2 + sigma^2)

so a zero network output F = 0 is the linear MMSE denoiser of N(0, sd^2) data; the loss is the
paper's x0 MSE, masked by future validity.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class VPSchedule:
    beta_0: float = 0.1  # beta at h = 0
    beta_1: float = 20.0  # beta at h = 1
    t_min: float = 1e-3  # smallest training time (sigma ~ 0.01)
    sigma_data: float = 0.5  # assumed data std in model units (preconditioning only)
    skip: bool = False  # x0_hat = c_skip x_h + c_out F (EDM) if True, else x0_hat = F (the paper's x0 head)

    def log_alpha(self, h: torch.Tensor) -> torch.Tensor:
        return -0.25 * h**2 * (self.beta_1 - self.beta_0) - 0.5 * h * self.beta_0

    def alpha(self, h: torch.Tensor) -> torch.Tensor:
        return torch.exp(self.log_alpha(h))

    def sigma(self, h: torch.Tensor) -> torch.Tensor:
        return torch.sqrt(-torch.expm1(2.0 * self.log_alpha(h)))

    def lam(self, h: torch.Tensor) -> torch.Tensor:
        la = self.log_alpha(h)
        return la - 0.5 * torch.log(-torch.expm1(2.0 * la))

    def inverse_lambda(self, lam: torch.Tensor) -> torch.Tensor:
        """h with lambda(h) = lam (closed form, as in DPM-Solver)."""
        tmp = 2.0 * (self.beta_1 - self.beta_0) * torch.logaddexp(-2.0 * lam, torch.zeros_like(lam))
        delta = self.beta_0**2 + tmp
        return tmp / (torch.sqrt(delta) + self.beta_0) / (self.beta_1 - self.beta_0)

    def discrete_alphas_cumprod(self, num_train_steps: int = 1000) -> torch.Tensor:
        """(n,) alpha_bar_i = alpha(h_i)^2 at h_i = (i + 1) / n: the matching discrete schedule."""
        h = torch.arange(1, num_train_steps + 1, dtype=torch.float64) / num_train_steps
        return torch.exp(2.0 * self.log_alpha(h))

    def precondition(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(c_in, c_skip, c_out, c_noise) for diffusion times h (B,).

        c_in scales x_h to unit variance for the network, c_noise is the time fed to the net."""
        a, s, sd = self.alpha(h), self.sigma(h), self.sigma_data
        den = a**2 * sd**2 + s**2
        if not self.skip:
            return 1.0 / torch.sqrt(den), torch.zeros_like(h), torch.ones_like(h), h
        return 1.0 / torch.sqrt(den), a * sd**2 / den, s * sd / torch.sqrt(den), h


def add_noise(schedule: VPSchedule, x0: torch.Tensor, h: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """Forward kernel q(x_h | x0): alpha(h) x0 + sigma(h) eps; x0 (B, ...), h (B,)."""
    shape = (-1,) + (1,) * (x0.dim() - 1)
    return schedule.alpha(h).view(shape) * x0 + schedule.sigma(h).view(shape) * noise


def sample_times(
    schedule: VPSchedule, batch: int, generator: torch.Generator | None = None, device=None
) -> torch.Tensor:
    """(B,) h ~ U(t_min, 1), stratified over the batch for a lower-variance loss."""
    u = (torch.arange(batch, device=device) + torch.rand(batch, generator=generator, device=device)) / batch
    u = u[torch.randperm(batch, generator=generator, device=device)]
    return schedule.t_min + (1.0 - schedule.t_min) * u


def x0_loss(x0_hat: torch.Tensor, x0: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Masked x0 MSE: x0_hat, x0 (B, A, T, D), weight (B, A, T) (0 masks a frame out)."""
    err = ((x0_hat - x0) ** 2).mean(-1)  # (B, A, T)
    return (err * weight).sum() / weight.sum().clamp_min(1.0)


def snr_db(schedule: VPSchedule, h: float) -> float:
    """Signal-to-noise ratio at h in dB (for docs and debugging)."""
    lam = float(schedule.lam(torch.tensor(h, dtype=torch.float64)))
    return 20.0 * lam / math.log(10.0)
