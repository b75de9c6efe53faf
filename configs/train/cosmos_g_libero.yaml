# Cosmos Policy + GaussianWAM (Cosmos+G) on LIBERO (the paper's Table 1, Sec. 4.1):
#   accelerate launch --num_processes=8 $(which lerobot-train) --config_path=configs/train/cosmos_g_libero.yaml
# 5k iterations at an effective batch of 1920, Cosmos Policy's LIBERO setting (the paper: 8 GPUs x 30 x 8
# accumulation steps; lerobot-train has no gradient accumulation, so batch_size is per process: 8 x 240);
# Cosmos Policy's AdamW preset (lr 1e-4, betas 0.9 / 0.99, weight decay 0.1, 1k warm-up, then linear towards
# 0.3x at 30k, 0.06x after); the heads on the last of the 28 DiT blocks; Cosmos Policy's image augmentation,
# the targets moved with each sample's crop and rotation.
# First cache the targets for the cosmos layout:
#   lerobot-gaussianwam-precompute --dataset.repo_id=HuggingFaceVLA/libero --policy.type=gaussianwam_cosmos \
#       --teacher.geometry=vggt --teacher.semantic=clip --device=cuda
# The original fine-tunes Cosmos-Predict2-2B-Video2World; set policy.base_weights to a cosmos_policy
# checkpoint holding those DiT weights (none is converted by this package yet).
dataset:
  repo_id: HuggingFaceVLA/libero
policy:
  type: gaussianwam_cosmos
  device: cuda
  lambda_sem: 0.01
  lambda_depth: 0.01
  lambda_alpha: 0.005
  distill_layer: null  # the last of the 28 DiT blocks
  image_augmentation: true
  push_to_hub: false
steps: 5000
batch_size: 240
seed: 1000
save_freq: 1000
log_freq: 50
output_dir: outputs/train/cosmos_g_libero
wandb:
  enable: false
