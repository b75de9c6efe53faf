"""Cosmos Policy's image handling: mirror, JPEG, resize, and the augmentation it trains
with (one random crop, rotation and colour jitter per sample, shared by all its
images, whose geometry is also a warp the distillation targets follow) or the centre
crop it evaluates with. torchvision does the pixel work."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor
from torchvision.transforms.v2 import functional as TF

from ...distillation.image_warp import crop_warp, rotation_warp


AUGMENTATION_DRAWS = "cosmos_augmentation_draws"  # the batch key of a training batch's AugmentationDraws


@dataclass(frozen=True)
class ImageAugmentation:
    """The original's LIBERO training augmentation (``apply_image_aug(stronger=True)``):
    a square crop of ``crop_area`` of the image at a random place, resized back; a
    rotation of up to ``rotation_degrees`` (nearest neighbour, black corners); then
    brightness, contrast, saturation and hue, in that order, each by a factor
    1 +- its amount (hue: a shift of +- ``hue``)."""

    crop_area: float = 0.9
    rotation_degrees: float = 5.0
    brightness: float = 0.3
    contrast: float = 0.4
    saturation: float = 0.5
    hue: float = 0.05

    def crop_side(self, size: int) -> int:
        """213 of 224 at 90%: the side torchvision's RandomResizedCrop gives (rounded)."""
        return int(round(math.sqrt(size * size * self.crop_area)))


@dataclass(frozen=True)
class AugmentationDraws:
    """One sample's random draws per row; every image of the sample (its views, now and in
    the future) gets the same."""

    top: Tensor  # [B] first row of the crop, pixels
    left: Tensor  # [B] first column of the crop
    degrees: Tensor  # [B] counter-clockwise
    brightness: Tensor  # [B] factors
    contrast: Tensor  # [B]
    saturation: Tensor  # [B]
    hue: Tensor  # [B] shift

    def __len__(self) -> int:
        return len(self.top)

    def warp_stages(self, augmentation: ImageAugmentation, size: int) -> list[Tensor]:  # each [B, 2, 3]
        """The geometry of the augmentation of ``size`` x ``size`` images as the stages of
        ``distillation.image_warp``: the crop, then the rotation."""
        side = augmentation.crop_side(size)
        return [crop_warp(self.top, self.left, side, side, (size, size)), rotation_warp(self.degrees, (size, size))]


def draw_augmentation(
    batch: int, size: int, augmentation: ImageAugmentation, generator: torch.Generator | None = None
) -> AugmentationDraws:
    """The random draws of ``batch`` samples of ``size`` x ``size`` images."""
    uniform = torch.rand(batch, 5, generator=generator, dtype=torch.float64)
    places = size - augmentation.crop_side(size) + 1
    top, left = torch.randint(0, places, (batch, 2), generator=generator).unbind(1)  # every draw is batch-first

    def between(column: int, amount: float) -> Tensor:  # uniform in [-amount, amount]
        return ((2 * uniform[:, column] - 1) * amount).float()

    return AugmentationDraws(
        top=top,
        left=left,
        degrees=between(0, augmentation.rotation_degrees),
        brightness=1 + between(1, augmentation.brightness),
        contrast=1 + between(2, augmentation.contrast),
        saturation=1 + between(3, augmentation.saturation),
        hue=between(4, augmentation.hue),
    )


def to_uint8(images: Tensor) -> Tensor:  # [..., 3, H, W] in [0, 1] -> uint8
    return (images.clamp(0, 1) * 255).round().to(torch.uint8)


def jpeg_roundtrip(images: Tensor, quality: int) -> Tensor:  # [N, 3, H, W] in [0, 1]
    """Each image JPEG-encoded at ``quality`` and decoded (on the CPU, where torchvision's codec runs)."""
    from torchvision.io import decode_jpeg, encode_jpeg

    encoded = encode_jpeg(list(to_uint8(images).cpu()), quality=quality)
    return torch.stack(decode_jpeg(encoded)).to(images.device, images.dtype) / 255.0


def resize_square(images: Tensor, size: int) -> Tensor:  # [N, 3, H, W] in [0, 1] -> [N, 3, size, size]
    """Bicubic, as the original's PIL resize (its stored 256-px images to 224, in training and evaluation)."""
    if images.shape[-2:] == (size, size):
        return images
    return TF.resize(images, [size, size], interpolation=TF.InterpolationMode.BICUBIC, antialias=True).clamp(0, 1)


def centre_crop(images: Tensor, crop_area: float) -> Tensor:  # [N, 3, S, S]: the centre crop_area, resized back
    if crop_area >= 1.0:
        return images
    size = images.shape[-1]
    side = int(size * math.sqrt(crop_area))  # 212 of 224, as the original
    return TF.resize(TF.center_crop(images, [side, side]), [size, size], antialias=True)


def augment(
    images: Tensor,  # [B, K, 3, S, S] in [0, 1]: the K images of each sample
    draws: AugmentationDraws,  # B samples
    augmentation: ImageAugmentation,
) -> Tensor:  # [B, K, 3, S, S] in [0, 1]
    """Each sample's K images cropped, rotated and colour-jittered by its draws."""
    size = images.shape[-1]
    side = augmentation.crop_side(size)
    out = []
    for b in range(len(draws)):
        sample = TF.resized_crop(
            images[b], int(draws.top[b]), int(draws.left[b]), side, side, [size, size], antialias=True
        )
        sample = TF.rotate(sample, float(draws.degrees[b]), interpolation=TF.InterpolationMode.NEAREST)
        sample = TF.adjust_brightness(sample, float(draws.brightness[b]))
        sample = TF.adjust_contrast(sample, float(draws.contrast[b]))
        sample = TF.adjust_saturation(sample, float(draws.saturation[b]))
        sample = TF.adjust_hue(sample, float(draws.hue[b]))
        out.append(sample.clamp(0, 1))
    return torch.stack(out)
