"""Camera conventions of the teacher, stated once.

- Depth is z-depth: the distance along the camera's optical axis, not along the ray.
- Intrinsics ``K`` are 3x3 in pixels. Pixel ``(row, col)`` covers the square
  ``[col, col+1) x [row, row+1)``; its centre is ``(col + 0.5, row + 0.5)``.
  With this convention resizing an image by ``(sx, sy)`` maps ``K`` to
  ``diag(sx, sy, 1) @ K`` exactly.
- Extrinsics ``E`` are OpenCV camera-from-world ``[R | t]`` (3x4): a world point
  ``x`` is at ``R @ x + t`` in the camera frame, whose x axis points right, y
  down and z forward (what VGGT outputs).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from .config import GeometryMaskConfig


class TeacherInputError(ValueError):
    """Teacher inputs that no Gaussian field can be fitted to; ``where`` is the index of the
    first bad one over the leading dimensions (for a batch: (sample, view))."""

    def __init__(self, message: str, where: tuple[int, ...]) -> None:
        super().__init__(message)
        self.where = where


def first_failing(ok: Tensor) -> tuple[int, ...] | None:
    """The index of the first False of the bool tensor ``ok``, None when all hold."""
    bad = (~ok).nonzero()
    return tuple(int(i) for i in bad[0]) if len(bad) else None


def refuse_unless(ok: Tensor, message: str) -> None:
    """Raise ``TeacherInputError(message)`` at the first False of ``ok``."""
    where = first_failing(ok)
    if where is not None:
        raise TeacherInputError(message, where)


def check_cameras(intrinsics: Tensor, extrinsics: Tensor) -> None:
    """Raise one clear error when camera matrices have the wrong shape, are not finite, or
    have focal lengths that are not positive (a ``TeacherInputError`` saying which camera)."""
    if intrinsics.shape[-2:] != (3, 3):
        raise ValueError(f"intrinsics must be [..., 3, 3], got {tuple(intrinsics.shape)}")
    if extrinsics.shape[-2:] not in ((3, 4), (4, 4)):
        raise ValueError(f"extrinsics must be [..., 3, 4] or [..., 4, 4], got {tuple(extrinsics.shape)}")
    if intrinsics.shape[:-2] != extrinsics.shape[:-2]:
        raise ValueError(
            f"intrinsics {tuple(intrinsics.shape)} and extrinsics {tuple(extrinsics.shape)} "
            "must have the same leading (batch, view) dimensions"
        )
    refuse_unless(torch.isfinite(intrinsics).flatten(-2).all(-1), "intrinsics contain NaN or inf")
    refuse_unless(torch.isfinite(extrinsics).flatten(-2).all(-1), "extrinsics contain NaN or inf")
    focal = intrinsics.diagonal(dim1=-2, dim2=-1)[..., :2]
    refuse_unless((focal > 0).all(-1), "intrinsics have focal lengths that are not positive (fx, fy must be > 0)")


def scale_intrinsics(
    intrinsics: Tensor,  # [..., 3, 3]
    scale_x: float,
    scale_y: float,
) -> Tensor:  # [..., 3, 3]
    """Intrinsics of the same camera after resizing its image by (scale_x, scale_y)."""
    scale = intrinsics.new_tensor([scale_x, scale_y, 1.0])
    return intrinsics * scale[:, None]


def pixel_centers(height: int, width: int, device=None, dtype=torch.float32) -> Tensor:  # [H, W, 2]
    """(u, v) = (col + 0.5, row + 0.5) of every pixel."""
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype) + 0.5,
        torch.arange(width, device=device, dtype=dtype) + 0.5,
        indexing="ij",
    )
    return torch.stack([u, v], dim=-1)


def camera_to_world_rotation(extrinsics: Tensor) -> Tensor:  # [..., 3, 3]
    return extrinsics[..., :3, :3].transpose(-1, -2)


def camera_centers(extrinsics: Tensor) -> Tensor:  # [..., 3]
    """World position of each camera: -R^T t."""
    rotation, translation = extrinsics[..., :3, :3], extrinsics[..., :3, 3]
    return -(rotation.transpose(-1, -2) @ translation[..., None])[..., 0]


def world_to_camera(
    points: Tensor,  # [..., N, 3]
    extrinsics: Tensor,  # [..., 3, 4]
) -> Tensor:  # [..., N, 3]
    rotation, translation = extrinsics[..., :3, :3], extrinsics[..., :3, 3]
    return points @ rotation.transpose(-1, -2) + translation[..., None, :]


def project(
    points_camera: Tensor,  # [..., N, 3]
    intrinsics: Tensor,  # [..., 3, 3]
    min_depth: float = 1e-6,
) -> Tensor:  # [..., N, 2] pixel coordinates (u, v)
    z = points_camera[..., 2:3].clamp(min=min_depth)
    xy = points_camera[..., :2] / z
    fx_fy = torch.stack([intrinsics[..., 0, 0], intrinsics[..., 1, 1]], dim=-1)[..., None, :]
    cx_cy = torch.stack([intrinsics[..., 0, 2], intrinsics[..., 1, 2]], dim=-1)[..., None, :]
    return xy * fx_fy + cx_cy


def backproject_depth(
    depth: Tensor,  # [..., H, W] z-depth
    intrinsics: Tensor,  # [..., 3, 3]
    extrinsics: Tensor,  # [..., 3, 4] camera-from-world
) -> Tensor:  # [..., H*W, 3] world points of the pixel centres, row-major
    height, width = depth.shape[-2:]
    uv = pixel_centers(height, width, device=depth.device, dtype=depth.dtype).reshape(-1, 2)
    fx, fy = intrinsics[..., 0, 0, None], intrinsics[..., 1, 1, None]
    cx, cy = intrinsics[..., 0, 2, None], intrinsics[..., 1, 2, None]
    z = depth.flatten(-2)
    x = (uv[:, 0] - cx) / fx * z
    y = (uv[:, 1] - cy) / fy * z
    points_camera = torch.stack([x, y, z], dim=-1)
    rotation, translation = extrinsics[..., :3, :3], extrinsics[..., :3, 3]
    # x_world = R^T (x_cam - t)
    return (points_camera - translation[..., None, :]) @ rotation


def resize_to_grid(
    depth: Tensor,  # [B, V, H, W]
    confidence: Tensor,  # [B, V, H, W]
    intrinsics: Tensor,  # [B, V, 3, 3]
    grid_size: int,
) -> tuple[Tensor, Tensor, Tensor]:  # depth, confidence [B, V, G, G]; intrinsics [B, V, 3, 3]
    """Resample depth and confidence onto the G x G teacher grid and scale K to match.

    Each cell takes the depth of the pixel under its centre ("nearest-exact"):
    averaging across an occlusion edge would invent depths on neither surface.
    """
    if depth.ndim != 4:
        raise ValueError(f"depth must be [B, V, H, W], got {tuple(depth.shape)}")
    if confidence.shape != depth.shape:
        raise ValueError(f"confidence {tuple(confidence.shape)} must match depth {tuple(depth.shape)}")
    height, width = depth.shape[-2:]
    size = (grid_size, grid_size)
    depth_grid = F.interpolate(depth.flatten(0, 1)[:, None], size=size, mode="nearest-exact")
    conf_grid = F.interpolate(confidence.flatten(0, 1)[:, None], size=size, mode="nearest-exact")
    intrinsics_grid = scale_intrinsics(intrinsics, grid_size / width, grid_size / height)
    return (
        depth_grid[:, 0].unflatten(0, depth.shape[:2]),
        conf_grid[:, 0].unflatten(0, depth.shape[:2]),
        intrinsics_grid,
    )


def resize_features_to_grid(
    features: Tensor,  # [B, V, C, Hf, Wf]
    grid_size: int,
) -> Tensor:  # [B, V, G, G, C]
    """Area-average a dense feature map onto the teacher grid (identity at 14x14)."""
    if features.ndim != 5:
        raise ValueError(f"features must be [B, V, C, H, W], got {tuple(features.shape)}")
    pooled = F.adaptive_avg_pool2d(features.flatten(0, 1), (grid_size, grid_size))
    return pooled.unflatten(0, features.shape[:2]).permute(0, 1, 3, 4, 2)


def geometry_valid_mask(
    depth: Tensor,  # [B, V, G, G]
    confidence: Tensor,  # [B, V, G, G]
    config: GeometryMaskConfig,
) -> Tensor:  # [B, V, G, G] bool
    """M_geo: finite depth above ``min_depth`` whose confidence passes the threshold.

    NaN, inf, zero and negative depths are invalid cells, never errors: teachers
    produce them for sky, far planes and failures.
    """
    finite = torch.isfinite(depth) & torch.isfinite(confidence)
    valid = finite & (depth > config.min_depth)
    if config.mode == "absolute":
        return valid & (confidence >= config.threshold)
    if config.mode == "quantile":
        conf = torch.where(finite, confidence, torch.nan).flatten(-2)
        threshold = torch.nanquantile(conf, config.quantile, dim=-1, keepdim=True)
        # A view whose confidences are all NaN has a NaN threshold: nothing passes.
        return valid & (confidence >= threshold.unsqueeze(-1))
    raise ValueError(f"unknown geometry mask mode {config.mode!r}; expected 'absolute' or 'quantile'")
