"""The per-sample 3D Gaussian field and its dense initialisation from the teacher grid.

Quaternions are (w, x, y, z), as in gsplat, and need not be normalised when
passed to the renderer.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch
from torch import Tensor

from .cameras import backproject_depth, camera_to_world_rotation
from .config import FitConfig


@dataclass
class GaussianField:
    """A batch of Gaussian fields, one per sample, padded to the same count N.

    ``mask`` marks the real Gaussians; padded entries hold finite dummies and are
    never rendered. Every geometry-valid teacher cell owns one slot, so
    N = V * G * G and the slot of view v, cell (i, j) is ``(v * G + i) * G + j``.
    """

    means: Tensor  # [B, N, 3] world
    quats: Tensor  # [B, N, 4] (w, x, y, z)
    scales: Tensor  # [B, N, 3] standard deviations along the rotated axes
    opacities: Tensor  # [B, N] in (0, 1)
    features: Tensor  # [B, N, C]
    mask: Tensor  # [B, N] bool

    def detach(self) -> "GaussianField":
        return replace(self, **{f.name: getattr(self, f.name).detach() for f in fields(self)})

    @property
    def num_valid(self) -> Tensor:  # [B]
        return self.mask.sum(-1)


def quat_to_rotmat(quats: Tensor) -> Tensor:  # [..., 4] (w, x, y, z) -> [..., 3, 3]
    w, x, y, z = torch.nn.functional.normalize(quats, dim=-1).unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).unflatten(-1, (3, 3))


def rotmat_to_quat(rotmats: Tensor) -> Tensor:  # [..., 3, 3] -> [..., 4] (w, x, y, z), w >= 0
    """Shepperd's method: take the largest of the four squared components for stability."""
    m = rotmats
    trace = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    squared = torch.stack(
        [1 + trace, 1 + 2 * m[..., 0, 0] - trace, 1 + 2 * m[..., 1, 1] - trace, 1 + 2 * m[..., 2, 2] - trace],
        dim=-1,
    )
    # Each row: the quaternion computed from one choice of largest component, times 4 * that component.
    candidates = torch.stack(
        [
            torch.stack(
                [
                    squared[..., 0],
                    m[..., 2, 1] - m[..., 1, 2],
                    m[..., 0, 2] - m[..., 2, 0],
                    m[..., 1, 0] - m[..., 0, 1],
                ],
                -1,
            ),
            torch.stack(
                [
                    m[..., 2, 1] - m[..., 1, 2],
                    squared[..., 1],
                    m[..., 1, 0] + m[..., 0, 1],
                    m[..., 0, 2] + m[..., 2, 0],
                ],
                -1,
            ),
            torch.stack(
                [
                    m[..., 0, 2] - m[..., 2, 0],
                    m[..., 1, 0] + m[..., 0, 1],
                    squared[..., 2],
                    m[..., 2, 1] + m[..., 1, 2],
                ],
                -1,
            ),
            torch.stack(
                [
                    m[..., 1, 0] - m[..., 0, 1],
                    m[..., 0, 2] + m[..., 2, 0],
                    m[..., 2, 1] + m[..., 1, 2],
                    squared[..., 3],
                ],
                -1,
            ),
        ],
        dim=-2,
    )
    best = squared.argmax(-1)
    quat = torch.gather(candidates, -2, best[..., None, None].expand(*best.shape, 1, 4))[..., 0, :]
    quat = torch.nn.functional.normalize(quat, dim=-1)
    return torch.where(quat[..., :1] < 0, -quat, quat)


def cell_footprints(
    depth: Tensor,  # [B, V, G, G]
    intrinsics: Tensor,  # [B, V, 3, 3] of the grid
) -> Tensor:  # [B, V, G, G] world size of one cell at its depth
    focal = 0.5 * (intrinsics[..., 0, 0] + intrinsics[..., 1, 1])
    return depth / focal[..., None, None]


def init_gaussian_field(
    depth: Tensor,  # [B, V, G, G] z-depth on the teacher grid
    geo_valid: Tensor,  # [B, V, G, G] bool, M_geo
    intrinsics: Tensor,  # [B, V, 3, 3] of the grid
    extrinsics: Tensor,  # [B, V, 3, 4] camera-from-world
    features: Tensor,  # [B, V, G, G, C]
    config: FitConfig,
) -> tuple[GaussianField, Tensor]:  # the field, and the footprint of each Gaussian [B, N]
    """Dense initialisation with stride 1: one Gaussian per geometry-valid cell.

    Each Gaussian sits at its cell centre's back-projection, is a disc facing
    its camera (sigma = init_scale * footprint in-plane, times init_thickness
    along the optical axis), and carries that cell's semantic feature.
    """
    batch, views, height, width = depth.shape
    # Invalid cells get a finite stand-in depth so nothing downstream sees NaN.
    safe_depth = torch.where(geo_valid, depth, torch.ones_like(depth))
    means = backproject_depth(safe_depth, intrinsics, extrinsics).flatten(1, 2)  # [B, V*G*G, 3]
    footprint = cell_footprints(safe_depth, intrinsics).flatten(1)  # [B, N]
    sigma = config.init_scale * footprint
    scales = torch.stack([sigma, sigma, sigma * config.init_thickness], dim=-1)
    view_quats = rotmat_to_quat(camera_to_world_rotation(extrinsics))  # [B, V, 4]
    quats = view_quats[:, :, None, :].expand(batch, views, height * width, 4).flatten(1, 2)
    opacities = torch.full_like(footprint, config.init_opacity)
    field = GaussianField(
        means=means,
        quats=quats.contiguous(),
        scales=scales,
        opacities=opacities,
        features=features.flatten(1, 3),
        mask=geo_valid.flatten(1),
    )
    return field, footprint
