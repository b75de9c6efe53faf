"""Simulator teacher: exact depth and cameras, semantic features from segmentation.

Each segmentation id gets a fixed unit 64-D code, drawn from a generator
seeded by (seed, id), so the code of an object never depends on which other
objects are in the frame. Pixels with no geometry get confidence 0. The
channels it reads are a recorded dataset's side store (``sim_channels.py``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from ..image_frame import CAMERA
from .interface import TeacherBatch, TeacherDefaults

if TYPE_CHECKING:
    from ..sim.camera_views import CameraViews
    from ..gaussian_field.config import FitConfig
    from .choice import TeacherArgs

# Its maps are the simulator's physical cameras' views, which a dataset's stored images may
# mirror (the channels' ``image_flip``: LIBERO's policy images are the cameras' mirror).
MAP_FRAME = CAMERA


def camera_name(camera_key: str) -> str:
    """`observation.images.front` -> `front`."""
    return camera_key.removeprefix("observation.images.")


def _code_table(ids: Tensor, dim: int, seed: int) -> tuple[Tensor, Tensor]:  # unique ids [U], codes [U, dim]
    unique = torch.unique(ids)
    table = torch.zeros(len(unique), dim)
    for row, value in enumerate(unique.tolist()):
        if value >= 0:
            generator = torch.Generator().manual_seed(seed * 1_000_003 + value)
            table[row] = torch.nn.functional.normalize(torch.randn(dim, generator=generator), dim=0)
    return unique, table


def segmentation_codes(ids: Tensor, dim: int = 64, seed: int = 0) -> Tensor:  # [...] int -> [..., dim]
    """Unit codes for segmentation ids; negative ids (no geometry) map to 0."""
    unique, table = _code_table(ids, dim, seed)
    return table[torch.searchsorted(unique, ids)]


def pooled_segmentation_codes(
    ids: Tensor,  # [B, V, H, W] int
    grid_size: int,
    dim: int = 64,
    seed: int = 0,
) -> Tensor:  # [B, V, dim, G, G]
    """The codes area-averaged onto the G x G grid, computed from each cell's id
    histogram (the same as pooling the full-resolution code map, without building it)."""
    unique, table = _code_table(ids, dim, seed)
    one_hot = (ids[..., None] == unique).float().flatten(0, 1).permute(0, 3, 1, 2)  # [BV, U, H, W]
    histogram = torch.nn.functional.adaptive_avg_pool2d(one_hot, (grid_size, grid_size))
    return torch.einsum("nuij,uc->ncij", histogram, table).unflatten(0, ids.shape[:2])


def sim_geometry(channels: dict[str, Tensor]) -> dict[str, Tensor]:
    """Depth, confidence (1 on geometry, 0 elsewhere) [B, V, H, W] and the cameras of a
    batch of simulator channels."""
    depth = channels["depth"].float()
    return {
        "depth": depth,
        "confidence": (torch.isfinite(depth) & (channels["segmentation"] >= 0)).float(),
        "intrinsics": channels["intrinsics"].float(),
        "extrinsics": channels["extrinsics"].float(),
    }


def sim_teacher_batch(
    channels: dict[str, Tensor], feature_dim: int = 64, seed: int = 0, grid_size: int | None = None
) -> dict[str, Tensor]:
    """``GaussianTeacher`` inputs from a batch of simulator channels: depth,
    segmentation [B, V, H, W], intrinsics [B, V, 3, 3], extrinsics [B, V, 3, 4].
    With ``grid_size`` the semantic features come already pooled onto the teacher grid."""
    segmentation = channels["segmentation"].long()
    if grid_size is None:
        features = segmentation_codes(segmentation, feature_dim, seed).permute(0, 1, 4, 2, 3)
    else:
        features = pooled_segmentation_codes(segmentation, grid_size, feature_dim, seed)
    return sim_geometry(channels) | {"features": features}


def sim_teacher_inputs(views: CameraViews, feature_dim: int = 64, seed: int = 0) -> dict[str, Tensor]:
    """The teacher inputs of one rendered instant, batch dimension first."""
    channels = {
        "depth": torch.from_numpy(np.ascontiguousarray(views.depth)),
        "segmentation": torch.from_numpy(np.ascontiguousarray(views.segmentation)),
        "intrinsics": torch.from_numpy(views.intrinsics),
        "extrinsics": torch.from_numpy(views.extrinsics),
    }
    return sim_teacher_batch({k: v[None] for k, v in channels.items()}, feature_dim, seed)


class SimGeometryTeacher(TeacherDefaults):
    """The simulator's exact depth and cameras (``interface.Teacher``)."""

    name = "sim"
    map_frame = MAP_FRAME
    reads = "sim_channels"

    @classmethod
    def from_choice(cls, choice: TeacherArgs, fit: FitConfig, device: str) -> SimGeometryTeacher:
        return cls()

    def __call__(self, batch: TeacherBatch) -> dict[str, Tensor]:
        return sim_geometry(batch.channels)


class SimSemanticTeacher(TeacherDefaults):
    """A unit code per segmentation id, area-averaged onto the teacher grid (``interface.Teacher``)."""

    name = "sim"
    map_frame = MAP_FRAME
    reads = "sim_channels"

    def __init__(self, feature_dim: int = 64, grid_size: int = 14, seed: int = 0) -> None:
        self.feature_dim, self.grid_size, self.seed = feature_dim, grid_size, seed

    @classmethod
    def from_choice(cls, choice: TeacherArgs, fit: FitConfig, device: str) -> SimSemanticTeacher:
        return cls(fit.feature_dim, fit.grid_size)

    def __call__(self, batch: TeacherBatch) -> dict[str, Tensor]:
        segmentation = batch.channels["segmentation"].long()
        return {"features": pooled_segmentation_codes(segmentation, self.grid_size, self.feature_dim, self.seed)}
