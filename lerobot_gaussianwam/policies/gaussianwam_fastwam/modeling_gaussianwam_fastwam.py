"""GaussianWAM on lerobot's FastWAM: the distillation heads read the video expert's
current-observation tokens during training; inference is FastWAM's own path."""

from __future__ import annotations

import contextlib
import contextvars
import logging
from pathlib import Path
from typing import Any

from safetensors.torch import load_file
from torch import Tensor, nn

from lerobot.policies.fastwam.modeling_fastwam import FastWAMPolicy

from ...distillation.policy import GaussianDistillationPolicy
from ..tiny_wan import tiny_wan_components
from .configuration_gaussianwam_fastwam import GaussianWamFastWamConfig

# Set while a trained checkpoint is loaded: its own weights replace the base's, which are then not fetched.
_LOADING_CHECKPOINT = contextvars.ContextVar("gaussianwam_fastwam_loading_checkpoint", default=False)


def base_weights_file(source: str) -> Path:
    """model.safetensors of a checkpoint directory or Hub repository."""
    if Path(source).is_dir():
        return Path(source) / "model.safetensors"
    from huggingface_hub import hf_hub_download

    return Path(hf_hub_download(repo_id=source, filename="model.safetensors"))


def load_matching_weights(module: nn.Module, weights: Path) -> list[str]:
    """Copy in every tensor of ``weights`` that ``module`` has at the same shape; the
    names of the rest (another embodiment's action layers, say) are returned and logged."""
    own = module.state_dict()
    state = load_file(weights)
    matching = {k: v for k, v in state.items() if k in own and tuple(own[k].shape) == tuple(v.shape)}
    module.load_state_dict(matching, strict=False)
    skipped = sorted(set(state) - set(matching))
    if skipped:
        logging.warning("base weights %s: %d tensors of another name or shape left out: %s", weights, len(skipped), skipped)
    return skipped


class GaussianWamFastWamPolicy(GaussianDistillationPolicy, FastWAMPolicy):
    """FastWAM plus lambda_g * L_G on the output of a video-expert layer.

    The heads live in ``self.distill_heads`` beside ``self.model`` (only when
    distillation is on); the exported inference checkpoint drops them.
    ``select_action`` and ``predict_action_chunk`` are FastWAM's, untouched.
    """

    config_class = GaussianWamFastWamConfig
    name = "gaussianwam_fastwam"

    def __init__(self, config: GaussianWamFastWamConfig, dataset_stats: dict[str, dict[str, Tensor]] | None = None, **kwargs: Any):
        super().__init__(config, dataset_stats, **kwargs)
        if config.base_weights and not _LOADING_CHECKPOINT.get():
            load_matching_weights(self, base_weights_file(config.base_weights))

    @classmethod
    def from_pretrained(cls, *args: Any, **kwargs: Any):
        token = _LOADING_CHECKPOINT.set(True)
        try:
            return super().from_pretrained(*args, **kwargs)
        finally:
            _LOADING_CHECKPOINT.reset(token)

    @property
    def distill_token_dim(self) -> int:
        return int(self.config.video_dit_config["hidden_dim"])

    def distill_layer_module(self, index: int) -> nn.Module:
        return self.model.mot.layers[index]  # a MoTLayer: its output is {"video": ..., "action": ...}

    def distill_hidden_tokens(self, output: Any) -> Tensor:  # [B, S_video, D]
        return output["video"]

    def current_observation_start(self) -> int:
        return 0  # the first latent frame is the clean current observation

    def _build_core_model(self, config: GaussianWamFastWamConfig):
        builder = tiny_wan_components() if config.preset == "tiny" else contextlib.nullcontext()
        with builder:
            return super()._build_core_model(config)
