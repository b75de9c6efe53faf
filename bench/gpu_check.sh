#!/usr/bin/env bash
# The users' path on one GPU in a few minutes (bench/gpu_check.py: the pass with gsplat, bf16
# training of both G policies at the tiny size, the export), on the CUDA image: PyTorch,
# accelerate, pandas, pyarrow, no network, none of lerobot's stack, MuJoCo or gsplat.
# Prepare where the project's venv is, then carry .whl/ and outputs/bench/libero:
#
#   bench/gpu_wheels.sh
#   .venv/bin/lerobot-gaussianwam-record --env.task=libero_object --env.task_ids=[0] --num_episodes=2 \
#       --episode_length=20 --image_size=64 --dataset.root=outputs/bench/libero
#
# and run this script from the repository root there. It prints the card with each figure.
set -euo pipefail
source bench/gpu_site.sh
source bench/gsplat_build.sh
python3 bench/gpu_check.py --dataset_root=outputs/bench/libero --device=cuda --steps="${STEPS:-300}" \
    --output_dir="${OUT:-outputs}/gpu_check"
