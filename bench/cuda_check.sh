#!/usr/bin/env bash
# The renderer's GPU checks and timings in one run, on a CUDA machine that has PyTorch (with
# numpy, rich, jaxtyping, ninja, pytest, safetensors) but no network and none of lerobot,
# MuJoCo or gsplat. Prepare on a machine with the project's venv, then carry .whl/ and
# outputs/bench/ to the GPU machine and run this script from the repository root there:
#
#   python3 -m pip download --no-deps -d .whl gsplat==1.5.3
#   .venv/bin/python bench/teacher_throughput.py --batches=0 --save_inputs=outputs/bench/tabletop16.safetensors
#
# gsplat compiles its CUDA kernels at first use (all its sources: gsplat 1.5.3 built for sm_90 with
# CUDA 13.0 and torch 2.11 in 4.3 min on the 2-core development CPU, with no GPU): here for this
# card's architecture alone, with every core. Prints the card, the gsplat backend's tests
# (tests/test_gsplat_backend.py: gsplat against the sparse CPU renderer) and the teacher bench
# on CUDA (dense and gsplat) at three batch sizes and on this machine's CPU (dense and sparse).
set -euo pipefail
inputs=outputs/bench/tabletop16.safetensors
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/gsplat-site .whl/gsplat-*.whl
export PYTHONPATH=/tmp/gsplat-site PYTHONUNBUFFERED=1
source bench/gsplat_build.sh
# A failing test must not cost the timings (the device time is spent either way): report it at the end.
tests=0
python3 bench/core_only.py -m pytest -q -p no:cacheprovider tests/test_gsplat_backend.py || tests=$?
for batch in 16 256 1024; do
    python3 bench/core_only.py bench/teacher_throughput.py --device=cuda --inputs="$inputs" --batch_size="$batch"
done
python3 bench/core_only.py bench/teacher_throughput.py --device=cpu --inputs="$inputs" --batch_size=16
echo "tests/test_gsplat_backend.py exit status: $tests"
exit "$tests"
