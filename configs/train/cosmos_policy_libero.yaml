# Its base: Cosmos Policy with the same data, iterations and batch, trained as the original trains it
# (with its image augmentation):
#   accelerate launch --num_processes=8 $(which lerobot-train) --config_path=configs/train/cosmos_policy_libero.yaml
dataset:
  repo_id: HuggingFaceVLA/libero
policy:
  type: cosmos_policy
  device: cuda
  image_augmentation: true
  push_to_hub: false
steps: 5000
batch_size: 240
seed: 1000
save_freq: 1000
log_freq: 50
output_dir: outputs/train/cosmos_policy_libero
wandb:
  enable: false
