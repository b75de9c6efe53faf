"""The policy side of the core: heads on a base's hidden tokens and lambda_g * L_G.

A GaussianWAM policy is its base policy with this mixin in front:

    class GaussianWamBasePolicy(GaussianDistillationPolicy, BasePolicy):
        config_class = GaussianWamBaseConfig
        name = "gaussianwam_<base>"
        ...  # distill_token_dim, distill_layer_module, distill_hidden_tokens, current_observation_start

Training runs the base's own ``forward`` once, with a forward hook on the
chosen layer; the heads read that layer's current-observation tokens. The
targets are batch keys (put there by the ``gaussianwam_targets`` processor
step or by dataset columns). Inference (``select_action``,
``predict_action_chunk``) is the base's, untouched.
"""

from __future__ import annotations

from abc import abstractmethod
from typing import Any

from torch import Tensor, nn

from .base_weights import base_weights_file, is_loading_checkpoint, load_matching_weights, loading_checkpoint
from ..lerobot_internals import training_image_transforms
from .config import DistillationConfig
from .dataset_transforms import check_dataset_image_transforms
from .image_warp import warp_targets
from .losses import GaussianDistillationHeads, check_targets, distillation_losses, heads_seed
from .processor import check_checkpoint_step

HEADS_ATTRIBUTE = "distill_heads"  # its parameters are the ``distill_heads.*`` of model.safetensors


class GaussianDistillationPolicy:
    """Mixin of a base policy class (put it first among the bases)."""

    config: DistillationConfig

    def __init__(
        self, config: DistillationConfig, dataset_stats: dict[str, dict[str, Tensor]] | None = None, **kwargs: Any
    ):
        if config.distillation_enabled:  # before the base is built: a refused run wastes no time
            check_dataset_image_transforms(training_image_transforms())
        super().__init__(config, dataset_stats, **kwargs)
        # Built only when trained: with distillation off the policy is the base, with the same
        # parameters and state-dict keys; on or off, it makes the base's random draws.
        if config.distillation_enabled:
            check_checkpoint_step(config.pretrained_path, kwargs.get("dataset_meta"))
            self.distill_heads = GaussianDistillationHeads(
                token_dim=self.distill_token_dim,
                feature_dim=config.target_feature_dim,
                hidden_dim=config.head_hidden_dim,
                seed=heads_seed(),
            )
        if config.base_weights and not is_loading_checkpoint():
            load_matching_weights(self, base_weights_file(config.base_weights))

    @classmethod
    def from_pretrained(cls, *args: Any, **kwargs: Any):
        with loading_checkpoint():  # the checkpoint's own weights replace the base's, which are not read
            return super().from_pretrained(*args, **kwargs)

    # What a base supplies.

    @property
    @abstractmethod
    def distill_token_dim(self) -> int:
        """Channels of the distilled hidden tokens."""

    @abstractmethod
    def distill_layer_module(self, index: int) -> nn.Module:
        """The module whose forward output holds layer ``index``'s (0-based) hidden tokens."""

    @abstractmethod
    def distill_hidden_tokens(self, output: Any) -> Tensor:  # [B, S, D]
        """That module's output -> its hidden tokens, in the base's token order."""

    @abstractmethod
    def current_observation_start(self) -> int:
        """Index of the first current-observation token; the layout's grid follows from there."""

    def training_image_warps(self, batch: dict[str, Any]) -> tuple[dict[str, Any], list[Tensor] | None]:
        """The batch the base's forward is to train on, with the random geometric transforms
        of its images drawn now, and their stages, each [B, V, 2, 3] (``image_warp``'s
        convention: from the heads' token grid back to the images the targets were rendered
        for, per view of the layout); None when the images reach the tokens untransformed.
        A base that moves its images in training says how here."""
        return batch, None

    @abstractmethod
    def distill_view_images(self, batch: dict[str, Any]) -> Tensor:  # [B, V, 3, H, W] in [0, 1]
        """Each view of the layout (its camera order) as the network sees it in training, with
        the batch's drawn augmentation, in the frame of the dataset's images (the targets')."""

    # The core.

    def current_observation_tokens(self, tokens: Tensor) -> Tensor:
        """Select_cur: tokens [B, S, D] -> [B, frames, h, w, D] on the layout's token grid."""
        frames, height, width = self.config.token_layout.token_grid
        start, count = self.current_observation_start(), frames * height * width
        if tokens.ndim != 3 or tokens.shape[1] < start + count:
            raise ValueError(
                f"{self.config.base_name} gave hidden tokens of shape {list(tokens.shape)}; the current observation "
                f"needs tokens {start}..{start + count - 1} ({frames} x {height} x {width})"
            )
        return tokens[:, start : start + count].reshape(tokens.shape[0], frames, height, width, tokens.shape[-1])

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, Any]]:
        """The base's training loss + lambda_g * L_G, with L_G and its terms in the metrics."""
        if not self.config.distillation_enabled:
            return super().forward(batch)
        base_loss, gaussian_loss, metrics = self.losses(batch)
        return base_loss + self.config.lambda_g * gaussian_loss, metrics

    def losses(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor, dict[str, Any]]:
        """The base's loss and L_G (not weighted by lambda_g) of one training batch; the
        metrics hold the base's, each term of L_G, ``loss_gaussian`` (L_G) and the valid fraction."""
        if not self.config.distillation_enabled:
            raise ValueError("distillation is off (every distillation loss is switched off or lambda_g is 0)")
        config = self.config
        batch, targets = self.training_targets(batch)
        captured: dict[str, Tensor] = {}

        def keep_hidden_tokens(_module, _inputs, output):
            captured["tokens"] = self.distill_hidden_tokens(output)

        handle = self.distill_layer_module(config.distill_layer_index).register_forward_hook(keep_hidden_tokens)
        try:
            base_loss, metrics = super().forward(batch)
        finally:
            handle.remove()
        if "tokens" not in captured:
            raise RuntimeError(
                f"{config.distill_site} {config.distill_layer_index + 1} did not run in the training forward"
            )
        predictions = self.distill_heads(self.current_observation_tokens(captured["tokens"]))
        gaussian_loss, terms = distillation_losses(predictions, targets, config.distillation_weights)
        metrics = dict(metrics)
        metrics.update({name: float(value) for name, value in terms.items()})  # the global batch's, also under DDP
        return base_loss, gaussian_loss, metrics

    def training_targets(self, batch: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Tensor]]:
        """The batch with its augmentation drawn, and its targets where the heads will see
        them: on the token grid of the images as the augmentation moved them."""
        config = self.config
        targets = check_targets(batch, config.token_layout.token_grid, config.target_feature_dim, config.target_keys)
        batch, warps = self.training_image_warps(batch)
        if warps is not None:  # the images reach the tokens moved: the targets move with them
            targets = warp_targets(targets, warps, config.token_layout)
        return batch, targets

    def training_views(self, batch: dict[str, Any]) -> tuple[Tensor, dict[str, Tensor]]:
        """What a training step shows the heads for a preprocessed batch: each view's image
        [B, V, 3, H, W] in [0, 1] and the targets on the token grid, both as the augmentation
        drawn now left them (what ``lerobot-gaussianwam-inspect`` pictures)."""
        batch, targets = self.training_targets(batch)
        return self.distill_view_images(batch).clamp(0.0, 1.0), targets

    def get_optim_params(self):
        params = list(super().get_optim_params())
        if self.config.distillation_enabled:
            params += [p for p in self.distill_heads.parameters() if p.requires_grad]
        return params

    def generate_model_card(self, *args, **kwargs):
        """LeRobot's card (used by ``--policy.push_to_hub``), plus how this policy was trained
        and how to get its inference-only form."""
        card = super().generate_model_card(*args, **kwargs)
        card.text += distillation_card_section(self.config)
        return card


