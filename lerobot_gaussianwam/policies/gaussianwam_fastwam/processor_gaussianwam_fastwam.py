"""Processors of GaussianWAM on FastWAM: FastWAM's own (the targets are batch
keys under ``observation.gaussian.*``, which LeRobot's pipeline passes through)."""

from __future__ import annotations

import torch
from lerobot.policies.fastwam.processor_fastwam import make_fastwam_pre_post_processors

from .configuration_gaussianwam_fastwam import GaussianWamFastWamConfig


def make_gaussianwam_fastwam_pre_post_processors(
    config: GaussianWamFastWamConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
):
    return make_fastwam_pre_post_processors(config, dataset_stats)
