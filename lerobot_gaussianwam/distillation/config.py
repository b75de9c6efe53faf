"""The settings every GaussianWAM policy shares, and what a base must say about itself.

A base's config is its LeRobot config plus this mixin:

    @PreTrainedConfig.register_subclass("gaussianwam_<base>")
    @dataclass
    class GaussianWamBaseConfig(BaseConfig, DistillationConfig):
        def __post_init__(self):
            super().__post_init__()
            self.check_distillation_settings()
        ...  # num_distill_layers, token_layout, plain_config

The fields below are flat (``--policy.lambda_sem=...``), the paper's values are
their defaults, and this is the only place they are defined.
"""

from __future__ import annotations

from abc import abstractmethod
from dataclasses import dataclass
from typing import ClassVar

from ..config_errors import check_number
from ..gaussian_field.layout import TokenLayout
from .losses import DistillationWeights
from .targets import check_distill_mode, target_keys


@dataclass
class DistillationConfig:
    """Gaussian distillation settings of a policy config.

    Args:
        lambda_g: weight of L_G beside the base policy's own loss.
        lambda_sem, lambda_depth, lambda_alpha: weights of the three terms inside
            L_G (the paper's 0.01, 0.01, 0.005).
        use_semantic_loss, use_depth_loss, use_alpha_loss: the paper's ablation
            switches (w/o semantic / depth / alpha). With all three off (or
            ``lambda_g=0``) nothing of the distillation is built: the policy is the
            base policy, parameter for parameter and random draw for random draw.
        distill_layer: 1-based index of the base's layer whose output is distilled;
            None means the last one.
        distill_mode: ``gaussian`` (targets rendered from the fitted Gaussian field,
            ``observation.gaussian.*``) or ``direct_2d`` (the "Direct CLIP + VGGT"
            baseline: the teachers' raw maps on the token grid, ``observation.teacher2d.*``;
            no coverage map, so no alpha term; the cache must be made with
            ``--direct_2d=true``).
        head_hidden_dim: hidden width of the distillation MLP heads; 0 for linear heads.
        target_feature_dim: channels of the semantic targets (64 in the paper).
        gaussian_cache: directory of the precomputed targets; None means
            ``<dataset root>/gaussian_cache`` when it exists. Used when the
            preprocessor is made for training; the trained policy never needs it.
        base_weights: a plain base checkpoint (Hub id or directory with
            model.safetensors) whose weights a new policy starts from, tensors of
            another shape and the heads left as initialised (logged). Loading a trained
            checkpoint never reads it.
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
    base_weights: str | None = None

    # What a base says about itself, for messages and the model card.
    base_name: ClassVar[str] = "the base policy"  # e.g. "FastWAM"
    distill_site: ClassVar[str] = "layer"  # what distill_layer counts, e.g. "video-expert layer"

    @property
    @abstractmethod
    def num_distill_layers(self) -> int:
        """How many layers ``distill_layer`` can choose from."""

    @property
    @abstractmethod
    def token_layout(self) -> TokenLayout:
        """Where the views land on the base's current-observation token grid, in the
        order the base tiles its cameras (``TokenLayout.cameras``)."""

    @abstractmethod
    def plain_config(self):
        """The plain base policy's config with this one's base settings (what export writes)."""

    @property
    def base_description(self) -> str:
        """The base as the model card names it (e.g. with its size preset)."""
        return self.base_name

    def plain_loading_note(self) -> str:
        """Anything a user must know to load the exported plain policy (markdown, may be empty)."""
        return ""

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
    def distillation_enabled(self) -> bool:
        """Whether any part of L_G is trained (otherwise the heads are not even built)."""
        return self.distillation_weights.any_enabled and self.lambda_g > 0

    @property
    def distill_layer_index(self) -> int:  # 0-based
        return (self.distill_layer or self.num_distill_layers) - 1

    @property
    def target_keys(self) -> dict[str, str]:
        return target_keys(self.distill_mode)

    def check_distillation_settings(self) -> None:
        """Refuse settings that cannot train; call at the end of the config's ``__post_init__``
        (and again whenever the cameras change)."""
        check_distill_mode(self.distill_mode)
        for name in ("lambda_g", "lambda_sem", "lambda_depth", "lambda_alpha"):
            check_number(name, getattr(self, name), low=0)
        check_number("target_feature_dim", self.target_feature_dim, low=1, integer=True)
        check_number("head_hidden_dim", self.head_hidden_dim, low=0, integer=True)
        layers = self.num_distill_layers
        if self.distill_layer is not None and not 1 <= self.distill_layer <= layers:
            raise ValueError(
                f"distill_layer must be in 1..{layers} (the {self.distill_site}s), got {self.distill_layer}"
            )
        if self.distillation_enabled:
            self.token_layout  # noqa: B018  (builds the layout: an image size that does not split is refused here)


def configured_for_dataset(config: DistillationConfig, meta) -> DistillationConfig:
    """A copy of ``config`` with the dataset's features applied as ``make_policy`` applies
    them before it builds a policy, so that its cameras (and so its token layout) are
    the ones the policy will train with."""
    import copy

    from lerobot.configs import FeatureType
    from lerobot.utils.feature_utils import dataset_to_policy_features

    config = copy.deepcopy(config)
    features = dataset_to_policy_features(meta.features)
    config.output_features = {key: ft for key, ft in features.items() if ft.type is FeatureType.ACTION}
    if not config.input_features:
        config.input_features = {key: ft for key, ft in features.items() if key not in config.output_features}
    set_dataset_feature_metadata = getattr(config, "set_dataset_feature_metadata", None)
    if callable(set_dataset_feature_metadata):
        set_dataset_feature_metadata(meta.features)
    return config
