"""Configuration of GaussianWAM on lerobot's FastWAM."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from lerobot.configs import PreTrainedConfig
from lerobot.policies.fastwam.configuration_fastwam import (
    FastWAMConfig,
    default_action_dit_config,
    default_video_dit_config,
)

from ...config_errors import reported_config_errors
from ...distillation.config import DistillationConfig
from ...lerobot_internals import take_fastwam_auto_base
from ...gaussian_field.layout import TokenLayout, tiled_layout
from ..tiny_wan import TINY_ACTION_DIT, TINY_TOKENIZER_LEN, TINY_VIDEO_DIT

PRESETS = ("full", "small", "tiny")
# Presets built offline from the seeded small Wan components (``tiny_wan_components``).
OFFLINE_PRESETS = ("small", "tiny")
# The small preset's experts, on the tiny preset's components: 6 layers, 4 heads of 64 (the two
# experts attend jointly, so they share the heads), the video expert 256 wide, the action expert 128.
SMALL_VIDEO_DIT = {
    "hidden_dim": 256,
    "ffn_dim": 1024,
    "freq_dim": 64,
    "num_heads": 4,
    "attn_head_dim": 64,
    "num_layers": 6,
}
SMALL_ACTION_DIT = {
    "hidden_dim": 128,
    "ffn_dim": 512,
    "freq_dim": 64,
    "num_heads": 4,
    "attn_head_dim": 64,
    "num_layers": 6,
}
# One video token per 32 x 32 pixels: the Wan2.2 VAE's 16x downsampling, then the DiT's 2 x 2 patches.
FASTWAM_TOKEN_STRIDE = 32


def fastwam_layout(
    cameras: Sequence[str] = ("observation.images.image",), image_size: tuple[int, int] = (224, 448)
) -> TokenLayout:
    """FastWAM's current-observation tokens: the cameras, in sorted key order (as FastWAM
    stacks them), side by side in one ``image_size`` image, one token frame; 7 x 14 tokens
    (7 x 7 a view) for two cameras at the default 224 x 448."""
    return tiled_layout("fastwam", sorted(cameras), image_size, FASTWAM_TOKEN_STRIDE)


def offline_preset_fields(action_dim: int, preset: str = "tiny") -> dict[str, Any]:
    """The FastWAMConfig fields an offline preset sets (``tiny``, or ``small``: the same
    components with larger experts); any FastWAM config with them is that size."""
    video, action = (SMALL_VIDEO_DIT, SMALL_ACTION_DIT) if preset == "small" else ({}, {})
    return {
        "video_dit_config": {**default_video_dit_config(action_dim), **TINY_VIDEO_DIT, **video},
        "action_dit_config": {**default_action_dit_config(action_dim), **TINY_ACTION_DIT, **action},
        "base_model_id": None,  # no fastwam_base weights for this size
        "torch_dtype": "float32",
        "tokenizer_max_len": TINY_TOKENIZER_LEN,
        "context_len": TINY_TOKENIZER_LEN,
    }


def video_expert_layers(preset: str) -> int:
    """How many layers the video expert of a preset has (the last is the one distilled by default)."""
    fields = offline_preset_fields(action_dim=7, preset=preset) if preset in OFFLINE_PRESETS else {}
    return int(fields.get("video_dit_config", default_video_dit_config(7))["num_layers"])


@PreTrainedConfig.register_subclass("gaussianwam_fastwam")
@dataclass
class GaussianWamFastWamConfig(FastWAMConfig, DistillationConfig):
    """FastWAM trained with Gaussian distillation: every field of ``FastWAMConfig``,
    the distillation settings of ``DistillationConfig`` (``lambda_*``, ``use_*_loss``,
    ``distill_layer`` counting the video expert's layers, ``distill_mode``,
    ``head_hidden_dim``, ``target_feature_dim``, ``gaussian_cache``), and:

    Args:
        preset: ``full`` (paper size, Wan2.2 components from the Hub), ``tiny``
            (a real FastWAM at small size built offline from seeded components,
            for tests, demos and CPU experiments; it fixes the expert sizes) or
            ``small`` (the same components, experts of 6 layers: a study on one GPU).
        base_weights: (of ``DistillationConfig``) by default, with distillation on,
            FastWAM's own ``base_model_id`` when the architecture matches it (plain
            FastWAM starts from it too, by making it the pretrained checkpoint, which
            would give training the base's processors, without the targets step).
    """

    preset: str = "full"

    base_name = "FastWAM"
    distill_site = "video-expert layer"

    def __post_init__(self) -> None:
        with reported_config_errors():
            if self.preset not in PRESETS:
                raise ValueError(f"unknown preset {self.preset!r}; expected one of {list(PRESETS)}")
            if self.preset in OFFLINE_PRESETS:
                self._apply_offline_preset()
            super().__post_init__()
            if self.distillation_enabled:
                self.base_weights = take_fastwam_auto_base(self) or self.base_weights
            self.check_distillation_settings()

    def _apply_offline_preset(self) -> None:
        for name, value in offline_preset_fields(self.action_dim, self.preset).items():
            setattr(self, name, value)

    def set_dataset_feature_metadata(self, dataset_features: dict[str, Any]) -> None:
        with reported_config_errors():
            super().set_dataset_feature_metadata(dataset_features)
            self.check_distillation_settings()  # the cameras changed: the image must still split into their tokens

    @property
    def num_distill_layers(self) -> int:
        return int(self.video_dit_config["num_layers"])

    @property
    def token_layout(self) -> TokenLayout:
        return fastwam_layout(list(self.image_features), tuple(self.image_size))

    @property
    def base_description(self) -> str:
        return f"FastWAM (`{self.preset}` preset)"

    def plain_config(self) -> FastWAMConfig:
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(FastWAMConfig) if f.init}
        values["pretrained_path"] = None  # FastWAM sets its own from base_model_id
        return FastWAMConfig(**values)

    def plain_loading_note(self) -> str:
        if self.preset not in OFFLINE_PRESETS:
            return ""
        return (
            f"{self.preset.capitalize()} preset: build it inside `lerobot_gaussianwam.policies.tiny_wan.tiny_wan_components()`, "
            "which supplies the seeded small Wan components FastWAM would otherwise download:\n\n"
            "```python\nwith tiny_wan_components():\n    policy = FastWAMPolicy.from_pretrained(path)\n```"
        )
