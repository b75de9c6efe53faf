"""Demonstrations and policy rollouts in Cosmos Policy's training data.

The original's LIBERO recipe trains on demonstrations and on rollouts of a policy, each
rollout a success or a failure. Here that is two per-frame columns of a LeRobotDataset,
constant over an episode (a converted or recorded dataset writes them; a dataset without
them is all demonstrations):

- ``episode.rollout``: 1 for a policy rollout, 0 for a demonstration;
- ``episode.success``: 1 when the episode succeeded, 0 when it failed.

A failed episode, a rollout or a recording that missed its goal, is a failure: its value
target is -1 at every frame (its reward is 0) and it is sampled as a rollout. The original draws
half its samples from demonstrations and half from rollouts, half of those successes
(``demonstration_sampling_prob``, ``success_rollout_sampling_prob``); lerobot-train samples
frames uniformly, so each kind's loss is weighted by its share in the recipe over its share
of the dataset's frames, which gives the recipe's mix in expectation.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor

ROLLOUT_KEY = "episode.rollout"
SUCCESS_KEY = "episode.success"
KINDS = ("demonstration", "success_rollout", "failure_rollout")
DEMONSTRATION, SUCCESS_ROLLOUT, FAILURE_ROLLOUT = range(3)
SAMPLE_KIND_KEY = "sample_kind"  # [B] long: each training sample's kind (the cosmos_value step adds it)
SAMPLE_WEIGHT_KEY = "sample_weight"  # [B]: its loss weight, for the recipe's mix


def episode_flag_features() -> dict[str, dict]:
    """The two columns' LeRobotDataset features."""
    return {key: {"dtype": "float32", "shape": (1,), "names": None} for key in (ROLLOUT_KEY, SUCCESS_KEY)}


def episode_flags(rollout: bool, success: bool) -> dict:
    """One frame's values of the two columns."""
    return {ROLLOUT_KEY: np.array([float(rollout)], dtype=np.float32), SUCCESS_KEY: np.array([float(success)], dtype=np.float32)}


def kinds_of(rollout: Tensor, success: Tensor) -> Tensor:  # [N], [N] -> [N] long, one of KINDS
    """A failed episode is a failure, rollout or not (a scripted recording can fail too)."""
    rollout, success = rollout.reshape(-1) > 0.5, success.reshape(-1) > 0.5
    return torch.where(success, torch.where(rollout, SUCCESS_ROLLOUT, DEMONSTRATION), FAILURE_ROLLOUT).long()


def episode_kinds(dataset_meta) -> Tensor:  # [E] long: the kind of each episode index
    """Each episode's kind, from the two columns of the dataset's data files (read alone:
    lerobot keeps no per-episode copy of a column); all demonstrations without them."""
    import pyarrow.parquet as pq

    episodes = torch.as_tensor(list(dataset_meta.episodes["episode_index"]))
    kinds = torch.zeros(int(episodes.max()) + 1, dtype=torch.long)
    if ROLLOUT_KEY not in dataset_meta.features:
        return kinds
    if SUCCESS_KEY not in dataset_meta.features:
        raise ValueError(f"the dataset has {ROLLOUT_KEY!r} but not {SUCCESS_KEY!r}: a rollout needs its success flag")
    for path in sorted((Path(dataset_meta.root) / "data").glob("*/*.parquet")):
        table = pq.read_table(path, columns=["episode_index", ROLLOUT_KEY, SUCCESS_KEY])
        index = torch.as_tensor(table.column("episode_index").to_numpy())
        flags = [torch.as_tensor(np.stack(table.column(key).to_numpy(zero_copy_only=False))) for key in (ROLLOUT_KEY, SUCCESS_KEY)]
        frame_kinds = kinds_of(*flags)
        for episode in torch.unique(index).tolist():
            values = torch.unique(frame_kinds[index == episode])
            if len(values) != 1:
                raise ValueError(f"episode {episode} of {dataset_meta.root} changes its {ROLLOUT_KEY!r} or "
                                 f"{SUCCESS_KEY!r} between frames: they are per-episode flags")
            kinds[episode] = values[0]
    return kinds


def kind_frames(dataset_meta, kinds: Tensor) -> Tensor:  # [3] frames of each kind
    lengths = torch.as_tensor(list(dataset_meta.episodes["length"]), dtype=torch.long)
    episodes = torch.as_tensor(list(dataset_meta.episodes["episode_index"]))
    return torch.bincount(kinds[episodes], weights=lengths.double(), minlength=3).long()


def kind_weights(
    frames: Tensor,  # [3] frames of each kind in the dataset
    demonstration_prob: float,
    success_rollout_prob: float,
) -> Tensor:  # [3] loss weight of a sample of each kind
    """Share in the recipe / share in the dataset, for the kinds the dataset has (the
    recipe's shares renormalised over them): the recipe's mix in expectation, weight 1 when
    the dataset already has it."""
    recipe = torch.tensor([demonstration_prob, (1 - demonstration_prob) * success_rollout_prob,
                           (1 - demonstration_prob) * (1 - success_rollout_prob)], dtype=torch.float64)
    present = frames > 0
    if not bool((recipe[present] > 0).any()):
        raise ValueError(f"the sampling probabilities give no weight to the kinds this dataset holds "
                         f"({', '.join(k for k, p in zip(KINDS, present.tolist()) if p)})")
    recipe = torch.where(present, recipe, 0.0)
    recipe = recipe / recipe.sum()
    dataset = frames.double() / frames.sum()
    return torch.where(present, recipe / dataset.clamp_min(1e-12), 0.0).float()
