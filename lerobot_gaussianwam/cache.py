"""The offline teacher cache: distillation targets of every frame of a dataset.

A cache is a directory with ``manifest.json`` (what the targets were made from:
its fingerprint) and safetensors shards ``shard-00000.safetensors``, ... Shard
k holds the global frame indices ``[k * shard_size, (k + 1) * shard_size)``:

    index            [n]                  int64, global frame index
    semantic         [n, F, h, w, C]      float16   T_sem on the token grid
    depth            [n, F, h, w]         float32   T_depth
    alpha            [n, F, h, w]         float16   T_alpha
    valid            [n, F, h, w]         uint8     T_valid

and, only in a cache made with the direct 2D maps (``manifest.direct_2d``):

    direct_semantic  [n, F, h, w, C]      float16   the teachers' own maps (direct 2D baseline)
    direct_depth     [n, F, h, w]         float32
    direct_valid     [n, F, h, w]         uint8     M_geo on the token grid

The token grid is the layout's (``manifest.layout``, camera order included).
Every file is written under a temporary name and renamed, so a shard on disk
is always whole; a rerun recomputes only the shards that are missing, in the
same batches, so an interrupted and resumed pass writes the same bytes as an
uninterrupted one. The reader memory-maps the shards and copies out only the
rows a batch asks for.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save
from torch import Tensor

from .files import atomic_write_bytes
from .teacher.layout import TokenLayout, layout_dict
from .teacher.targets import TargetMaps

MANIFEST = "manifest.json"
# 2: direct 2D maps optional (manifest.direct_2d), the layout records its camera order.
CACHE_VERSION = 2
GAUSSIAN_FIELDS = ("semantic", "depth", "alpha", "valid")
DIRECT_FIELDS = ("semantic", "depth", "valid")


class CacheError(ValueError):
    """A cache that cannot serve a dataset: mismatched, incomplete or corrupt."""


def shard_name(shard: int) -> str:
    return f"shard-{shard:05d}.safetensors"


def shard_tensors(indices: Tensor, gaussian: TargetMaps, direct: TargetMaps | None = None) -> dict[str, Tensor]:
    """The tensors of one shard from the token-grid targets of its frames (batch = frames)."""
    tensors = {
        "index": indices.to(torch.int64).contiguous(),
        "semantic": gaussian.semantic.to(torch.float16).contiguous(),
        "depth": gaussian.depth.to(torch.float32).contiguous(),
        "alpha": gaussian.alpha.to(torch.float16).contiguous(),
        "valid": gaussian.valid.to(torch.uint8).contiguous(),
    }
    if direct is not None:
        tensors |= {
            "direct_semantic": direct.semantic.to(torch.float16).contiguous(),
            "direct_depth": direct.depth.to(torch.float32).contiguous(),
            "direct_valid": direct.valid.to(torch.uint8).contiguous(),
        }
    return tensors


def write_shard(root: Path, shard: int, tensors: dict[str, Tensor], fingerprint: str) -> Path:
    """Write a shard atomically (serialised in memory, then one atomic file write)."""
    path = root / shard_name(shard)
    # One metadata entry: safetensors writes a metadata map in hash order, which
    # differs between processes, and the bytes of a shard must not.
    metadata = {"gaussian_cache": json.dumps({"fingerprint": fingerprint, "shard": shard}, sort_keys=True)}
    atomic_write_bytes(path, save(tensors, metadata=metadata))
    return path


@dataclass
class CacheManifest:
    fingerprint: dict  # dataset identity, teachers and their config, layout, package version
    shard_size: int
    num_frames: int
    layout: dict  # layout_dict(TokenLayout): name, frames, view_tokens, cameras
    feature_dim: int
    direct_2d: bool = False  # the shards also hold the teachers' own maps
    version: int = CACHE_VERSION

    @property
    def num_shards(self) -> int:
        return -(-self.num_frames // self.shard_size)

    @property
    def digest(self) -> str:
        text = json.dumps(self.fingerprint, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def shard_range(self, shard: int) -> tuple[int, int]:
        start = shard * self.shard_size
        return start, min(start + self.shard_size, self.num_frames)

    def to_json(self) -> str:
        return json.dumps(
            {"version": self.version, "fingerprint": self.fingerprint, "shard_size": self.shard_size,
             "num_frames": self.num_frames, "layout": self.layout, "feature_dim": self.feature_dim,
             "direct_2d": self.direct_2d},
            indent=2, sort_keys=True,
        )

    @classmethod
    def read(cls, root: Path) -> "CacheManifest":
        path = Path(root) / MANIFEST
        if not path.is_file():
            raise CacheError(f"{root} is not a Gaussian cache: it has no {MANIFEST}")
        try:
            data = json.loads(path.read_text())
            version = int(data["version"])
        except (ValueError, KeyError, TypeError) as error:
            raise CacheError(f"{path} is not a valid cache manifest: {error}") from None
        if version != CACHE_VERSION:
            raise CacheError(f"{path} is a version {version} cache; this package reads version "
                             f"{CACHE_VERSION}: rerun lerobot-gaussianwam-precompute into a new --output_dir")
        try:
            return cls(
                fingerprint=data["fingerprint"], shard_size=int(data["shard_size"]), num_frames=int(data["num_frames"]),
                layout=data["layout"], feature_dim=int(data["feature_dim"]), direct_2d=bool(data["direct_2d"]),
                version=version,
            )
        except (ValueError, KeyError, TypeError) as error:
            raise CacheError(f"{path} is not a valid cache manifest: {error}") from None


def dataset_identity(meta) -> dict:
    """What a cache must match in a dataset: its name, size, cameras and format revision."""
    return {
        "repo_id": meta.repo_id,
        "revision": str(meta.info.get("codebase_version")),
        "num_frames": int(meta.total_frames),
        "num_episodes": int(meta.total_episodes),
        "fps": int(meta.fps),
        "camera_keys": sorted(meta.camera_keys),
    }


class _Shard:
    """One shard, memory-mapped: its fields as row-sliceable views."""

    def __init__(self, path: Path, start: int, stop: int, fields: tuple[str, ...]) -> None:
        try:
            handle = safe_open(path, framework="np")
            index = handle.get_tensor("index")
            self.slices = {name: handle.get_slice(name) for name in fields}
        except (SafetensorError, OSError, RuntimeError) as error:
            raise CacheError(f"Gaussian cache shard {path} is corrupt ({error}); delete it and rerun the pass") from None
        if not np.array_equal(index, np.arange(start, stop)):
            raise CacheError(f"Gaussian cache shard {path} does not hold frames {start}..{stop - 1}; delete it and rerun")
        self._handle = handle  # keeps the mapping open

    def row(self, name: str, offset: int) -> np.ndarray:  # [1, ...]
        return self.slices[name][offset : offset + 1]


class GaussianCache:
    """Reads the targets of any frames by global index.

    Shards are memory-mapped when first touched and stay mapped (no file
    descriptor is held), so a batch costs one row copy per frame and field,
    whatever the cache's size.
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.manifest = CacheManifest.read(self.root)
        self._shards: dict[int, _Shard] = {}

    @property
    def cameras(self) -> list[str]:
        return list(self.manifest.layout.get("cameras", []))

    def check_dataset(self, meta) -> None:
        """Refuse a cache that was made from another dataset (or another version of it)."""
        self.check_dataset_identity(dataset_identity(meta))

    def check_dataset_identity(self, expected: dict) -> None:
        found = self.manifest.fingerprint.get("dataset", {})
        differing = sorted(k for k in expected if found.get(k) != expected[k])
        if differing:
            details = ", ".join(f"{k}: cache {found.get(k)!r} vs dataset {expected[k]!r}" for k in differing)
            raise CacheError(f"Gaussian cache {self.root} does not match the dataset ({details})")

    def check_layout(self, layout: TokenLayout | dict) -> None:
        """Refuse targets composed in another camera order or on another token grid."""
        expected = layout if isinstance(layout, dict) else layout_dict(layout)
        if expected.get("cameras") and self.cameras != list(expected["cameras"]):
            raise CacheError(
                f"Gaussian cache {self.root} composed its views in the camera order {self.cameras}, "
                f"the policy tiles its cameras as {list(expected['cameras'])}: rerun lerobot-gaussianwam-precompute "
                "with this policy's config"
            )
        if self.manifest.layout != expected:
            raise CacheError(
                f"Gaussian cache {self.root} is on the {self.manifest.layout} token layout, the policy uses {expected}"
            )

    def check_feature_dim(self, feature_dim: int) -> None:
        if self.manifest.feature_dim != feature_dim:
            raise CacheError(
                f"Gaussian cache {self.root} has {self.manifest.feature_dim}-D semantic targets, "
                f"the policy's target_feature_dim is {feature_dim}"
            )

    def check_direct_2d(self) -> None:
        if not self.manifest.direct_2d:
            raise CacheError(
                f"Gaussian cache {self.root} has no direct 2D maps, which distill_mode=direct_2d trains on: "
                "rerun lerobot-gaussianwam-precompute with --direct_2d=true"
            )

    def _shard(self, shard: int) -> _Shard:
        opened = self._shards.get(shard)
        if opened is None:
            path = self.root / shard_name(shard)
            if not path.is_file():
                raise CacheError(f"Gaussian cache {self.root} has no {path.name}: run the preprocessing pass to completion")
            names = GAUSSIAN_FIELDS + (tuple(f"direct_{n}" for n in DIRECT_FIELDS) if self.manifest.direct_2d else ())
            opened = self._shards[shard] = _Shard(path, *self.manifest.shard_range(shard), names)
        return opened

    def lookup(self, indices: Tensor, direct: bool = False) -> dict[str, Tensor]:
        """Targets of the frames ``indices`` [B], each [B, F, h, w(, C)] float32 (valid: bool):
        ``semantic``, ``depth``, ``alpha``, ``valid``; with ``direct``, the teachers' own
        maps ``semantic``, ``depth``, ``valid``."""
        if direct:
            self.check_direct_2d()
        indices = torch.as_tensor(indices).reshape(-1).to(torch.int64).cpu()
        num_frames = self.manifest.num_frames
        if indices.numel() and (indices.min() < 0 or indices.max() >= num_frames):
            bad = indices[(indices < 0) | (indices >= num_frames)][0].item()
            raise CacheError(f"frame index {bad} has no target in Gaussian cache {self.root} ({num_frames} frames)")
        fields = DIRECT_FIELDS if direct else GAUSSIAN_FIELDS
        stored = {name: f"direct_{name}" if direct else name for name in fields}
        shards, offsets = np.divmod(indices.numpy(), self.manifest.shard_size)
        rows: dict[str, list[np.ndarray]] = {name: [] for name in fields}
        for shard, offset in zip(shards.tolist(), offsets.tolist()):
            opened = self._shard(shard)
            for name in fields:
                rows[name].append(opened.row(stored[name], offset))
        out = {}
        for name in fields:
            if not rows[name]:
                raise CacheError("no frame indices to look up")
            stacked = torch.from_numpy(np.concatenate(rows[name]))
            out[name] = stacked.bool() if name == "valid" else stacked.float()
        return out


def save_manifest(root: Path, manifest: CacheManifest) -> None:
    atomic_write_bytes(Path(root) / MANIFEST, manifest.to_json().encode())
