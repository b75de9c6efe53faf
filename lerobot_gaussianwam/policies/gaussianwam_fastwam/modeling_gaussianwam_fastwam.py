"""GaussianWAM on lerobot's FastWAM: distillation heads on the video expert's
current-observation tokens during training, FastWAM's own path at inference."""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any

from torch import Tensor

from lerobot.policies.fastwam.modeling_fastwam import FastWAMPolicy

from ...cache import CacheError, GaussianCache
from ...distillation import GaussianDistillationHeads, check_targets, distillation_losses
from ..tiny_wan import tiny_wan_components
from .configuration_gaussianwam_fastwam import GaussianWamFastWamConfig


def gaussianwam_card_section(config: GaussianWamFastWamConfig) -> str:
    c = config
    layer = c.distill_layer or int(c.video_dit_config["num_layers"])
    w = c.distillation_weights
    losses = [name for name, on in (("semantic", w.use_semantic), ("depth", w.use_depth), ("alpha", w.use_alpha)) if on]
    targets = (
        "targets rendered from a per-frame 3D Gaussian field fitted to all cameras "
        "(geometry: VGGT or the simulator; semantics: CLIP ViT-B/16 projected to 64-D, or simulator segmentation codes)"
        if c.distill_mode == "gaussian"
        else "the teachers' raw depth and semantic maps resized to the token grid (Direct CLIP + VGGT baseline)"
    )
    return f"""

## GaussianWAM distillation

This FastWAM (`{c.preset}` preset) was trained with GaussianWAM: small heads on the output of
video-expert layer {layer} of {c.video_dit_config["num_layers"]} regress, on the current observation's
{"x".join(map(str, c.token_layout.token_grid[1:]))} token grid, {targets}.

| | |
| --- | --- |
| losses | {", ".join(losses) or "none"} (masked cosine for semantics, masked L1 for depth and coverage) |
| weights | lambda_g={c.lambda_g}, lambda_sem={c.lambda_sem}, lambda_depth={c.lambda_depth}, lambda_alpha={c.lambda_alpha} |
| mode | `{c.distill_mode}` |

The heads are used in training only. The deployed policy is a plain FastWAM:

```bash
lerobot-gaussianwam-export --policy.path=<this checkpoint> --output_dir=fastwam_policy
```

then `FastWAMPolicy.from_pretrained("fastwam_policy")` (plain lerobot) or
`lerobot-eval --policy.path=fastwam_policy ...`.
"""


