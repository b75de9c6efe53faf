"""The per-channel mean and standard deviation of the tiny Wan VAE's raw latents over a
recording's frames, as FastWAM encodes them (the cameras in sorted key order, side by side,
in [-1, 1]): the constants ``TINY_LATENTS_MEAN`` / ``TINY_LATENTS_STD`` in
``lerobot_gaussianwam/policies/tiny_wan.py`` hold, so that the tiny VAE's standardized
latents are about unit-variance as Wan2.2's are with its own constants.

    python bench/tiny_vae_latents.py --root=outputs/reliance_sweep/layout5_64px_small_1000/data/train --stride=4
"""

from __future__ import annotations

import argparse

from lerobot_gaussianwam.policies.tiny_wan import raw_latent_statistics, tiny_wan_vae
from lerobot_gaussianwam.study.loading import load_dataset, side_by_side_frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", required=True, help="a LeRobot dataset folder (a study's recording)")
    parser.add_argument("--stride", type=int, default=4, help="every k-th frame is encoded")
    args = parser.parse_args()
    dataset = load_dataset(args.root)
    frames = side_by_side_frames(dataset, args.stride)  # [N, 3, H, W * V] in [0, 1]
    mean, std = raw_latent_statistics(tiny_wan_vae(), frames)
    print(f"{len(frames)} frames of {list(frames.shape[1:])} from {args.root}")
    print("TINY_LATENTS_MEAN =", [round(v, 4) for v in mean.tolist()])
    print("TINY_LATENTS_STD =", [round(v, 4) for v in std.tolist()])


if __name__ == "__main__":
    main()
