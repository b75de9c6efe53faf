"""Frames per second of the whole preprocessing pass with the sim teacher on this CPU.

Records a tabletop dataset with simulator channels (no targets), then runs the
pass over it (read frames, fit the teacher, compose to FastWAM's grid, write
shards) and prints frames/s as its last line.

    python bench/precompute_throughput.py --frames=32 --batch_size=16 [--compile]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from lerobot_gaussianwam.policies.gaussianwam_fastwam.configuration_gaussianwam_fastwam import GaussianWamFastWamConfig
from lerobot_gaussianwam.precompute import DatasetArgs, PrecomputeConfig, TeacherArgs, print_summary, run_precompute
from lerobot_gaussianwam.sim.tabletop_dataset import record_tabletop_dataset
from lerobot_gaussianwam.gaussian_field.config import TeacherConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=32)
    parser.add_argument("--batch_size", type=int, default=16)
    parser.add_argument("--compile", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "tabletop"
        record_tabletop_dataset(root, num_episodes=2, episode_length=args.frames // 2, with_targets=False)
        config = PrecomputeConfig(
            dataset=DatasetArgs(repo_id="local/tabletop", root=root), batch_size=args.batch_size,
            policy=GaussianWamFastWamConfig(preset="tiny", device="cpu"),
            shard_size=args.batch_size * 2, teacher=TeacherArgs(fit=TeacherConfig(compile=args.compile)),
        )
        summary = run_precompute(config)
        print_summary(summary)
        print(f"batch {args.batch_size}, 50 fitting steps, {'compiled' if args.compile else 'eager'}")
        print(f"frames/s: {summary['frames_per_second']:.2f}")


if __name__ == "__main__":
    main()
