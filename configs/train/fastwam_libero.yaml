# Its base without distillation: FastWAM with the same data, steps, batch and optimiser (Table 1's FastWAM row).
#   accelerate launch --num_processes=8 $(which lerobot-train) --config_path=configs/train/fastwam_libero.yaml
dataset:
  repo_id: HuggingFaceVLA/libero
policy:
  type: fastwam
  device: cuda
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
output_dir: outputs/train/fastwam_libero
wandb:
  enable: false
