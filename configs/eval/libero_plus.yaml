# LIBERO-Plus (Table 1's seven perturbation columns): camera, robot, language, noise and layout on LIBERO-Plus's
# official tasks, light and background from the procedural wrappers at levels 1-5 (their official tasks need
# assets that are not on PyPI); one episode an official task, and one a task and level for light and background.
#   python eval/run_benchmark.py --config_path=configs/eval/libero_plus.yaml \
#       --policy.path=outputs/train/fastwam_g_libero/checkpoints/last/pretrained_model --method="FastWAM + GaussianWAM"
suites: [libero_spatial, libero_object, libero_goal, libero_10]
dimensions: [camera, robot, language, light, background, noise, layout]
levels: [1, 2, 3, 4, 5]
official_tasks: true
n_episodes: 1
observation_size: 256
device: cuda
output_dir: outputs/eval/libero_plus
