"""The G policies at any size built without their weights: every parameter on the meta device,
so that a paper-size model can be counted, and its shapes checked, on a machine that could not
hold it.

    policy = build_without_weights(GaussianWamCosmosPolicy, GaussianWamCosmosConfig(...))

accelerate's ``init_empty_weights`` puts the parameters on the meta device while buffers and
other tensors stay on the CPU (FastWAM's schedulers compute statistics at construction, which a
meta tensor cannot give). The policy's device is ``meta``, so its own ``.to(device)`` calls keep
the parameters there.
"""

from __future__ import annotations

import contextlib
import copy

from torch import nn

from ..distillation.config import DistillationConfig
from .tiny_wan import tiny_wan_components


def build_without_weights(policy_class: type[nn.Module], config: DistillationConfig) -> nn.Module:
    """``policy_class(config)`` with its parameters on the meta device and no weights read:
    not the base's (``base_weights``), nor the frozen components' from the Hub. Cosmos Policy
    builds its VAE and text encoder at first use, so they are not built; FastWAM builds its
    frozen Wan2.2 VAE and UMT5 encoder with the policy, and gets the tiny preset's (the same
    latent shape), so the counts are of the parts a training run trains and saves."""
    from accelerate import init_empty_weights
    from lerobot.policies.fastwam.configuration_fastwam import FastWAMConfig

    config = copy.deepcopy(config)
    config.device, config.base_weights = "meta", None
    frozen_parts = tiny_wan_components() if isinstance(config, FastWAMConfig) else contextlib.nullcontext()
    with init_empty_weights(), frozen_parts:
        return policy_class(config)
