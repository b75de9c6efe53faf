"""lerobot's LIBERO dataset format: the features and state its LIBERO env hands a policy, which
the LIBERO recorder and the Cosmos Policy data converter both write, and two per-episode
columns Cosmos Policy's training reads (``policies/cosmos_policy/rollouts.py``):
``episode.rollout`` (1 for a policy rollout, 0 for a demonstration) and ``episode.success``."""

from __future__ import annotations

import numpy as np
import torch

from ..lerobot_internals import quat_to_axis_angle

IMAGE_KEYS = ("observation.images.image", "observation.images.image2")  # agentview, wrist
ROLLOUT_KEY = "episode.rollout"
SUCCESS_KEY = "episode.success"


def episode_flag_features() -> dict[str, dict]:
    """The two columns' LeRobotDataset features."""
    return {key: {"dtype": "float32", "shape": (1,), "names": None} for key in (ROLLOUT_KEY, SUCCESS_KEY)}


def episode_flags(rollout: bool, success: bool) -> dict:
    """One frame's values of the two columns."""
    return {
        ROLLOUT_KEY: np.array([float(rollout)], dtype=np.float32),
        SUCCESS_KEY: np.array([float(success)], dtype=np.float32),
    }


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
