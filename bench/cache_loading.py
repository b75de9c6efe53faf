"""Cost of joining cached targets to training batches at LIBERO's size, relative to the dataset's own loading.

Writes a synthetic cache of ``--frames`` frames (default 270,000, LIBERO's four suites)
in the project's own shard format (2 cameras on FastWAM's 7 x 14 token grid, 64-D,
256 frames a shard: about 3.5 GB), evicts it from the page cache, then times the
``gaussianwam_targets`` processor step, the path lerobot-train runs, on uniformly
random batches of ``--batch_size`` frame indices. Nothing is read before the first
timed batch: the first pass over the batches reads every row from disk, as a first
epoch does; a second pass over the same batches finds the rows in the page cache, as
later epochs do (LIBERO's cache fits in memory). The denominator is LeRobotDataset's own loading of a batch of the same
size as lerobot-train loads it for FastWAM (9 observation steps of 2 cameras, 32
actions), from a small recorded tabletop dataset, stored once as PNG frames and once
as MP4 (as the Hub's LIBERO datasets are), the MP4 decoded by torchcodec (lerobot's
default) and by pyav (its fallback when torchcodec finds no FFmpeg libraries). The last lines
are the median lookup per batch, from disk and from the page cache, and the ratio of
the first to the dataset's loading (goals: <= 2 ms, <= 0.05).

    python bench/cache_loading.py --frames=270000 --batch_size=32 --batches=200
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import torch

from synthetic_cache import targets_step, write_synthetic_cache

from lerobot_gaussianwam.policies.gaussianwam_fastwam.configuration_gaussianwam_fastwam import fastwam_layout

CAMERAS = ["observation.images.front", "observation.images.side"]


def evict_from_page_cache(path: Path) -> None:
    """Drop a file's pages from the OS cache, so the first read of each row goes to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
        os.close(fd)


def dataset_batch_seconds(batch_size: int, batches: int, root: Path, video_backend: str | None = None) -> list[float]:
    """Seconds per batch of LeRobotDataset loading as lerobot-train loads it for FastWAM, from
    a recorded tabletop dataset at ``root`` (PNG frames, or MP4 decoded by ``video_backend``)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    fps = 10
    steps = [i / fps for i in range(0, 33, 4)]
    delta = {camera: steps for camera in CAMERAS} | {"observation.state": steps, "action": [i / fps for i in range(32)]}
    dataset = LeRobotDataset("local/tabletop", root=root, delta_timestamps=delta, video_backend=video_backend)
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, shuffle=True, num_workers=0, generator=torch.Generator().manual_seed(0)
    )
    seconds, batch_iter = [], iter(loader)
    for _ in range(batches):
        start = time.perf_counter()
        try:
            next(batch_iter)
        except StopIteration:
            batch_iter = iter(loader)
            next(batch_iter)
        seconds.append(time.perf_counter() - start)
    return seconds


def lookup_seconds(cache_dir: Path, frames: int, batch_size: int, batches: int) -> tuple[list[float], list[float]]:
    """Seconds of the step on each batch: a first pass from a cold page cache, then the same batches again."""
    from lerobot.processor import TransitionKey
    from lerobot.processor.converters import create_transition

    step = targets_step(cache_dir, fastwam_layout(CAMERAS))
    g = torch.Generator().manual_seed(1)
    indices = [torch.randint(0, frames, (batch_size,), generator=g) for _ in range(batches)]
    passes = []
    for _ in range(2):
        seconds = []
        for index in indices:
            transition = create_transition(
                observation={"observation.state": torch.zeros(batch_size, 8)}, complementary_data={"index": index}
            )
            start = time.perf_counter()
            out = step(transition)  # the very first call also opens the cache (manifest and checks)
            seconds.append(time.perf_counter() - start)
            assert out[TransitionKey.OBSERVATION]["observation.gaussian.semantic"].shape == (batch_size, 1, 7, 14, 64)
        passes.append(seconds)
    return passes[0], passes[1]


def print_lookup(args, size: int, cold: list[float], warm: list[float]) -> None:
    print(
        f"cache: {args.frames} frames in {-(-args.frames // args.shard_size)} shards, {size / 1e9:.2f} GB, started cold"
    )
    print(
        f"targets step, {args.batches} random batches of {args.batch_size} from disk: first {cold[0] * 1e3:.2f} ms "
        f"(opening the cache included), 90th percentile {sorted(cold)[int(0.9 * len(cold))] * 1e3:.2f} ms, "
        f"max {max(cold) * 1e3:.2f} ms"
    )
    print(f"median targets lookup per batch, from disk: {statistics.median(cold) * 1e3:.3f} ms")
    print(f"median targets lookup per batch, from the page cache: {statistics.median(warm) * 1e3:.3f} ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=270_000)
    parser.add_argument("--shard_size", type=int, default=256)
    parser.add_argument("--batch_size", type=int, default=32)
    parser.add_argument("--batches", type=int, default=200)
    parser.add_argument("--dataset_batches", type=int, default=20, help="0: time the lookup alone")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        cache_dir = Path(tmp) / "gaussian_cache"
        write_synthetic_cache(
            cache_dir, fastwam_layout(CAMERAS), args.frames, args.shard_size, on_shard=evict_from_page_cache
        )
        size = sum(p.stat().st_size for p in cache_dir.glob("shard-*.safetensors"))
        cold, warm = lookup_seconds(cache_dir, args.frames, args.batch_size, args.batches)
        if not args.dataset_batches:
            print_lookup(args, size, cold, warm)
            return
        from lerobot_gaussianwam.sim.tabletop_dataset import record_tabletop_dataset

        images, videos = Path(tmp) / "tabletop_png", Path(tmp) / "tabletop_mp4"
        record_tabletop_dataset(images, num_episodes=2, episode_length=48)
        record_tabletop_dataset(videos, num_episodes=2, episode_length=48, videos=True)
        load = {
            name: statistics.median(dataset_batch_seconds(args.batch_size, args.dataset_batches, root, backend))
            for name, root, backend in (
                ("PNG frames", images, None),
                ("MP4, torchcodec", videos, "torchcodec"),
                ("MP4, pyav", videos, "pyav"),
            )
        }
    load_s, cold_s = load["PNG frames"], statistics.median(cold)
    print_lookup(args, size, cold, warm)
    for name, seconds in load.items():
        print(
            f"LeRobotDataset, {args.dataset_batches} batches of {args.batch_size}, {name}: median {seconds * 1e3:.1f} ms"
        )
    print(
        f"video decoding, torchcodec / pyav (pyav is lerobot's fallback when torchcodec's FFmpeg libraries "
        f"are missing): {load['MP4, torchcodec'] / load['MP4, pyav']:.2f}"
    )
    print(
        f"target loading (from disk) / dataset loading: {cold_s / load_s:.4f} (PNG), "
        f"{cold_s / load['MP4, torchcodec']:.4f} (MP4, torchcodec)"
    )


if __name__ == "__main__":
    main()
