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

# Simulator channels stored in a dataset for camera `observation.images.{camera}`: z-depth
# (NaN where no geometry), geom segmentation (-1 there), OpenCV intrinsics and
# camera-from-world extrinsics. Outside `observation.` so that training neither loads
# them at every observation step nor passes them to the policy.
SIM_KEYS = {
    "depth": "sim.{camera}.depth",
    "segmentation": "sim.{camera}.segmentation",
    "intrinsics": "sim.{camera}.intrinsics",
    "extrinsics": "sim.{camera}.extrinsics",
}


def camera_name(camera_key: str) -> str:
    """`observation.images.front` -> `front`."""
    return camera_key.removeprefix("observation.images.")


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


def sim_teacher_batch(frames: list[dict], cameras: list[str], feature_dim: int = 64, seed: int = 0) -> dict[str, Tensor]:
    """The same inputs, for a batch of dataset frames that carry the simulator channels
    (``SIM_KEYS``) of ``cameras`` (``observation.images.*`` keys, in the policy's order)."""
    names = [camera_name(c) for c in cameras]

    def stack(kind: str) -> Tensor:
        return torch.stack([torch.stack([torch.as_tensor(f[SIM_KEYS[kind].format(camera=n)]) for n in names]) for f in frames])

    depth = stack("depth").float()
    segmentation = stack("segmentation").long()
    return {
        "depth": depth,
        "confidence": (torch.isfinite(depth) & (segmentation >= 0)).float(),
        "intrinsics": stack("intrinsics").float(),
        "extrinsics": stack("extrinsics").float(),
        "features": segmentation_codes(segmentation, feature_dim, seed).permute(0, 1, 4, 2, 3),
    }
