"""Processors of GaussianWAM on Cosmos Policy: Cosmos Policy's own, with the
``gaussianwam_targets`` step in the preprocessor when the policy trains from a Gaussian cache."""

from __future__ import annotations

import torch

from ...distillation.processor import add_targets_step
from ..cosmos_policy.processor_cosmos_policy import make_cosmos_policy_pre_post_processors
from .configuration_gaussianwam_cosmos import GaussianWamCosmosConfig


def make_gaussianwam_cosmos_pre_post_processors(
    config: GaussianWamCosmosConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
    dataset_meta=None,
):
    """The base's processors, and the targets step (for ``dataset_meta``, lerobot's dataset
    metadata when its factory passes it, else the dataset ``make_policy`` was given)."""
    preprocessor, postprocessor = make_cosmos_policy_pre_post_processors(config, dataset_stats, dataset_meta)
    return add_targets_step(config, preprocessor, dataset_meta), postprocessor