def distillation_card_section(config: DistillationConfig) -> str:
    base = config.base_name
    if not config.distillation_enabled:
        return f"\n\n## GaussianWAM distillation\n\nOff for this run: the policy is a plain {base}.\n"
    w = config.distillation_weights
    losses = [name for name, on in (("semantic", w.use_semantic), ("depth", w.use_depth), ("alpha", w.use_alpha)) if on]
    targets = (
        "targets rendered from a per-frame 3D Gaussian field fitted to all cameras "
        "(geometry: VGGT or the simulator; semantics: CLIP ViT-B/16 projected to 64-D, or simulator segmentation codes)"
        if config.distill_mode == "gaussian"
        else "the teachers' raw depth and semantic maps on the token grid (Direct CLIP + VGGT baseline)"
    )
    frames, height, width = config.token_layout.token_grid
    grid = f"{height}x{width}" if frames == 1 else f"{frames} x {height}x{width}"
    return f"""

## GaussianWAM distillation

This {config.base_description} was trained with GaussianWAM: small heads on the output of
{config.distill_site} {config.distill_layer_index + 1} of {config.num_distill_layers} regress, on the current
observation's {grid} token grid (cameras {", ".join(f"`{c}`" for c in config.token_layout.cameras)}), {targets}.

| | |
| --- | --- |
| losses | {", ".join(losses)} (masked cosine for semantics, masked L1 for depth and coverage) |
| weights | lambda_g={config.lambda_g}, lambda_sem={config.lambda_sem}, lambda_depth={config.lambda_depth}, lambda_alpha={config.lambda_alpha} |
| mode | `{config.distill_mode}` |

The heads are used in training only. The deployed policy is a plain {base}:

```bash
lerobot-gaussianwam-export --policy.path=<this checkpoint> --output_dir=plain_policy
```

then `lerobot-eval --policy.path=plain_policy ...` with plain lerobot.
"""
