# Sourced by the GPU scripts once gsplat is importable: prints the card, builds gsplat's CUDA
# kernels for this card's architecture alone with every core, and prints the build's seconds.
export TORCH_CUDA_ARCH_LIST="${TORCH_CUDA_ARCH_LIST:-$(python3 -c 'import torch; print("%d.%d" % torch.cuda.get_device_capability())')}"
export MAX_JOBS="${MAX_JOBS:-$(nproc)}"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
start=$(date +%s)
python3 -c "from gsplat.cuda._backend import _C; assert _C is not None, 'gsplat did not build'"
echo "gsplat's CUDA build: $(( $(date +%s) - start )) s"
