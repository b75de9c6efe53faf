"""The simulator channels of a recorded dataset: a side store beside it, one file an episode.

    <dataset root>/sim_channels/episode_000000.safetensors

Each file holds per frame the depth [T, V, H, W] (NaN where no geometry), the geom
segmentation (-1 there), intrinsics [T, V, 3, 3] and OpenCV camera-from-world
extrinsics [T, V, 3, 4] of V cameras, the frames' global ``index``, and in its
metadata the cameras' dataset keys, whether the dataset's images are the mirror
of these cameras' views (``image_flip``) and the body of every geom id. They are
kept out of the dataset's own table because LeRobot decodes whole rows for every
observation step it loads, so wide columns would slow training down.

Only numpy, torch and safetensors: reading the channels needs no simulator.
"""

from __future__ import annotations

import json
from collections import OrderedDict
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save
from torch import Tensor

from .files import atomic_write_bytes
from .image_frame import ImageFrame, frame_named

if TYPE_CHECKING:
    from .sim.camera_views import CameraViews

SIM_CHANNELS_DIR = "sim_channels"
IMAGE_FLIPS = ("none", "horizontal")
CHANNELS = ("depth", "segmentation", "intrinsics", "extrinsics")


def episode_path(dataset_root: str | Path, episode_index: int) -> Path:
    return Path(dataset_root) / SIM_CHANNELS_DIR / f"episode_{episode_index:06d}.safetensors"


def write_sim_episode(
    dataset_root: str | Path,
    episode_index: int,
    first_index: int,
    views: list[CameraViews],
    camera_keys: list[str],
    image_flip: str = "none",
    geom_bodies: list[str] | None = None,
) -> Path:
    """Store one episode's channels for frames ``first_index ..`` (global indices).
    ``image_flip="horizontal"`` records that the dataset's images are the left-right
    mirror of these cameras' views (LIBERO's policy images are); ``geom_bodies`` names
    the body of each geom id (what the segmentation holds)."""
    if image_flip not in IMAGE_FLIPS:
        raise ValueError(f"image_flip must be one of {IMAGE_FLIPS}, got {image_flip!r}")
    tensors = {
        "index": torch.arange(first_index, first_index + len(views), dtype=torch.int64),
        "depth": torch.from_numpy(np.stack([v.depth for v in views])),
        "segmentation": torch.from_numpy(np.stack([v.segmentation for v in views]).astype(np.int32)),
        "intrinsics": torch.from_numpy(np.stack([v.intrinsics for v in views])),
        "extrinsics": torch.from_numpy(np.stack([v.extrinsics for v in views])),
    }
    info = {"cameras": list(camera_keys), "image_flip": image_flip}
    if geom_bodies is not None:
        info["geom_bodies"] = list(geom_bodies)
    # One metadata entry: safetensors writes a metadata map in per-process hash order.
    metadata = {"channels": json.dumps(info)}
    path = episode_path(dataset_root, episode_index)
    atomic_write_bytes(path, save({k: v.contiguous() for k, v in tensors.items()}, metadata=metadata))
    return path


def _episode_info(path: Path) -> tuple[dict, int, int]:  # (metadata info, first index, frames)
    with safe_open(path, "pt") as f:
        metadata = f.metadata() or {}
        index = f.get_tensor("index")
    info = json.loads(metadata["channels"]) if "channels" in metadata else {"cameras": json.loads(metadata["cameras"])}
    return info, int(index[0]), len(index)


def episode_geom_bodies(dataset_root: str | Path, episode_index: int) -> list[str]:
    """The body name of each geom id of one recorded episode's segmentation."""
    path = episode_path(dataset_root, episode_index)
    info, _, _ = _episode_info(path)
    if "geom_bodies" not in info:
        raise ValueError(f"{path} names no geom bodies (recorded before they were stored)")
    return info["geom_bodies"]


class SimChannels:
    """Reads the simulator channels of any frames of a recorded dataset. Opening reads
    each file's frame indices only; an episode's channels are loaded when a frame of it
    is asked for, and the ``cached_episodes`` most recent stay in memory."""

    def __init__(self, dataset_root: str | Path, cached_episodes: int = 8) -> None:
        self.root = Path(dataset_root) / SIM_CHANNELS_DIR
        self._files = sorted(self.root.glob("episode_*.safetensors"))
        if not self._files:
            raise ValueError(
                f"{Path(dataset_root)} has no simulator channels ({SIM_CHANNELS_DIR}/): the sim teacher needs them"
            )
        infos = [_episode_info(f) for f in self._files]
        order = np.argsort([first for _, first, _ in infos])
        self._files = [self._files[i] for i in order]
        info = infos[order[0]][0]
        self.cameras, self.image_flip = info["cameras"], info.get("image_flip", "none")
        self._starts = torch.tensor([infos[i][1] for i in order])
        self._lengths = [infos[i][2] for i in order]
        self._cache: OrderedDict[int, dict[str, Tensor]] = OrderedDict()
        self._cached_episodes = cached_episodes

    @property
    def image_frame(self) -> ImageFrame:
        """The frame of the dataset's stored images, relative to these channels' cameras."""
        return frame_named(self.image_flip)

    def _episode(self, position: int) -> dict[str, Tensor]:
        if position not in self._cache:
            self._cache[position] = load_file(self._files[position])
            while len(self._cache) > self._cached_episodes:
                self._cache.popitem(last=False)
        self._cache.move_to_end(position)
        return self._cache[position]

    def batch(
        self, indices: list[int], cameras: list[str], channels: tuple[str, ...] = CHANNELS
    ) -> dict[str, Tensor]:  # each [B, V, ...]
        """``channels`` of frames ``indices`` (global) in ``cameras``' order."""
        missing = [c for c in cameras if c not in self.cameras]
        if missing:
            raise ValueError(f"the simulator channels have cameras {self.cameras}, not {missing}")
        views = [self.cameras.index(c) for c in cameras]
        rows = []
        for index in indices:
            position = int(torch.searchsorted(self._starts, index, right=True)) - 1
            offset = index - int(self._starts[max(position, 0)])
            if position < 0 or not 0 <= offset < self._lengths[position]:
                raise ValueError(f"frame {index} has no simulator channels")
            episode = self._episode(position)
            absent = [k for k in channels if k not in episode]
            if absent:
                held = [k for k in CHANNELS if k in episode]
                raise ValueError(f"{self._files[position]} holds no {absent} channels, only {held}")
            rows.append({k: episode[k][offset] for k in channels})
        return {k: torch.stack([r[k][views] for r in rows]) for k in channels}


def keep_sim_channels(dataset_root: str | Path, channels: tuple[str, ...]) -> None:
    """Rewrite every episode file of a dataset's channels with ``channels`` only (and the frame
    indices and metadata): what a machine that reads no other channel needs. Each file is
    replaced whole or not at all."""
    unknown = [c for c in channels if c not in CHANNELS]
    if unknown:
        raise ValueError(f"the simulator channels are {CHANNELS}, not {unknown}")
    for path in sorted((Path(dataset_root) / SIM_CHANNELS_DIR).glob("episode_*.safetensors")):
        with safe_open(path, "pt") as f:
            metadata = f.metadata()
            tensors = {k: f.get_tensor(k) for k in ("index", *channels) if k in f.keys()}
        atomic_write_bytes(path, save(tensors, metadata=metadata))
