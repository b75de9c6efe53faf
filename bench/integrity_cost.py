"""What a cache that proves its content costs: the targets lookup and the pass, before
and after, in one run.

    python bench/integrity_cost.py --before=<git revision> [--frames=270000] [--batches=600] [--pass_frames=128]

Checks out the package at ``--before`` in a temporary git worktree and runs, against
it and against this tree's package, ``bench/cache_loading.py --dataset_batches=0``
(the ``gaussianwam_targets`` step on ``--batches`` random batches of 32 from a
synthetic cache of ``--frames`` frames, LIBERO's size by default: from disk as a
first epoch, then the same batches from the page cache as later epochs; the first
batch opens the cache) and ``bench/precompute_throughput.py`` (the pass's frames/s
with the sim teacher, its CPU kernels built beforehand). The benches are this tree's, the package under them
either; the order is before, after, after, before, so that a drift of the machine
weighs on both alike, and each figure is the mean of its two runs. Last, the
verification a rerun of the pass makes of every finished shard, timed on a cache of
``--frames`` frames written by this tree's package.
"""

from __future__ import annotations

import argparse
import functools
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BENCH = Path(__file__).resolve().parent
ROOT = BENCH.parent
FIGURES = {
    "lookup from disk (ms)": ("cache_loading", r"median targets lookup per batch, from disk: ([0-9.]+) ms"),
    "lookup from the page cache (ms)": (
        "cache_loading",
        r"median targets lookup per batch, from the page cache: ([0-9.]+) ms",
    ),
    "first batch, opening included (ms)": ("cache_loading", r"from disk: first ([0-9.]+) ms"),
    "pass (frames/s)": ("precompute_throughput", r"^frames/s: ([0-9.]+)"),
}


def environment(package_root: Path, extensions: Path) -> dict[str, str]:
    # Each tree builds the CPU kernels in its own directory: torch rebuilds an extension whose
    # source path changes, and the two trees' paths alternate.
    return {
        **os.environ,
        "PYTHONPATH": str(package_root),
        "HF_HUB_OFFLINE": "1",
        "TORCH_EXTENSIONS_DIR": str(extensions / package_root.name),
    }


def run_bench(package_root: Path, extensions: Path, script: str, args: list[str]) -> str:
    """One bench script of this tree, with the package imported from ``package_root``."""
    result = subprocess.run(
        [sys.executable, str(BENCH / f"{script}.py"), *args],
        env=environment(package_root, extensions),
        capture_output=True,
        text=True,
        cwd=package_root,
    )
    if result.returncode:
        raise SystemExit(f"{script} failed under {package_root}:\n{result.stdout[-2000:]}{result.stderr[-2000:]}")
    return result.stdout


def build_kernels(package_root: Path, extensions: Path) -> None:
    """Build (or find built) the tree's CPU kernels, so that no timed run includes their build."""
    code = "from lerobot_gaussianwam.gaussian_field.cpu_splatting import _kernels; _kernels()"
    subprocess.run(
        [sys.executable, "-c", code], env=environment(package_root, extensions), check=True, cwd=package_root
    )


def figures(package_root: Path, extensions: Path, frames: int, batches: int, pass_frames: int) -> dict[str, float]:
    run = functools.partial(run_bench, package_root, extensions)
    outputs = {
        "cache_loading": run("cache_loading", [f"--frames={frames}", f"--batches={batches}", "--dataset_batches=0"]),
        "precompute_throughput": run("precompute_throughput", [f"--frames={pass_frames}"]),
    }
    found = {}
    for name, (script, pattern) in FIGURES.items():
        match = re.search(pattern, outputs[script], flags=re.MULTILINE)
        if match is None:
            raise SystemExit(f"{script} printed no {name!r}:\n{outputs[script][-2000:]}")
        found[name] = float(match.group(1))
    return found


def verification_seconds(frames: int) -> tuple[float, int]:
    """Seconds to verify every shard of a synthetic cache of ``frames`` frames, as a rerun of the pass does."""
    from synthetic_cache import write_synthetic_cache

    from lerobot_gaussianwam.cache import CacheManifest, shard_problem
    from lerobot_gaussianwam.policies.gaussianwam_fastwam.configuration_gaussianwam_fastwam import fastwam_layout

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "gaussian_cache"
        write_synthetic_cache(
            root, fastwam_layout(["observation.images.front", "observation.images.side"]), frames, 256
        )
        manifest = CacheManifest.read(root)
        start = time.perf_counter()
        problems = [shard_problem(root, manifest, k) for k in range(manifest.num_shards)]
        seconds = time.perf_counter() - start
    assert problems == [None] * manifest.num_shards, problems
    return seconds, manifest.num_shards


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", required=True, help="the git revision to compare with")
    parser.add_argument("--frames", type=int, default=270_000)
    parser.add_argument("--batches", type=int, default=600, help="random batches of 32 the lookup is timed on")
    parser.add_argument("--pass_frames", type=int, default=128)
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        before = Path(tmp) / "before"
        subprocess.run(
            ["git", "-C", str(ROOT), "worktree", "add", "--detach", str(before), args.before],
            check=True,
            capture_output=True,
        )
        extensions = Path(tmp) / "torch_extensions"
        try:
            for tree in (before, ROOT):
                build_kernels(tree, extensions)
            runs = {"before": [], "after": []}
            for name in ("before", "after", "after", "before"):
                tree = before if name == "before" else ROOT
                runs[name].append(figures(tree, extensions, args.frames, args.batches, args.pass_frames))
                print(f"{name}: {runs[name][-1]}", flush=True)
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(before)], check=True)
    print(
        f"\nbefore = {args.before}, after = this tree; {args.frames} frames in the cache, {args.pass_frames} in the pass"
    )
    for name in FIGURES:
        old, new = (statistics.mean(run[name] for run in runs[key]) for key in ("before", "after"))
        print(f"{name:<36} before {old:9.3f}   after {new:9.3f}   after / before {new / old:.3f}")
    seconds, shards = verification_seconds(args.frames)
    print(
        f"a rerun of the pass verifies the {shards} finished shards in {seconds:.1f} s ({seconds / shards * 1e3:.1f} ms a shard)"
    )


if __name__ == "__main__":
    main()
