"""Pack the GPU study's recordings and Gaussian caches (``make gpu-study-data``) for the GPU
machine that ``bench/gpu_study.sh`` runs on: a gzipped tar of a copy of the data folder whose
simulator channels keep the segmentation only. The probe reads it for its object classes; the
depth and the cameras were the pass's, which has run here. The data folder is left as it is;
the tar is written under a temporary name, then renamed.

    python bench/pack_gpu_study_data.py --data_dir=outputs/gpu_study_data --output=outputs/gpu_study_data.tar.gz
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tarfile
import tempfile
from pathlib import Path

from lerobot_gaussianwam.sim_channels import SIM_CHANNELS_DIR, keep_sim_channels

PACKED_CHANNELS = ("segmentation",)


def folder_bytes(folder: Path) -> int:
    return sum(f.stat().st_size for f in folder.rglob("*") if f.is_file())


def pack(data_dir: Path, output: Path) -> tuple[int, int]:
    """Write ``output``; returns (bytes of the packed folder unpacked, bytes of the tar)."""
    output.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=output.parent) as staging:  # beside output: the rename stays on its disk
        copy = Path(staging) / data_dir.name
        shutil.copytree(data_dir, copy)
        for channels in copy.rglob(SIM_CHANNELS_DIR):
            keep_sim_channels(channels.parent, PACKED_CHANNELS)
        archive = Path(staging) / "data.tar.gz"
        with tarfile.open(archive, "w:gz") as tar:
            tar.add(copy, arcname=data_dir.name)
        unpacked = folder_bytes(copy)
        os.replace(archive, output)
    return unpacked, output.stat().st_size


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data_dir", type=Path, default=Path("outputs/gpu_study_data"))
    parser.add_argument("--output", type=Path, default=Path("outputs/gpu_study_data.tar.gz"))
    args = parser.parse_args(argv)
    if not (args.data_dir / "train").is_dir():
        print(
            f"pack_gpu_study_data: {args.data_dir} holds no study recordings (train/): run make gpu-study-data",
            file=sys.stderr,
        )
        raise SystemExit(2)
    unpacked, packed = pack(args.data_dir, args.output)
    print(
        f"{args.output}: {packed / 1e6:.1f} MB, {unpacked / 1e6:.1f} MB unpacked (simulator channels: {', '.join(PACKED_CHANNELS)} only)"
    )


if __name__ == "__main__":
    main()
