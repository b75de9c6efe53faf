"""Demonstrations and policy rollouts in Cosmos Policy's training data.

The original's LIBERO recipe trains on demonstrations and on rollouts of a policy, each
rollout a success or a failure. Here that is two per-frame columns of a LeRobotDataset,
constant over an episode (a converted or recorded dataset writes them; a dataset without
them is all demonstrations):

- ``episode.rollout``: 1 for a policy rollout, 0 for a demonstration;
- ``episode.success``: 1 when the episode succeeded, 0 when it failed.

A failed episode's value target is -1 at every frame (its reward is 0), a rollout's or a
recording's that missed its goal alike. Only rollouts are world-model or value samples. The
original draws half its samples from demonstrations and half from rollouts, half of those
successes (``demonstration_sampling_prob``, ``success_rollout_sampling_prob``); lerobot-train
samples frames uniformly, so each group's loss is weighted by its share in the recipe over its
share of the dataset's frames, which gives the recipe's mix in expectation.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ...sim.libero_format import ROLLOUT_KEY, SUCCESS_KEY

KINDS = ("demonstration", "failed_demonstration", "success_rollout", "failure_rollout")
DEMONSTRATION, FAILED_DEMONSTRATION, SUCCESS_ROLLOUT, FAILURE_ROLLOUT = range(4)
FAILED = (FAILED_DEMONSTRATION, FAILURE_ROLLOUT)
UNKNOWN = -1  # an episode whose data file was not there to read
SAMPLE_KIND_KEY = "sample_kind"  # [B] long: each training sample's kind (the cosmos_value step adds it)
SAMPLE_WEIGHT_KEY = "sample_weight"  # [B]: its loss weight, for the recipe's mix
# A group's weight above this means a few frames carry a large share of the loss.
LARGE_WEIGHT = 10.0


def kinds_of(rollout: Tensor, success: Tensor) -> Tensor:  # [N], [N] -> [N] long, one of KINDS
    rollout, success = rollout.reshape(-1) > 0.5, success.reshape(-1) > 0.5
    return (2 * rollout.long() + (~success).long()).long()


def episode_kinds(dataset_meta) -> Tensor:  # [E] long: the kind of each episode index (UNKNOWN: not read)
    """Each episode's kind, from the two columns of the dataset's data files (read alone:
    lerobot keeps no per-episode copy of a column); all demonstrations without them."""
    import pyarrow.parquet as pq

    episodes = torch.as_tensor(list(dataset_meta.episodes["episode_index"]))
    present = [key for key in (ROLLOUT_KEY, SUCCESS_KEY) if key in dataset_meta.features]
    if not present:
        return torch.full((int(episodes.max()) + 1,), DEMONSTRATION, dtype=torch.long)
    if len(present) == 1:
        missing = ({ROLLOUT_KEY, SUCCESS_KEY} - set(present)).pop()
        raise ValueError(f"the dataset has {present[0]!r} but not {missing!r}: the two flags go together")
    kinds = torch.full((int(episodes.max()) + 1,), UNKNOWN, dtype=torch.long)
    for path in sorted((Path(dataset_meta.root) / "data").glob("*/*.parquet")):
        table = pq.read_table(path, columns=["episode_index", ROLLOUT_KEY, SUCCESS_KEY])
        index = torch.as_tensor(table.column("episode_index").to_numpy())
        flags = [
            torch.as_tensor(np.stack(table.column(key).to_numpy(zero_copy_only=False)))
            for key in (ROLLOUT_KEY, SUCCESS_KEY)
        ]
        frame_kinds = kinds_of(*flags)
        for episode in torch.unique(index).tolist():
            values = torch.unique(frame_kinds[index == episode])
            if len(values) != 1:
                raise ValueError(
                    f"episode {episode} of {dataset_meta.root} changes its {ROLLOUT_KEY!r} or "
                    f"{SUCCESS_KEY!r} between frames: they are per-episode flags"
                )
            kinds[episode] = values[0]
    return kinds


def kind_frames(dataset_meta, kinds: Tensor) -> Tensor:  # [4] frames of each kind, over the episodes read
    lengths = torch.as_tensor(list(dataset_meta.episodes["length"]), dtype=torch.double)
    episode_kind = kinds[torch.as_tensor(list(dataset_meta.episodes["episode_index"]))]
    known = episode_kind != UNKNOWN
    return torch.bincount(episode_kind[known], weights=lengths[known], minlength=len(KINDS)).long()


def kind_weights(
    frames: Tensor,  # [4] frames of each kind in the dataset
    demonstration_prob: float,
    success_rollout_prob: float,
) -> Tensor:  # [4] loss weight of a sample of each kind
    """Share in the recipe / share in the dataset, per group (demonstrations, failed ones
    included; successful rollouts; failed rollouts), for the groups the dataset has (the
    recipe's shares renormalised over them): the recipe's mix in expectation, weight 1 when
    the dataset already has it."""
    groups = torch.stack(
        [frames[DEMONSTRATION] + frames[FAILED_DEMONSTRATION], frames[SUCCESS_ROLLOUT], frames[FAILURE_ROLLOUT]]
    ).double()
    recipe = torch.tensor(
        [
            demonstration_prob,
            (1 - demonstration_prob) * success_rollout_prob,
            (1 - demonstration_prob) * (1 - success_rollout_prob),
        ],
        dtype=torch.float64,
    )
    present = groups > 0
    names = ("demonstrations", "successful rollouts", "failed rollouts")
    if not bool((recipe[present] > 0).any()):
        raise ValueError(
            f"the sampling probabilities give no weight to what this dataset holds "
            f"({', '.join(n for n, p in zip(names, present.tolist()) if p)})"
        )
    recipe = torch.where(present, recipe, 0.0)
    recipe = recipe / recipe.sum()
    weights = torch.where(present, recipe / (groups / groups.sum()).clamp_min(1e-12), 0.0).float()
    if float(weights.max()) > LARGE_WEIGHT:
        group = int(weights.argmax())
        logging.warning(
            f"Cosmos Policy's mix weights the {names[group]} ({int(groups[group])} of "
            f"{int(groups.sum())} frames) by {float(weights[group]):.1f}: a few frames carry "
            f"{float(recipe[group]):.0%} of the loss; set --policy.demonstration_sampling_prob / "
            "--policy.success_rollout_sampling_prob to change the mix"
        )
    return weights[[0, 0, 1, 2]]
