# Ablation (Table 3): Direct CLIP + VGGT, the teachers' own maps on the token grid (no Gaussian field,
# no alpha term); the cache must hold them: lerobot-gaussianwam-precompute ... --direct_2d=true
# Everything else as fastwam_g_libero.yaml:
#   accelerate launch --num_processes=8 $(which lerobot-train) --config_path=configs/train/fastwam_g_libero_direct_2d.yaml
dataset:
  repo_id: HuggingFaceVLA/libero
policy:
  type: gaussianwam_fastwam
  device: cuda
  lambda_g: 1.0
  lambda_sem: 0.01
  lambda_depth: 0.01
  lambda_alpha: 0.005
  use_semantic_loss: true
  use_depth_loss: true
  use_alpha_loss: true
  distill_layer: null  # the last of FastWAM's 30 video-expert layers
  distill_mode: direct_2d
  push_to_hub: false
steps: 70000
batch_size: 4
seed: 1000
use_policy_training_preset: false
optimizer:
  type: adamw
  lr: 1.0e-4
  weight_decay: 1.0e-2
scheduler:
  type: cosine_decay_with_warmup
  num_warmup_steps: 0
  num_decay_steps: 70000
  peak_lr: 1.0e-4
  decay_lr: 0.0
save_freq: 10000
log_freq: 200
output_dir: outputs/train/fastwam_g_libero_direct_2d
wandb:
  enable: false