class GaussianWamFastWamPolicy(FastWAMPolicy):
    """FastWAM plus lambda_g * L_G on the selected video-expert layer.

    The heads live in ``self.distill_heads``, beside ``self.model``; the
    exported inference checkpoint drops them. ``select_action`` and
    ``predict_action_chunk`` are FastWAM's, untouched: no hook, no head runs.
    """

    config_class = GaussianWamFastWamConfig
    name = "gaussianwam_fastwam"

    def __init__(self, config: GaussianWamFastWamConfig, dataset_stats: dict[str, dict[str, Tensor]] | None = None, **kwargs: Any):
        super().__init__(config, dataset_stats, **kwargs)
        self.distill_heads = GaussianDistillationHeads(
            token_dim=int(config.video_dit_config["hidden_dim"]),
            feature_dim=config.target_feature_dim,
            hidden_dim=config.head_hidden_dim,
        )
        self.target_cache = self._open_target_cache(kwargs.get("dataset_meta"))

    def _open_target_cache(self, dataset_meta) -> GaussianCache | None:
        """The precomputed targets: ``config.gaussian_cache``, else ``<dataset root>/gaussian_cache``
        when it exists. Checked against the dataset and the token layout here, once."""
        config = self.config
        if not config.distillation_weights.any_enabled:
            return None
        if config.gaussian_cache is not None:
            root = Path(config.gaussian_cache)
            if not root.is_dir():
                raise CacheError(f"gaussian_cache {root} does not exist")
        elif dataset_meta is not None and (Path(dataset_meta.root) / "gaussian_cache").is_dir():
            root = Path(dataset_meta.root) / "gaussian_cache"
        else:
            return None
        cache = GaussianCache(root)
        if dataset_meta is not None:
            cache.check_dataset(dataset_meta)
        cache.check_layout(config.token_layout)
        if cache.manifest.feature_dim != config.target_feature_dim:
            raise CacheError(
                f"Gaussian cache {root} has {cache.manifest.feature_dim}-D semantic targets, "
                f"the policy's target_feature_dim is {config.target_feature_dim}"
            )
        return cache

    def _batch_targets(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """The batch's own target tensors or, when it has none, the cached ones of its frames."""
        keys = self.config.target_keys
        if all(key in batch for key in keys.values()) or self.target_cache is None:
            return batch
        if "index" not in batch:
            raise KeyError("the batch has no `index`, so its Gaussian targets cannot be looked up in the cache")
        cached = self.target_cache.lookup(batch["index"], direct=self.config.distill_mode == "direct_2d")
        device = batch["index"].device
        return {**batch, **{key: value.to(device) for key, value in cached.items()}}

    def _build_core_model(self, config: GaussianWamFastWamConfig):
        builder = tiny_wan_components() if config.preset == "tiny" else contextlib.nullcontext()
        with builder:
            return super()._build_core_model(config)

    def generate_model_card(self, *args, **kwargs):
        """LeRobot's card (used by ``--policy.push_to_hub``), plus how this policy was trained
        and how to get its inference-only form."""
        card = super().generate_model_card(*args, **kwargs)
        card.text += gaussianwam_card_section(self.config)
        return card

    def get_optim_params(self) -> list[Tensor]:
        return super().get_optim_params() + [p for p in self.distill_heads.parameters() if p.requires_grad]

    def current_observation_tokens(self, video_tokens: Tensor) -> Tensor:
        """Select_cur: the first latent frame's tokens [B, S, D] -> [B, 1, h, w, D] on the token grid."""
        frames, height, width = self.config.token_layout.token_grid
        per_frame = height * width
        if video_tokens.shape[1] < per_frame:
            raise ValueError(f"video expert gave {video_tokens.shape[1]} tokens, fewer than one frame ({per_frame})")
        return video_tokens[:, :per_frame].reshape(video_tokens.shape[0], frames, height, width, -1)

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, Any]]:
        """FastWAM's training loss + lambda_g * L_G, with L_G's terms in the metrics."""
        if not self.config.distillation_weights.any_enabled or self.config.lambda_g == 0:
            return super().forward(batch)
        wam_loss, gaussian_loss, metrics = self.losses(batch)
        return wam_loss + self.config.lambda_g * gaussian_loss, metrics

    def losses(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor, dict[str, Any]]:
        """FastWAM's loss and L_G (unweighted by lambda_g) of one training batch."""
        targets = check_targets(
            self._batch_targets(batch), self.config.token_layout.token_grid, self.config.target_feature_dim,
            self.config.target_keys,
        )
        captured: dict[str, Tensor] = {}

        def keep_video_tokens(_module, _inputs, output):
            captured["video"] = output["video"]

        layer = self.model.mot.layers[self.config.distill_layer_index]
        handle = layer.register_forward_hook(keep_video_tokens)
        try:
            wam_loss, metrics = super().forward(batch)
        finally:
            handle.remove()
        predictions = self.distill_heads(self.current_observation_tokens(captured["video"]))
        gaussian_loss, terms = distillation_losses(predictions, targets, self.config.distillation_weights)
        metrics.update({name: float(value.detach()) for name, value in terms.items()})
        metrics["loss_gaussian"] = float(gaussian_loss.detach()) * self.config.lambda_g
        return wam_loss, gaussian_loss, metrics
