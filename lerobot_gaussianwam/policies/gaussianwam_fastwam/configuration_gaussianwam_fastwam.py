"""Configuration of GaussianWAM on lerobot's FastWAM."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig
from lerobot.policies.fastwam.configuration_fastwam import (
    FastWAMConfig,
    default_action_dit_config,
    default_video_dit_config,
)

from ...distillation import DistillationWeights, target_keys
from ...teacher.layout import TokenLayout, fastwam_layout
from ..tiny_wan import TINY_ACTION_DIT, TINY_TOKENIZER_LEN, TINY_VIDEO_DIT

PRESETS = ("full", "tiny")
DISTILL_MODES = ("gaussian", "direct_2d")


@PreTrainedConfig.register_subclass("gaussianwam_fastwam")
@dataclass
class GaussianWamFastWamConfig(FastWAMConfig):
    """FastWAM trained with Gaussian distillation (everything of ``FastWAMConfig``, plus):

    Args:
        lambda_g: weight of L_G beside FastWAM's own loss.
        lambda_sem, lambda_depth, lambda_alpha: weights of the three distillation
            terms inside L_G (the paper's 0.01, 0.01, 0.005).
        use_semantic_loss, use_depth_loss, use_alpha_loss: the paper's ablation
            switches (w/o semantic / depth / alpha).
        distill_layer: 1-based index of the video-expert layer whose output is
            distilled; None means the last one (30 of 30 at full size).
        distill_mode: ``gaussian`` (targets rendered from the fitted Gaussian
            field, ``observation.gaussian.*``) or ``direct_2d`` (the "Direct CLIP +
            VGGT" baseline: the teachers' raw maps resized to the token grid,
            ``observation.teacher2d.*``; it has no coverage map, so no alpha term).
        head_hidden_dim: hidden width of the distillation MLP heads; 0 for linear heads.
        target_feature_dim: channels of the semantic targets (64 in the paper).
        gaussian_cache: directory of the precomputed targets (default: inside the dataset root).
        preset: ``full`` (paper size, Wan2.2 components from the Hub) or ``tiny``
            (a real FastWAM at small size built offline from seeded components,
            for tests, demos and CPU experiments; it fixes the expert sizes).
    """

    lambda_g: float = 1.0
    lambda_sem: float = 0.01
    lambda_depth: float = 0.01
    lambda_alpha: float = 0.005
    use_semantic_loss: bool = True
    use_depth_loss: bool = True
    use_alpha_loss: bool = True
    distill_layer: int | None = None
    distill_mode: str = "gaussian"
    head_hidden_dim: int = 256
    target_feature_dim: int = 64
    gaussian_cache: str | None = None
    preset: str = "full"

    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            raise ValueError(f"unknown preset {self.preset!r}; expected one of {list(PRESETS)}")
        if self.distill_mode not in DISTILL_MODES:
            raise ValueError(f"unknown distill_mode {self.distill_mode!r}; expected one of {list(DISTILL_MODES)}")
        if self.preset == "tiny":
            self._apply_tiny_preset()
        super().__post_init__()
        num_layers = int(self.video_dit_config["num_layers"])
        if self.distill_layer is not None and not 1 <= self.distill_layer <= num_layers:
            raise ValueError(f"distill_layer must be in 1..{num_layers} (the video expert's layers), got {self.distill_layer}")

    def _apply_tiny_preset(self) -> None:
        self.video_dit_config = {**default_video_dit_config(self.action_dim), **TINY_VIDEO_DIT}
        self.action_dit_config = {**default_action_dit_config(self.action_dim), **TINY_ACTION_DIT}
        self.base_model_id = None  # no fastwam_base weights for this size
        self.torch_dtype = "float32"
        self.tokenizer_max_len = TINY_TOKENIZER_LEN
        self.context_len = TINY_TOKENIZER_LEN

    @property
    def distill_layer_index(self) -> int:  # 0-based
        return (self.distill_layer or int(self.video_dit_config["num_layers"])) - 1

    @property
    def distillation_weights(self) -> DistillationWeights:
        return DistillationWeights(
            lambda_sem=self.lambda_sem,
            lambda_depth=self.lambda_depth,
            lambda_alpha=self.lambda_alpha,
            use_semantic=self.use_semantic_loss,
            use_depth=self.use_depth_loss,
            use_alpha=self.use_alpha_loss and self.distill_mode == "gaussian",
        )

    @property
    def target_keys(self) -> dict[str, str]:
        return target_keys(self.distill_mode)

    @property
    def token_layout(self) -> TokenLayout:
        """The cameras side by side, one token per 32 x 32 pixels of the concatenated image."""
        return fastwam_layout(num_views=max(len(self.image_features), 1), image_size=tuple(self.image_size))
