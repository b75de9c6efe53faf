"""GaussianWAM on Cosmos Policy: the distillation heads read a DiT block's tokens of the
clean current-observation latent frames (wrist, agentview) during training; inference
is Cosmos Policy's own sampler. The training images are augmented as Cosmos Policy's
are, and the targets move with them."""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from ...image_frame import CAMERA, CHANNELS_LAST
from ...distillation.policy import GaussianDistillationPolicy
from ..cosmos_policy import latent_layout
from ..cosmos_policy.images import AUGMENTATION_DRAWS
from ..cosmos_policy.modeling_cosmos_policy import CosmosPolicy
from .configuration_gaussianwam_cosmos import GaussianWamCosmosConfig


class GaussianWamCosmosPolicy(GaussianDistillationPolicy, CosmosPolicy):
    """Cosmos Policy plus lambda_g * L_G on the output of a DiT block.

    The heads live in ``self.distill_heads`` beside ``self.transformer`` (only when
    distillation is on); the exported inference checkpoint drops them. The diffusion
    loss gives the current-observation tokens no gradient (their frames are clean
    conditioning); only L_G acts on them, through the blocks up to the chosen one.
    """

    config_class = GaussianWamCosmosConfig
    name = "gaussianwam_cosmos"

    @property
    def distill_token_dim(self) -> int:
        return int(self.config.dit_config["num_attention_heads"] * self.config.dit_config["attention_head_dim"])

    def distill_layer_module(self, index: int) -> nn.Module:
        return self.transformer.transformer_blocks[index]

    def distill_hidden_tokens(self, output: Any) -> Tensor:  # [B, 9 * h * w, D], tokens in (frame, row, column) order
        return output

    def current_observation_start(self) -> int:
        rows, columns = self.config.token_grid
        return latent_layout.WRIST * rows * columns  # 392 at 224 px: frames 2 (wrist) and 3 (agentview)

    def training_image_warps(self, batch: dict[str, Any]) -> tuple[dict[str, Any], list[Tensor] | None]:
        """Each sample's crop and rotation (both views alike), seen on the token grid that
        ``current_observation_tokens`` mirrors back onto the dataset's images."""
        batch = self.with_augmentation_draws(batch)
        draws = batch.get(AUGMENTATION_DRAWS)
        if draws is None:
            return batch, None
        stages = draws.warp_stages(self.augmentation, self.config.image_size)  # each [B, 2, 3], on the network's input
        if self.config.input_flips != CAMERA:  # seen from the dataset's images: flipped in, and back
            flips = self.config.input_flips.warp(len(draws))
            stages = [flips, *stages, flips]
        views = self.config.token_layout.num_views
        return batch, [stage[:, None].expand(-1, views, 2, 3) for stage in stages]

    def distill_view_images(self, batch: dict[str, Any]) -> Tensor:  # [B, 2, 3, S, S] in [0, 1]
        images = self.camera_images(batch, step=None, training=self.training)  # latent frame -> [B, 3, S, S] in [-1, 1]
        views = torch.stack([images[latent_layout.WRIST], images[latent_layout.AGENTVIEW]], dim=1)
        return self.config.input_flips.apply(views).add(1.0).div(2.0)  # back to the dataset's images' frame

    def current_observation_tokens(self, tokens: Tensor) -> Tensor:  # [B, S, D] -> [B, 2, h, w, D]
        """The DiT sees each view flipped by ``input_flips`` (mirrored with ``flip_images``); its
        token grid goes back to the dataset's images' frame, which the cached targets are in."""
        grid = super().current_observation_tokens(tokens)  # [B, 2, h, w, D]
        return self.config.input_flips.apply(grid, CHANNELS_LAST)
