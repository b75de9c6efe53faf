"""Configuration of GaussianWAM on Cosmos Policy (Cosmos+G)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig

from ...config_errors import reported_config_errors
from ...distillation.config import DistillationConfig
from ...gaussian_field.layout import TokenLayout
from ..cosmos_policy.configuration_cosmos_policy import CosmosConfig


def cosmos_layout(cameras: Sequence[str], view_tokens: tuple[int, int] = (14, 14)) -> TokenLayout:
    """Cosmos Policy's current-observation tokens: one latent frame a view, the wrist
    camera's (latent frame 2) then the agentview's (3); 14 x 14 tokens each at 224 px."""
    if len(cameras) != 2:
        raise ValueError(f"the cosmos layout has two views (wrist, agentview), got {list(cameras)}")
    return TokenLayout("cosmos", ((0,), (1,)), tuple(view_tokens), tuple(cameras))


@PreTrainedConfig.register_subclass("gaussianwam_cosmos")
@dataclass
class GaussianWamCosmosConfig(CosmosConfig, DistillationConfig):
    """Cosmos Policy trained with Gaussian distillation: every field of
    ``CosmosConfig``, the distillation settings of ``DistillationConfig``
    (``distill_layer`` counts the DiT's blocks, 28 in the full preset; the heads read
    the clean current-observation latent frames, wrist then agentview). It trains with
    Cosmos Policy's augmentation (``image_augmentation``) like the plain policy: the
    targets move with each sample's crop and rotation (``distillation.image_warp``).
    """

    base_name = "Cosmos Policy"
    distill_site = "DiT block"

    def __post_init__(self) -> None:
        super().__post_init__()
        with reported_config_errors():
            self.check_distillation_settings()

    @property
    def num_distill_layers(self) -> int:
        return int(self.dit_config["num_layers"])

    @property
    def token_layout(self) -> TokenLayout:
        return cosmos_layout(self.cameras, self.token_grid)

    @property
    def base_description(self) -> str:
        return f"Cosmos Policy (`{self.preset}` preset)"

    def plain_config(self) -> CosmosConfig:
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(CosmosConfig) if f.init}
        return CosmosConfig(**values)

    def plain_loading_note(self) -> str:
        return (
            "`cosmos_policy` is a policy type of the lerobot-gaussianwam plugin: install the plugin "
            "(`pip install lerobot_policy_gaussianwam`), then `lerobot-eval --policy.path=...` loads it."
        )
