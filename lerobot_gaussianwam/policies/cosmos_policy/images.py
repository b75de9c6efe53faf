"""Cosmos Policy's image handling: mirror, JPEG, resize, and the augmentation it trains
with (one random crop, rotation and colour jitter per sample, shared by all its
images) or the centre crop it evaluates with. torchvision does the pixel work."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor
from torchvision.transforms.v2 import functional as TF


@dataclass(frozen=True)
class ImageAugmentation:
    crop_area: float = 0.9
    rotation_degrees: float = 5.0
    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.05


def to_uint8(images: Tensor) -> Tensor:  # [..., 3, H, W] in [0, 1] -> uint8
    return (images.clamp(0, 1) * 255).round().to(torch.uint8)


def jpeg_roundtrip(images: Tensor, quality: int) -> Tensor:  # [N, 3, H, W] in [0, 1]
    """Each image JPEG-encoded at ``quality`` and decoded (on the CPU, where torchvision's codec runs)."""
    from torchvision.io import decode_jpeg, encode_jpeg

    encoded = encode_jpeg(list(to_uint8(images).cpu()), quality=quality)
    return torch.stack(decode_jpeg(encoded)).to(images.device, images.dtype) / 255.0


def resize_square(images: Tensor, size: int) -> Tensor:  # [N, 3, H, W] -> [N, 3, size, size]
    if images.shape[-2:] == (size, size):
        return images
    return TF.resize(images, [size, size], antialias=True)


def centre_crop(images: Tensor, crop_area: float) -> Tensor:  # [N, 3, S, S]: the centre crop_area, resized back
    if crop_area >= 1.0:
        return images
    size = images.shape[-1]
    side = int(size * math.sqrt(crop_area))  # 212 of 224, as the original
    return TF.resize(TF.center_crop(images, [side, side]), [size, size], antialias=True)


def augment(
    images: Tensor,  # [B, K, 3, S, S] in [0, 1]: the K images of each sample
    augmentation: ImageAugmentation,
    generator: torch.Generator | None = None,
) -> Tensor:
    """The same random crop (``crop_area`` of the image at a random place, resized back),
    rotation and colour jitter for the K images of a sample, drawn per sample."""
    batch, _, _, _, size = images.shape
    side = int(size * math.sqrt(augmentation.crop_area))
    out = []
    for b in range(batch):
        draws = torch.rand(7, generator=generator).tolist()
        top, left = int(draws[0] * (size - side + 1)), int(draws[1] * (size - side + 1))
        sample = TF.resized_crop(images[b], top, left, side, side, [size, size], antialias=True)
        sample = TF.rotate(sample, (2 * draws[2] - 1) * augmentation.rotation_degrees, interpolation=TF.InterpolationMode.BILINEAR)
        sample = TF.adjust_brightness(sample, 1 + (2 * draws[3] - 1) * augmentation.brightness)
        sample = TF.adjust_contrast(sample, 1 + (2 * draws[4] - 1) * augmentation.contrast)
        sample = TF.adjust_saturation(sample, 1 + (2 * draws[5] - 1) * augmentation.saturation)
        sample = TF.adjust_hue(sample, (2 * draws[6] - 1) * augmentation.hue)
        out.append(sample.clamp(0, 1))
    return torch.stack(out)
