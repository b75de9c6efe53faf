"""Simulator teacher: exact depth and cameras, semantic features from segmentation.

Each segmentation id gets a fixed unit 64-D code, drawn from a generator
seeded by (seed, id), so the code of an object never depends on which other
objects are in the frame. Pixels with no geometry get confidence 0.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ..sim.mujoco_cameras import CameraViews


def segmentation_codes(ids: Tensor, dim: int = 64, seed: int = 0) -> Tensor:  # [...] int -> [..., dim]
    """Unit codes for segmentation ids; negative ids (no geometry) map to 0."""
    unique = torch.unique(ids)
    table = torch.zeros(len(unique), dim)
    for row, value in enumerate(unique.tolist()):
        if value >= 0:
            generator = torch.Generator().manual_seed(seed * 1_000_003 + value)
            table[row] = torch.nn.functional.normalize(torch.randn(dim, generator=generator), dim=0)
    return table[torch.searchsorted(unique, ids)]


def sim_teacher_inputs(
    views: CameraViews, feature_dim: int = 64, seed: int = 0
) -> dict[str, Tensor]:  # one sample, batch dimension first
    """depth, confidence [1, V, H, W], intrinsics [1, V, 3, 3], extrinsics [1, V, 3, 4],
    features [1, V, C, H, W] for ``GaussianTeacher``."""
    depth = torch.from_numpy(np.ascontiguousarray(views.depth))
    segmentation = torch.from_numpy(np.ascontiguousarray(views.segmentation)).long()
    confidence = (torch.isfinite(depth) & (segmentation >= 0)).float()
    features = segmentation_codes(segmentation, feature_dim, seed).permute(0, 3, 1, 2)
    return {
        "depth": depth[None],
        "confidence": confidence[None],
        "intrinsics": torch.from_numpy(views.intrinsics)[None],
        "extrinsics": torch.from_numpy(views.extrinsics)[None],
        "features": features[None],
    }
