"""Frames per second of the whole preprocessing pass with the sim teacher on this CPU,
and its wall time split over processes.

Records a tabletop dataset with simulator channels (no targets), then runs the
pass over it (read frames, fit the teacher, compose to FastWAM's grid, write
shards) in this process and prints frames/s. With ``--processes=N`` it then runs
the pass's command line on the same dataset as one process (with torch's default
threads, every core, and with 1 thread) and as N processes of 1 thread under
``torchrun`` (its default), and prints the wall times (start-up included: what a
user waits), their ratios, and whether the caches are identical byte for byte.

    python bench/precompute_throughput.py --frames=32 --batch_size=16 [--compile]
    python bench/precompute_throughput.py --frames=256 --batch_size=16 --processes=2
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from lerobot_gaussianwam.commands import installed_command, offline_environment
from lerobot_gaussianwam.gaussian_field.config import FitConfig
from lerobot_gaussianwam.policies.gaussianwam_fastwam.configuration_gaussianwam_fastwam import GaussianWamFastWamConfig
from lerobot_gaussianwam.precompute import DatasetArgs, PrecomputeConfig, print_summary, run_precompute
from lerobot_gaussianwam.sim.tabletop_dataset import record_tabletop_dataset


def timed_cli_pass(root: Path, output: Path, batch_size: int, processes: int, threads: int | None) -> float:
    """Wall seconds of ``lerobot-gaussianwam-precompute`` over ``root``, under torchrun if ``processes`` > 1,
    with ``threads`` intra-op threads a process (None: torch's default, every core)."""
    command = [
        installed_command("lerobot-gaussianwam-precompute"),
        "--dataset.repo_id=local/tabletop",
        f"--dataset.root={root}",
        "--policy.type=gaussianwam_fastwam",
        "--policy.preset=tiny",
        f"--output_dir={output}",
        f"--batch_size={batch_size}",
        f"--shard_size={batch_size * 2}",
    ]
    if processes > 1:
        command = [
            installed_command("torchrun"),
            "--standalone",
            f"--nproc_per_node={processes}",
            "--no-python",
            *command,
        ]
    env = {key: value for key, value in offline_environment().items() if key != "OMP_NUM_THREADS"}
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    start = time.perf_counter()
    subprocess.run(command, check=True, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - start


def same_bytes(first: Path, second: Path) -> bool:
    files = sorted(p.name for p in first.iterdir() if p.is_file())
    return files == sorted(p.name for p in second.iterdir() if p.is_file()) and all(
        (first / name).read_bytes() == (second / name).read_bytes() for name in files
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=32)
    parser.add_argument("--batch_size", type=int, default=16)
    parser.add_argument("--compile", action="store_true")
    parser.add_argument("--processes", type=int, default=1, help="also time the command line as 1 and as N processes")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "tabletop"
        record_tabletop_dataset(root, num_episodes=2, episode_length=args.frames // 2)
        config = PrecomputeConfig(
            dataset=DatasetArgs(repo_id="local/tabletop", root=root),
            batch_size=args.batch_size,
            policy=GaussianWamFastWamConfig(preset="tiny", device="cpu"),
            output_dir=Path(tmp) / "in_process",
            shard_size=args.batch_size * 2,
            fit=FitConfig(compile=args.compile),
        )
        summary = run_precompute(config)
        print_summary(summary)
        print(f"batch {args.batch_size}, 50 fitting steps, {'compiled' if args.compile else 'eager'}")
        print(f"frames/s: {summary['frames_per_second']:.2f}")
        if args.processes > 1:
            out = Path(tmp)
            alone = timed_cli_pass(root, out / "alone", args.batch_size, 1, None)
            one = timed_cli_pass(root, out / "one", args.batch_size, 1, 1)
            many = timed_cli_pass(root, out / "many", args.batch_size, args.processes, 1)
            print(
                f"command line, {args.frames} frames: 1 process with every core {alone:.1f} s; 1 process of 1 thread "
                f"{one:.1f} s; {args.processes} processes of 1 thread under torchrun {many:.1f} s"
            )
            print(
                f"{args.processes} processes / 1 process, 1 thread each: {many / one:.2f}; "
                f"/ 1 process with every core: {many / alone:.2f}"
            )
            print(
                f"caches identical byte for byte: {same_bytes(out / 'one', out / 'many') and same_bytes(out / 'alone', out / 'many')}"
            )


if __name__ == "__main__":
    sys.exit(main())
