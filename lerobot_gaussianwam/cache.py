"""The offline teacher cache: distillation targets of every frame of a dataset.

A cache is a directory with ``manifest.json`` (what the targets were made from:
its fingerprint) and safetensors shards ``shard-00000.safetensors``, ... Shard
k holds the global frame indices ``[k * shard_size, (k + 1) * shard_size)``:

    index            [n]                  int64, global frame index
    semantic         [n, F, h, w, C]      float16   T_sem on the token grid
    depth            [n, F, h, w]         float32   T_depth
    alpha            [n, F, h, w]         float16   T_alpha
    valid            [n, F, h, w]         uint8     T_valid
    direct_semantic  [n, F, h, w, C]      float16   the teachers' own maps (direct 2D baseline)
    direct_depth     [n, F, h, w]         float32
    direct_valid     [n, F, h, w]         uint8     M_geo on the token grid

Every file is written under a temporary name and renamed, so a shard on disk
is always whole; a rerun recomputes only the shards that are missing, in the
same batches, so an interrupted and resumed pass writes the same bytes as an
uninterrupted one.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save
from torch import Tensor

from .distillation import DIRECT_TARGET_KEYS, TARGET_KEYS
from .teacher.targets import TargetMaps

MANIFEST = "manifest.json"
CACHE_VERSION = 1


class CacheError(ValueError):
    """A cache that cannot serve a dataset: mismatched, incomplete or corrupt."""


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def shard_name(shard: int) -> str:
    return f"shard-{shard:05d}.safetensors"


def shard_tensors(indices: Tensor, gaussian: TargetMaps, direct: TargetMaps) -> dict[str, Tensor]:
    """The tensors of one shard from the token-grid targets of its frames (batch = frames)."""
    return {
        "index": indices.to(torch.int64).contiguous(),
        "semantic": gaussian.semantic.to(torch.float16).contiguous(),
        "depth": gaussian.depth.to(torch.float32).contiguous(),
        "alpha": gaussian.alpha.to(torch.float16).contiguous(),
        "valid": gaussian.valid.to(torch.uint8).contiguous(),
        "direct_semantic": direct.semantic.to(torch.float16).contiguous(),
        "direct_depth": direct.depth.to(torch.float32).contiguous(),
        "direct_valid": direct.valid.to(torch.uint8).contiguous(),
    }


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
    fingerprint: dict  # dataset identity, cameras, teachers and their config, layout, package version
    shard_size: int
    num_frames: int
    layout: dict  # name, frames, view_tokens (TokenLayout fields)
    feature_dim: int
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
             "num_frames": self.num_frames, "layout": self.layout, "feature_dim": self.feature_dim},
            indent=2, sort_keys=True,
        )

    @classmethod
    def read(cls, root: Path) -> "CacheManifest":
        path = Path(root) / MANIFEST
        if not path.is_file():
            raise CacheError(f"{root} is not a Gaussian cache: it has no {MANIFEST}")
        try:
            data = json.loads(path.read_text())
            manifest = cls(
                fingerprint=data["fingerprint"], shard_size=int(data["shard_size"]), num_frames=int(data["num_frames"]),
                layout=data["layout"], feature_dim=int(data["feature_dim"]), version=int(data["version"]),
            )
        except (ValueError, KeyError, TypeError) as error:
            raise CacheError(f"{path} is not a valid cache manifest: {error}") from None
        if manifest.version != CACHE_VERSION:
            raise CacheError(f"{path} is a version {manifest.version} cache; this package reads version "
                             f"{CACHE_VERSION}: rerun lerobot-gaussianwam-precompute into a new --output_dir")
        return manifest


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


class GaussianCache:
    """Reads the targets of any frames by global index, a few shards kept in memory."""

    def __init__(self, root: str | Path, max_open_shards: int = 8) -> None:
        self.root = Path(root)
        self.manifest = CacheManifest.read(self.root)
        self._shards: OrderedDict[int, dict[str, Tensor]] = OrderedDict()
        self._max_open = max_open_shards

    def check_dataset(self, meta) -> None:
        """Refuse a cache that was made from another dataset (or another version of it)."""
        expected = dataset_identity(meta)
        found = self.manifest.fingerprint.get("dataset", {})
        differing = sorted(k for k in expected if found.get(k) != expected[k])
        if differing:
            details = ", ".join(f"{k}: cache {found.get(k)!r} vs dataset {expected[k]!r}" for k in differing)
            raise CacheError(f"Gaussian cache {self.root} does not match the dataset ({details})")

    def check_layout(self, layout) -> None:
        if self.manifest.layout != layout_dict(layout):
            raise CacheError(
                f"Gaussian cache {self.root} is on the {self.manifest.layout} token layout, "
                f"the policy uses {layout_dict(layout)}"
            )

    def _shard(self, shard: int) -> dict[str, Tensor]:
        if shard in self._shards:
            self._shards.move_to_end(shard)
            return self._shards[shard]
        path = self.root / shard_name(shard)
        if not path.is_file():
            raise CacheError(f"Gaussian cache {self.root} has no {path.name}: run the preprocessing pass to completion")
        try:
            tensors = load_file(path)
        except (SafetensorError, OSError, RuntimeError) as error:
            raise CacheError(f"Gaussian cache shard {path} is corrupt ({error}); delete it and rerun the pass") from None
        start, stop = self.manifest.shard_range(shard)
        index = tensors.get("index")
        if index is None or not torch.equal(index, torch.arange(start, stop)):
            raise CacheError(f"Gaussian cache shard {path} does not hold frames {start}..{stop - 1}; delete it and rerun")
        self._shards[shard] = tensors
        if len(self._shards) > self._max_open:
            self._shards.popitem(last=False)
        return tensors

    def lookup(self, indices: Tensor, direct: bool = False) -> dict[str, Tensor]:
        """Targets of the frames ``indices`` [B] under the policy's batch keys, as float32
        (valid as bool), each [B, F, h, w(, C)]."""
        indices = indices.reshape(-1).to(torch.int64).cpu()
        if indices.numel() and (indices.min() < 0 or indices.max() >= self.manifest.num_frames):
            bad = indices[(indices < 0) | (indices >= self.manifest.num_frames)][0].item()
            raise CacheError(f"frame index {bad} has no target in Gaussian cache {self.root} ({self.manifest.num_frames} frames)")
        names = ("direct_semantic", "direct_depth", "direct_valid") if direct else ("semantic", "depth", "alpha", "valid")
        keys = DIRECT_TARGET_KEYS if direct else TARGET_KEYS
        rows: dict[str, list[Tensor]] = {name: [] for name in names}
        for index in indices.tolist():
            shard, offset = divmod(index, self.manifest.shard_size)
            tensors = self._shard(shard)
            for name in names:
                rows[name].append(tensors[name][offset])
        out = {}
        for name in names:
            stacked = torch.stack(rows[name])
            target = name.removeprefix("direct_")
            out[keys[target]] = stacked.bool() if target == "valid" else stacked.float()
        return out


def layout_dict(layout) -> dict:
    return {"name": layout.name, "frames": [list(f) for f in layout.frames], "view_tokens": list(layout.view_tokens)}


def save_manifest(root: Path, manifest: CacheManifest) -> None:
    atomic_write_bytes(Path(root) / MANIFEST, manifest.to_json().encode())
