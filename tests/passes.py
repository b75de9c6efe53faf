"""The preprocessing pass as the tests run it: on the tabletop, small and fast."""

from __future__ import annotations

from pathlib import Path

from lerobot_gaussianwam.gaussian_field.config import FitOptimConfig, FitConfig
from lerobot_gaussianwam.policies.gaussianwam_fastwam.configuration_gaussianwam_fastwam import GaussianWamFastWamConfig
from lerobot_gaussianwam.precompute import DatasetArgs, PrecomputeConfig


def precompute_config(root: Path, output: Path, steps: int = 5, **kwargs) -> PrecomputeConfig:
    """The pass over the tabletop at ``root`` into ``output``: 5 fit steps, batches of 2, shards of 4."""
    kwargs.setdefault("policy", GaussianWamFastWamConfig(preset="tiny", device="cpu"))
    kwargs = {"batch_size": 2, "shard_size": 4} | kwargs
    return PrecomputeConfig(
        dataset=DatasetArgs(repo_id="local/tabletop", root=root),
        output_dir=output,
        fit=FitConfig(optim=FitOptimConfig(steps=steps)),
        **kwargs,
    )
