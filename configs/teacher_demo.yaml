# The demo's configuration with every teacher hyper-parameter spelled out
# (these are the defaults): lerobot-gaussianwam-demo --config_path=configs/teacher_demo.yaml
output_dir: outputs/demo
seed: 0
image_size: 224
teacher:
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
