"""Processors of GaussianWAM on FastWAM: FastWAM's own, with the ``gaussianwam_targets``
step in the preprocessor when the policy trains from a Gaussian cache."""

from __future__ import annotations

import torch
from lerobot.policies.fastwam.processor_fastwam import make_fastwam_pre_post_processors

from ...distillation.processor import add_targets_step
from .configuration_gaussianwam_fastwam import GaussianWamFastWamConfig


def make_gaussianwam_fastwam_pre_post_processors(
    config: GaussianWamFastWamConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
    dataset_meta=None,
):
    """The base's processors, and the targets step (for ``dataset_meta``, lerobot's dataset
    metadata when its factory passes it, else the dataset ``make_policy`` was given)."""
    preprocessor, postprocessor = make_fastwam_pre_post_processors(config, dataset_stats)
    return add_targets_step(config, preprocessor, dataset_meta), postprocessor
