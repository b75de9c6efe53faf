"""Cost of joining cached targets to training batches, relative to the dataset's own loading.

Loads batches of a tabletop dataset as lerobot-train does for FastWAM (9
observation steps, 32 actions), and times the cache lookup of the same batch's
frame indices. The last line is the ratio (target: <= 0.05).

    python bench/cache_loading.py --batch_size=8 --batches=10
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch

from lerobot_gaussianwam.cache import GaussianCache
from lerobot_gaussianwam.precompute import DatasetArgs, PrecomputeConfig, TeacherArgs, run_precompute
from lerobot_gaussianwam.sim.tabletop_dataset import record_tabletop_dataset
from lerobot_gaussianwam.teacher.config import FitOptimConfig, TeacherConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch_size", type=int, default=8)
    parser.add_argument("--batches", type=int, default=10)
    args = parser.parse_args()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "tabletop"
        record_tabletop_dataset(root, num_episodes=2, episode_length=48, with_targets=False)
        run_precompute(PrecomputeConfig(
            dataset=DatasetArgs(repo_id="local/tabletop", root=root), batch_size=16, shard_size=16,
            teacher=TeacherArgs(fit=TeacherConfig(optim=FitOptimConfig(steps=2))),
        ))
        fps = 10
        delta = {f"observation.images.{c}": [i / fps for i in range(0, 33, 4)] for c in ("front", "side")}
        delta |= {"observation.state": [i / fps for i in range(0, 33, 4)], "action": [i / fps for i in range(32)]}
        dataset = LeRobotDataset("local/tabletop", root=root, delta_timestamps=delta)
        loader = torch.utils.data.DataLoader(dataset, batch_size=args.batch_size, shuffle=True, num_workers=0,
                                             generator=torch.Generator().manual_seed(0))
        cache = GaussianCache(root / "gaussian_cache")
        cache.lookup(torch.arange(len(dataset)))  # warm: shards read once, as in a long run
        load, lookup = [], []
        batches = iter(loader)
        for _ in range(args.batches):
            start = time.perf_counter()
            batch = next(batches)
            load.append(time.perf_counter() - start)
            start = time.perf_counter()
            cache.lookup(batch["index"])
            lookup.append(time.perf_counter() - start)
        load_s, lookup_s = statistics.median(load), statistics.median(lookup)
        print(f"median per batch of {args.batch_size}: dataset {load_s * 1e3:.1f} ms, cached targets {lookup_s * 1e3:.2f} ms")
        print(f"target loading / dataset loading: {lookup_s / load_s:.4f}")


if __name__ == "__main__":
    main()
