"""Simulator teacher: exact depth and cameras, semantic features from segmentation.

Each segmentation id gets a fixed unit 64-D code, drawn from a generator
seeded by (seed, id), so the code of an object never depends on which other
objects are in the frame. Pixels with no geometry get confidence 0.

The simulator channels of a recorded dataset live beside it, one file per
episode: ``<dataset root>/sim_channels/episode_000000.safetensors``. They are
kept out of the dataset's own table because LeRobot decodes whole rows for
every observation step it loads, so wide columns slow training down.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save
from torch import Tensor

from ..sim.mujoco_cameras import CameraViews

SIM_CHANNELS_DIR = "sim_channels"
IMAGE_FLIPS = ("none", "horizontal")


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


def sim_teacher_batch(
    channels: dict[str, Tensor], feature_dim: int = 64, seed: int = 0, grid_size: int | None = None
) -> dict[str, Tensor]:
    """``GaussianTeacher`` inputs from a batch of simulator channels: depth,
    segmentation [B, V, H, W], intrinsics [B, V, 3, 3], extrinsics [B, V, 3, 4].
    With ``grid_size`` the semantic features come already pooled onto the teacher grid."""
    depth = channels["depth"].float()
    segmentation = channels["segmentation"].long()
    if grid_size is None:
        features = segmentation_codes(segmentation, feature_dim, seed).permute(0, 1, 4, 2, 3)
    else:
        features = pooled_segmentation_codes(segmentation, grid_size, feature_dim, seed)
    return {
        "depth": depth,
        "confidence": (torch.isfinite(depth) & (segmentation >= 0)).float(),
        "intrinsics": channels["intrinsics"].float(),
        "extrinsics": channels["extrinsics"].float(),
        "features": features,
    }


def sim_teacher_inputs(views: CameraViews, feature_dim: int = 64, seed: int = 0) -> dict[str, Tensor]:
    """The teacher inputs of one rendered instant, batch dimension first."""
    channels = {
        "depth": torch.from_numpy(np.ascontiguousarray(views.depth)),
        "segmentation": torch.from_numpy(np.ascontiguousarray(views.segmentation)),
        "intrinsics": torch.from_numpy(views.intrinsics),
        "extrinsics": torch.from_numpy(views.extrinsics),
    }
    return sim_teacher_batch({k: v[None] for k, v in channels.items()}, feature_dim, seed)


def write_sim_episode(
    dataset_root: str | Path,
    episode_index: int,
    first_index: int,
    views: list[CameraViews],
    camera_keys: list[str],
    image_flip: str = "none",
    geom_bodies: list[str] | None = None,
) -> Path:
    """Store an episode's per-frame depth [T, V, H, W] (NaN where no geometry), geom
    segmentation (-1 there), intrinsics [T, V, 3, 3] and OpenCV camera-from-world
    extrinsics [T, V, 3, 4], for frames ``first_index ..`` (global indices).
    ``image_flip="horizontal"`` records that the dataset's images are the left-right
    mirror of these cameras' views (LIBERO's policy images are). ``geom_bodies`` names
    the body of each geom id (what the segmentation holds), stored in the metadata."""
    from ..files import atomic_write_bytes

    tensors = {
        "index": torch.arange(first_index, first_index + len(views), dtype=torch.int64),
        "depth": torch.from_numpy(np.stack([v.depth for v in views])),
        "segmentation": torch.from_numpy(np.stack([v.segmentation for v in views]).astype(np.int32)),
        "intrinsics": torch.from_numpy(np.stack([v.intrinsics for v in views])),
        "extrinsics": torch.from_numpy(np.stack([v.extrinsics for v in views])),
    }
    tensors = {k: v.contiguous() for k, v in tensors.items()}
    path = Path(dataset_root) / SIM_CHANNELS_DIR / f"episode_{episode_index:06d}.safetensors"
    if image_flip not in IMAGE_FLIPS:
        raise ValueError(f"image_flip must be one of {IMAGE_FLIPS}, got {image_flip!r}")
    # One metadata entry: safetensors writes a metadata map in per-process hash order.
    info = {"cameras": list(camera_keys), "image_flip": image_flip}
    if geom_bodies is not None:
        info["geom_bodies"] = list(geom_bodies)
    metadata = {"channels": json.dumps(info)}
    atomic_write_bytes(path, save(tensors, metadata=metadata))
    return path


def episode_geom_bodies(dataset_root: str | Path, episode_index: int) -> list[str]:
    """The body name of each geom id of one recorded episode's segmentation."""
    path = Path(dataset_root) / SIM_CHANNELS_DIR / f"episode_{episode_index:06d}.safetensors"
    with safe_open(path, "pt") as f:
        info = json.loads(f.metadata()["channels"])
    if "geom_bodies" not in info:
        raise ValueError(f"{path} names no geom bodies (recorded before they were stored)")
    return info["geom_bodies"]


class SimChannels:
    """Reads the simulator channels of any frames of a recorded dataset."""

    def __init__(self, dataset_root: str | Path) -> None:
        self.root = Path(dataset_root) / SIM_CHANNELS_DIR
        files = sorted(self.root.glob("episode_*.safetensors"))
        if not files:
            raise ValueError(f"{Path(dataset_root)} has no simulator channels ({SIM_CHANNELS_DIR}/): the sim teacher needs them")
        self._episodes = [load_file(f) for f in files]
        with safe_open(files[0], "pt") as f:
            metadata = f.metadata()
        info = json.loads(metadata["channels"]) if "channels" in metadata else {"cameras": json.loads(metadata["cameras"])}
        self.cameras, self.image_flip = info["cameras"], info.get("image_flip", "none")
        self._starts = torch.tensor([int(e["index"][0]) for e in self._episodes])

    def batch(self, indices: list[int], cameras: list[str]) -> dict[str, Tensor]:  # each [B, V, ...]
        missing = [c for c in cameras if c not in self.cameras]
        if missing:
            raise ValueError(f"the simulator channels have cameras {self.cameras}, not {missing}")
        views = [self.cameras.index(c) for c in cameras]
        rows = []
        for index in indices:
            episode = self._episodes[int(torch.searchsorted(self._starts, index, right=True)) - 1]
            offset = index - int(episode["index"][0])
            if not 0 <= offset < len(episode["index"]):
                raise ValueError(f"frame {index} has no simulator channels")
            rows.append({k: v[offset] for k, v in episode.items() if k != "index"})
        return {k: torch.stack([r[k][views] for r in rows]) for k in ("depth", "segmentation", "intrinsics", "extrinsics")}
