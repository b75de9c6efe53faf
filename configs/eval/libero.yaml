# LIBERO (Table 1's LIBERO column): the four suites, every task, 50 episodes each, clean.
#   python eval/run_benchmark.py --config_path=configs/eval/libero.yaml \
#       --policy.path=outputs/train/fastwam_g_libero/checkpoints/last/pretrained_model --method="FastWAM + GaussianWAM"
suites: [libero_spatial, libero_object, libero_goal, libero_10]
dimensions: [clean]
n_episodes: 50
observation_size: 256
device: cuda
output_dir: outputs/eval/libero
