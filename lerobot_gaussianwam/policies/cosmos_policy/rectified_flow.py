"""Cosmos Policy's diffusion: rectified-flow preconditioning of an x0 denoiser, the
training noise levels and loss weight, and the 5-evaluation sampler.

Noise levels are EDM sigmas (x_sigma = x0 + sigma * noise, sigma_data = 1). The
network sees t = sigma / (1 + sigma): input (1 - t) x_sigma, output mixed as
x0_hat = (1 - t) x_sigma - t * F(...), the rectified-flow parametrisation that
Cosmos-Predict2 trains (t = 0 on clean conditioning frames gives x0_hat = x_sigma).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

Denoiser = Callable[[Tensor, Tensor], Tensor]  # (x_sigma [B, C, T, H, W], sigma [B, T]) -> x0_hat


@dataclass(frozen=True)
class Preconditioning:
    """Per-frame coefficients of the rectified-flow parametrisation."""

    c_in: Tensor  # [B, T]: scales the network input
    c_skip: Tensor  # [B, T]
    c_out: Tensor  # [B, T]
    c_noise: Tensor  # [B, T]: the timestep the network is given


def preconditioning(sigma: Tensor) -> Preconditioning:  # sigma: [B, T], >= 0
    t = sigma / (1.0 + sigma)
    return Preconditioning(c_in=1.0 - t, c_skip=1.0 - t, c_out=-t, c_noise=t)


@dataclass(frozen=True)
class SigmaDistribution:
    """Training noise levels: with probability ``lognormal_probability`` exp(N(mean, std)),
    else uniform in [uniform_low, uniform_high]; then times ``scale`` (Cosmos Policy:
    ln 4 / 1.2, 70 %, uniform 1..85, times sqrt(9 latent frames) = 3)."""

    lognormal_mean: float = math.log(4.0)
    lognormal_std: float = 1.2
    lognormal_probability: float = 0.7
    uniform_low: float = 1.0
    uniform_high: float = 85.0
    scale: float = 3.0

    def sample(self, batch_size: int, generator: torch.Generator | None = None, device=None) -> Tensor:  # [B]
        normal = torch.randn(batch_size, generator=generator, device=device)
        uniform = torch.rand(batch_size, generator=generator, device=device)
        choose = torch.rand(batch_size, generator=generator, device=device)
        lognormal = torch.exp(self.lognormal_mean + self.lognormal_std * normal)
        flat = self.uniform_low + (self.uniform_high - self.uniform_low) * uniform
        return torch.where(choose < self.lognormal_probability, lognormal, flat) * self.scale


def loss_weight(sigma: Tensor) -> Tensor:
    """The rectified-flow weight (1 + sigma)^2 / sigma^2 of the x0 error."""
    return (1.0 + sigma) ** 2 / sigma**2


def karras_sigmas(sigma_max: float, sigma_min: float, num: int, rho: float = 7.0) -> Tensor:  # [num], descending
    ramp = torch.linspace(0.0, 1.0, num, dtype=torch.float64)
    inv_max, inv_min = sigma_max ** (1.0 / rho), sigma_min ** (1.0 / rho)
    return ((inv_max + ramp * (inv_min - inv_max)) ** rho).float()


def multistep_sample(
    denoise: Denoiser,
    noise: Tensor,  # [B, C, T, H, W], N(0, 1); its dtype is the solver's (the original's float64)
    sigmas: Tensor,  # [S], descending, the last one is where the clean denoise is taken
) -> Tensor:
    """x0 after ``len(sigmas)`` network evaluations: second-order multistep steps
    (Adams-Bashforth on the x0 predictions, exponential-integrator form) from
    sigmas[0] down to sigmas[-1], then one clean denoise at sigmas[-1].

    The update from sigma_i to sigma_j with h = ln(sigma_i / sigma_j) integrates
    dx/dlambda = x0_hat - x exactly for an x0_hat linear in lambda:
    x_j = e^-h x_i + h phi1(h) D_i + h^2 phi2(h) (D_i - D_prev) / h_prev,
    phi1(h) = (1 - e^-h) / h, phi2(h) = (1 - phi1(h)) / h (the first step is first order).
    """
    if sigmas.ndim != 1 or len(sigmas) < 1:
        raise ValueError(f"sigmas must be a non-empty 1-D tensor, got shape {list(sigmas.shape)}")
    batch, frames = noise.shape[0], noise.shape[2]

    def at(sigma: Tensor) -> Tensor:  # [B, T]
        return sigma.to(noise).expand(batch, frames)

    x = noise * float(sigmas[0])
    previous: tuple[Tensor, float] | None = None  # (x0_hat, h) of the last step
    for i in range(len(sigmas) - 1):
        sigma_i, sigma_j = float(sigmas[i]), float(sigmas[i + 1])
        x0 = denoise(x, at(sigmas[i]))
        h = math.log(sigma_i / sigma_j)
        phi1 = -math.expm1(-h) / h
        x = math.exp(-h) * x + h * phi1 * x0
        if previous is not None:
            phi2 = (1.0 - phi1) / h
            x = x + h * h * phi2 * (x0 - previous[0]) / previous[1]
        previous = (x0, h)
    return denoise(x, at(sigmas[-1]))
