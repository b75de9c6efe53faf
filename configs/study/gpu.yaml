# The study's FastWAM arms sized for one GPU: about ten minutes on one H100 is the aim
# (bench/gpu_study.sh runs it there, on recordings made beforehand on the CPU by
# `make gpu-study-data`). Every other setting is the study's default (study/settings.py).
#   python eval/cpu_study.py --config_path=configs/study/gpu.yaml
# Towards the paper's recipe by flags: --preset=full (the released FastWAM weights) --image_size=224
#   --batch_size=32 --steps=... ; more seeds and the dose: --seeds='[0,1,2]'
#   --arms='[fastwam,gaussianwam,lambda_10,lambda_100]'.
output_dir: outputs/gpu_study
report: outputs/gpu_study/report.md
data_dir: outputs/gpu_study_data  # what make gpu-study-data writes (and packs for the GPU machine)
stages: [train, probe, open_loop, report]
# data: the recordings, made on the CPU (the simulator and its teacher live there)
suite: libero_object
task_ids: [0, 1, 2, 3]
train_episodes: 16
heldout_episodes: 4
episode_length: 48
image_size: 64
dimensions: [camera, light, noise, layout]
levels: [3]
# training: the small preset in bf16, four data-loader processes
preset: small
device: cuda
use_amp: true
num_workers: 4
optimizer_lr: 0.0005
arms: [fastwam, gaussianwam]
seeds: [0, 1]
steps: 1000
batch_size: 16
save_freq: 250  # the learning curve: each kept checkpoint's error and reliance
# analyses
probe_layers: [3, 6]  # 1-based; the small video expert has 6
