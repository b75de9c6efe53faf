# The demo's configuration with every setting spelled out (these are the defaults):
#   lerobot-gaussianwam-demo --config_path=configs/demo.yaml
output_dir: outputs/demo
seed: 0
stages: [teacher, record, precompute, train, export, evaluate]
# the LIBERO part: scripted libero_object episodes, the pass, the tiny gaussianwam_fastwam, lerobot-eval
episodes: 4
episode_length: 40
camera_size: 128
fit_steps: 50
train_steps: 40
batch_size: 4
eval_episode_length: 64
perturbation: camera
level: 3
# the tabletop teacher figure
image_size: 224
fit:
  grid_size: 14          # paper
  feature_dim: 64        # paper
  tau_alpha: 0.0001      # paper
  init_scale: 0.5
  init_thickness: 0.5
  init_opacity: 0.9
  compile: false
  geometry:
    mode: absolute       # or quantile
    threshold: 0.5
    quantile: 0.2
    min_depth: 0.001
  render:
    eps2d: 0.3
    near_plane: 0.01
    alpha_max: 0.999
    cull_sigma: 5.0
    backend: auto        # cpu on the CPU, reference elsewhere; or reference, cpu, gsplat (CUDA)
    sparse_log_alpha_cut: -20.0
  loss:
    lambda_sem: 1.0
    lambda_depth: 1.0
    lambda_cov: 0.5
    weight_scale: 0.01
    weight_drift: 0.01
    weight_feature: 0.1
  optim:
    steps: 50            # N_fit, paper
    lr_center: 0.05
    lr_rotation: 0.02
    lr_scale: 0.03
    lr_opacity: 0.05
    lr_feature: 0.01
    optimize_features: false
