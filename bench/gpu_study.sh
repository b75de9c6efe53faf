#!/usr/bin/env bash
# The study's FastWAM arms on one GPU (configs/study/gpu.yaml: the small preset in bf16, about ten
# minutes on one H100), on the CUDA image: PyTorch, accelerate, pandas, pyarrow, matplotlib and
# scikit-learn, no network, none of lerobot's stack or MuJoCo. Prepare where the project's venv is,
# then carry .whl/ and outputs/gpu_study_data.tar.gz:
#
#   bench/gpu_wheels.sh
#   make gpu-study-data    # the recordings and their Gaussian caches, made on the CPU
#
# and run this script from the repository root there; its flags go to the study (for example
# --seeds='[0,1,2]' --arms='[fastwam,gaussianwam,lambda_10,lambda_100]'). Prints the card, then the
# report (written to $OUT, or outputs/gpu_study).
set -euo pipefail
source bench/gpu_site.sh
tar -xzf outputs/gpu_study_data.tar.gz -C outputs
report="${OUT:-outputs/gpu_study}/gpu_study.md"
echo "device: $(nvidia-smi --query-gpu=name,memory.total --format=csv,noheader)"
python3 eval/cpu_study.py --config_path=configs/study/gpu.yaml --report="$report" "$@"
cat "$report"
