"""A trained policy and a recorded dataset, loaded as the analyses read them."""

from __future__ import annotations

from pathlib import Path

from .settings import REPO_ID


def load_policy(checkpoint: Path):
    """A trained policy and its processors, as lerobot-eval loads them, without the training
    targets step (the analyses read other datasets than the one the cache is of)."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies import make_pre_post_processors
    from lerobot.policies.factory import get_policy_class

    from ..distillation.processor import without_targets_step

    policy_cfg = PreTrainedConfig.from_pretrained(checkpoint)
    policy_cfg.pretrained_path = checkpoint
    policy = get_policy_class(policy_cfg.type).from_pretrained(checkpoint).eval()
    preprocessor, postprocessor = make_pre_post_processors(policy_cfg=policy_cfg, pretrained_path=str(checkpoint))
    return policy, without_targets_step(preprocessor), postprocessor


def load_dataset(root: Path, policy_cfg=None):
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    delta = None
    if policy_cfg is not None:
        delta = resolve_delta_timestamps(policy_cfg, LeRobotDatasetMetadata(REPO_ID, root=root))
    return LeRobotDataset(REPO_ID, root=root, delta_timestamps=delta)


def side_by_side_frames(dataset, stride: int):  # [N, 3, H, W * V]
    """Every ``stride``-th frame of ``dataset`` with its cameras in sorted key order, side by
    side, in [0, 1]: the picture FastWAM's VAE encodes of one observation when the recording is
    at the policy's image size (FastWAM resizes each camera otherwise)."""
    import torch

    keys = sorted(dataset.meta.camera_keys)
    return torch.stack([torch.cat([dataset[i][key] for key in keys], dim=-1) for i in range(0, len(dataset), stride)])
