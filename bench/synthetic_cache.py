"""A Gaussian cache of random targets on a policy's token layout, for the benchmarks,
and the targets step's join as a training preprocessor runs it."""

from __future__ import annotations

import contextlib
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

import torch
from lerobot.processor import TransitionKey
from lerobot.processor.converters import create_transition
from tqdm import tqdm

from lerobot_gaussianwam.cache import CacheManifest, save_manifest, shard_tensors, write_shard
from lerobot_gaussianwam.distillation.processor import GaussianTargetsStep
from lerobot_gaussianwam.gaussian_field.layout import TokenLayout, layout_dict
from lerobot_gaussianwam.gaussian_field.targets import TargetMaps


def write_synthetic_cache(
    root: Path, layout: TokenLayout, frames: int, shard_size: int, on_shard: Callable[[Path], None] | None = None
) -> None:
    grid = layout.token_grid
    manifest = CacheManifest(
        fingerprint={"dataset": {}, "synthetic": True},
        shard_size=shard_size,
        num_frames=frames,
        layout=layout_dict(layout),
        feature_dim=64,
    )
    save_manifest(root, manifest)
    g = torch.Generator().manual_seed(0)
    for shard in tqdm(
        range(manifest.num_shards), desc="synthetic cache", unit="shard", disable=manifest.num_shards < 10
    ):
        start, stop = manifest.shard_range(shard)
        n = stop - start
        targets = TargetMaps(
            semantic=torch.randn(n, *grid, 64, generator=g, dtype=torch.float16),
            depth=torch.rand(n, *grid, generator=g),
            alpha=torch.rand(n, *grid, generator=g),
            valid=torch.rand(n, *grid, generator=g) > 0.3,
        )
        path = write_shard(root, shard, shard_tensors(torch.arange(start, stop), targets), manifest.digest)
        if on_shard is not None:
            on_shard(path)


def targets_step(cache_dir: Path, layout: TokenLayout) -> GaussianTargetsStep:
    return GaussianTargetsStep(cache_dir=str(cache_dir), layout=layout_dict(layout), feature_dim=64)


def join_targets(step: GaussianTargetsStep, batch: dict) -> dict:
    """``batch`` (with ``index``) plus its frames' targets, through the step as the preprocessor calls it."""
    observation = {k: v for k, v in batch.items() if k.startswith("observation.")}
    out = step(create_transition(observation=observation, complementary_data={"index": batch["index"]}))
    return {**batch, **out[TransitionKey.OBSERVATION]}


@contextlib.contextmanager
def synthetic_targets_step(
    layout: TokenLayout, frames: int = 4096, shard_size: int = 256
) -> Iterator[GaussianTargetsStep]:
    """A targets step over a synthetic cache of ``frames`` frames in a temporary directory (removed after)."""
    root = Path(tempfile.mkdtemp())
    try:
        write_synthetic_cache(root / "gaussian_cache", layout, frames, shard_size)
        yield targets_step(root / "gaussian_cache", layout)
    finally:
        shutil.rmtree(root)
