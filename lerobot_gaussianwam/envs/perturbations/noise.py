"""noise: motion blur, gaussian noise, zoom, fog or glass blur on the agentview image."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from torchvision.transforms.v2 import functional as TF

from .protocol import AGENTVIEW_KEY, NOISE_KINDS, LiberoPerturbation


def motion_blur(image: torch.Tensor, length: int, angle: float) -> torch.Tensor:  # [3, H, W] in [0, 1]
    size = 2 * length + 1
    kernel = torch.zeros(size, size)
    for t in torch.linspace(-length, length, 4 * size):
        x = int(round(length + float(t) * math.cos(angle)))
        y = int(round(length + float(t) * math.sin(angle)))
        kernel[y, x] = 1.0
    kernel = (kernel / kernel.sum()).expand(3, 1, size, size)
    return F.conv2d(F.pad(image[None], [length] * 4, mode="replicate"), kernel, groups=3)[0]


def glass_blur(image: torch.Tensor, sigma: float, radius: int, generator: torch.Generator) -> torch.Tensor:
    """Frosted glass: blur, then move every pixel by a random offset of up to radius pixels."""
    blurred = TF.gaussian_blur(image, kernel_size=2 * math.ceil(3 * sigma) + 1, sigma=sigma)
    height, width = image.shape[1:]
    offsets = torch.randint(-radius, radius + 1, (2, height, width), generator=generator)
    rows = (torch.arange(height)[:, None] + offsets[0]).clamp(0, height - 1)
    cols = (torch.arange(width)[None, :] + offsets[1]).clamp(0, width - 1)
    return blurred[:, rows, cols]


def fog(image: torch.Tensor, density: float, generator: torch.Generator) -> torch.Tensor:
    """Blend towards a light grey haze whose thickness varies smoothly over the image."""
    height, width = image.shape[1:]
    coarse = torch.rand(1, 1, 4, 4, generator=generator)
    haze = F.interpolate(coarse, size=(height, width), mode="bicubic", align_corners=False)[0].clamp(0, 1)
    alpha = density * (0.6 + 0.4 * haze)
    return image * (1 - alpha) + alpha * 0.85


def zoom(image: torch.Tensor, factor: float) -> torch.Tensor:
    """Centre crop of 1 / factor of the image, resized back (a digital zoom)."""
    height, width = image.shape[1:]
    crop_h, crop_w = round(height / factor), round(width / factor)
    return TF.resized_crop(
        image, (height - crop_h) // 2, (width - crop_w) // 2, crop_h, crop_w, [height, width], antialias=True
    )


class SensorNoisePerturbation(LiberoPerturbation):
    """Corrupts the agentview image (the wrist camera stays clean, as in LIBERO-Plus) with
    one corruption per episode, drawn from the seed unless ``kind`` fixes it."""

    name = "noise"

    def __init__(self, env: gym.Env, level: int = 0, seed: int = 0, kind: str | None = None) -> None:
        super().__init__(env, level, seed)
        if kind is not None and kind not in NOISE_KINDS:
            raise ValueError(f"noise kind must be one of {list(NOISE_KINDS)}, got {kind!r}")
        self.kind = kind
        self.episode_kind = kind or NOISE_KINDS[0]

    def reset(self, *, seed=None, options=None):
        self.episode_kind = self.kind or str(np.random.default_rng([self.seed, self.episode, 3]).choice(NOISE_KINDS))
        return super().reset(seed=seed, options=options)

    def observation(self, obs: dict) -> dict:
        if self.level == 0:
            return obs
        pixels = dict(obs["pixels"])
        pixels[AGENTVIEW_KEY] = self.corrupt(pixels[AGENTVIEW_KEY])
        return {**obs, "pixels": pixels}

    def corrupt(self, image: np.ndarray) -> np.ndarray:  # [H, W, 3] uint8
        s = self.level
        generator = torch.Generator().manual_seed(int(self.rng.integers(2**31)))
        x = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float() / 255.0
        if self.episode_kind == "gaussian":
            x = x + 0.03 * s * torch.randn(x.shape, generator=generator)
        elif self.episode_kind == "motion_blur":
            x = motion_blur(x, length=s, angle=float(torch.rand(1, generator=generator)) * math.pi)
        elif self.episode_kind == "zoom":
            x = zoom(x, 1.0 + 0.08 * s)
        elif self.episode_kind == "fog":
            x = fog(x, 0.12 * s, generator)
        elif self.episode_kind == "glass_blur":
            x = glass_blur(x, sigma=0.3 + 0.15 * s, radius=max(1, s // 2), generator=generator)
        return (x.clamp(0, 1) * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()
