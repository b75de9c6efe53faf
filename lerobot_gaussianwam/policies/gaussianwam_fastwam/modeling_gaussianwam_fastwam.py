"""GaussianWAM on lerobot's FastWAM: the distillation heads read the video expert's
current-observation tokens during training; inference is FastWAM's own path."""

from __future__ import annotations

import contextlib
from typing import Any

import torch
from torch import Tensor, nn

from lerobot.policies.fastwam.modeling_fastwam import FastWAMPolicy
from lerobot.utils.constants import OBS_STATE

from ...distillation.policy import GaussianDistillationPolicy
from ...lerobot_internals import fastwam_training_video
from ..tiny_wan import tiny_wan_components
from .configuration_gaussianwam_fastwam import OFFLINE_PRESETS, GaussianWamFastWamConfig


class GaussianWamFastWamPolicy(GaussianDistillationPolicy, FastWAMPolicy):
    """FastWAM plus lambda_g * L_G on the output of a video-expert layer.

    The heads live in ``self.distill_heads`` beside ``self.model`` (only when
    distillation is on); the exported inference checkpoint drops them.
    ``select_action`` and ``predict_action_chunk`` are FastWAM's, except that a policy without
    proprio (``proprio_dim=None``) acts without the observation's state.
    """

    config_class = GaussianWamFastWamConfig
    name = "gaussianwam_fastwam"

    @property
    def distill_token_dim(self) -> int:
        return int(self.config.video_dit_config["hidden_dim"])

    def distill_layer_module(self, index: int) -> nn.Module:
        return self.model.mot.layers[index]  # a MoTLayer: its output is {"video": ..., "action": ...}

    def distill_hidden_tokens(self, output: Any) -> Tensor:  # [B, S_video, D]
        return output["video"]

    def current_observation_start(self) -> int:
        return 0  # the first latent frame is the clean current observation

    def distill_view_images(self, batch: dict[str, Any]) -> Tensor:  # [B, V, 3, H, W / V] in [0, 1]
        """The current frame of the video FastWAM builds from the cameras (sorted, side by side,
        as the layout has them; the dataset's images untransformed), cut back into its views."""
        video = fastwam_training_video(batch, self.config)  # [B, 3, T, H, W]
        return torch.stack(video[:, :, 0].chunk(self.config.token_layout.num_views, dim=-1), dim=1)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:  # [B, T_action, A]
        # FastWAM trains without the state when proprio_dim is None but hands any state the
        # observation carries (every LIBERO one does) to infer_action, which refuses it.
        if self.config.proprio_dim is None:
            batch = {key: value for key, value in batch.items() if key != OBS_STATE}
        return super().predict_action_chunk(batch, **kwargs)

    def _build_core_model(self, config: GaussianWamFastWamConfig):
        # FastWAMPolicy's private builder of its Wan model (listed in lerobot_internals): the
        # one place its components are made, which no public hook reaches.
        builder = tiny_wan_components() if config.preset in OFFLINE_PRESETS else contextlib.nullcontext()
        with builder:
            return super()._build_core_model(config)
