"""A teacher's maps and cameras, predicted on its own preprocessed grid, brought back to
each camera's pixel grid (shared by the teachers that resize their inputs)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def to_camera_grid(
    maps: Tensor,  # [B, V, h, w] on the (cropped) preprocessed grid
    resized: tuple[int, int, int],  # the preprocessed height, width, and rows cropped from its top
    image_size: tuple[int, int],  # (H, W) of the camera
    fill: float,  # the value of rows cut by the crop
) -> Tensor:  # [B, V, H, W]
    resized_height, resized_width, crop_top = resized
    full = maps.new_full((*maps.shape[:2], resized_height, resized_width), fill)
    full[:, :, crop_top : crop_top + maps.shape[2]] = maps
    out = F.interpolate(full.flatten(0, 1)[:, None], size=image_size, mode="bilinear", align_corners=False)[:, 0]
    return out.unflatten(0, maps.shape[:2])


def to_camera_intrinsics(
    intrinsics: Tensor,  # [B, V, 3, 3] of the (cropped) preprocessed image
    resized: tuple[int, int, int],  # the preprocessed height, width, and rows cropped from its top
    image_size: tuple[int, int],  # (H, W) of the camera
) -> Tensor:  # [B, V, 3, 3] of the camera image
    """A K predicted with pixel j at coordinate j (VGGT and Depth Anything 3 unproject at
    integer pixel coordinates, with the principal point at W/2) in the project's pixel
    convention, then the crop undone (a shift of the principal point) and the resize (a scale).

    The project's cameras put pixel j's centre at j + 0.5 (``gaussian_field/cameras.py``),
    the convention in which a resize is a plain scale. So the principal point moves by
    half a pixel first, once, here where the teacher's K enters.
    """
    resized_height, resized_width, crop_top = resized
    height, width = image_size
    k = intrinsics.clone()
    k[..., 0, 2] += 0.5
    k[..., 1, 2] += 0.5 + crop_top
    scale = torch.tensor([width / resized_width, height / resized_height, 1.0], dtype=k.dtype)
    return k * scale[:, None]
