"""lerobot's LIBERO dataset format: the features and state its LIBERO env hands a policy, which
the LIBERO recorder and the Cosmos Policy data converter both write."""

from __future__ import annotations

import numpy as np
import torch

from ..lerobot_internals import quat_to_axis_angle
from ..policies.cosmos_policy.rollouts import episode_flag_features

IMAGE_KEYS = ("observation.images.image", "observation.images.image2")  # agentview, wrist


def libero_features(height: int, width: int, use_videos: bool = False) -> dict:
    """The cameras, the 8-D state, the 7-D action and the per-episode rollout and success flags."""
    kind = "video" if use_videos else "image"
    features = {
        key: {"dtype": kind, "shape": (height, width, 3), "names": ["height", "width", "channels"]}
        for key in IMAGE_KEYS
    }
    return {
        **features,
        "observation.state": {"dtype": "float32", "shape": (8,), "names": None},
        "action": {"dtype": "float32", "shape": (7,), "names": None},
        **episode_flag_features(),
    }


def libero_state(
    eef_pos: np.ndarray,  # [T, 3]
    eef_quat: np.ndarray,  # [T, 4] (x, y, z, w)
    gripper_qpos: np.ndarray,  # [T, 2]
) -> np.ndarray:  # [T, 8] float32
    """The 8-D ``observation.state`` lerobot's ``LiberoProcessorStep`` builds: eef position, axis-angle, gripper qpos."""
    axis_angle = quat_to_axis_angle(torch.as_tensor(np.asarray(eef_quat), dtype=torch.float32)).numpy()
    return np.concatenate([eef_pos, axis_angle, gripper_qpos], axis=1).astype(np.float32)
