#!/usr/bin/env bash
# The wheels bench/gpu_check.sh installs on the CUDA image (which has PyTorch, transformers'
# dependencies, accelerate, pandas and pyarrow, but not lerobot's stack or gsplat), at the
# versions of this project's venv. Run from the repository root where .venv is; writes .whl/.
set -euo pipefail
packages="lerobot diffusers datasets draccus gymnasium termcolor mergedeep toml farama-notifications dill
          multiprocess transformers jsonlines xxhash"
pins=$(.venv/bin/python - $packages <<'PY'
import importlib.metadata as metadata, sys
print(" ".join(f"{name}=={metadata.version(name)}" for name in sys.argv[1:]))
PY
)
mkdir -p .whl
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
    -d .whl $pins
python3 -m pip download -q --no-deps -d .whl "gsplat==1.5.3"  # its sources: built on the GPU at first use
du -sh .whl
