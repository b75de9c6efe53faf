"""Multi-view fitting of the Gaussian field (L_fit, N_fit Adam steps).

Samples are independent problems: the loss is the sum of per-sample losses,
each a mean over that sample's own cells, and Adam is elementwise, so a sample
fits to the same result alone or inside any batch (up to float rounding, which
batched matmuls do differently for different batch sizes). Nothing is random:
the fit is a pure function of its inputs, bitwise repeatable.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import torch
from torch import Tensor

from .config import FitConfig
from .gaussians import GaussianField
from .renderer import RenderOutput, render_gaussians


@dataclass
class GridObservation:
    """The teacher's inputs for a batch, on the G x G grid of every view."""

    depth: Tensor  # [B, V, G, G] z-depth (invalid cells may hold anything)
    geo_valid: Tensor  # [B, V, G, G] bool, M_geo
    intrinsics: Tensor  # [B, V, 3, 3] of the grid
    extrinsics: Tensor  # [B, V, 3, 4] camera-from-world
    features: Tensor  # [B, V, G, G, C] semantic features F_sem

    @property
    def grid_size(self) -> int:
        return self.depth.shape[-1]


@dataclass
class FitHistory:
    loss: Tensor  # [steps + 1, B] L_fit per sample (the last entry: after the final step)
    terms: dict[str, Tensor]  # name -> [steps + 1, B]


def _masked_mean(values: Tensor, mask: Tensor) -> Tensor:  # [B, ...] -> [B]
    mask = mask.to(values.dtype)
    dims = tuple(range(1, values.ndim))
    return (values * mask).sum(dims) / mask.sum(dims).clamp(min=1.0)


def render_field(field: GaussianField, obs: GridObservation, config: FitConfig) -> RenderOutput:
    g = obs.grid_size
    return render_gaussians(
        field.means,
        field.quats,
        field.scales,
        field.opacities,
        field.features,
        obs.extrinsics,
        obs.intrinsics,
        g,
        g,
        mask=field.mask,
        config=config.render,
        compile=config.compile,
    )


class _CosineSimilarity(torch.autograd.Function):
    """F.cosine_similarity(x, target, dim=-1, eps) with target a constant and a
    hand-derived backward: autograd's takes ~2.5x the time of this on the fit's
    [B, V, G, G, 64] maps, a fifth of a fitting step on the CPU."""

    @staticmethod
    def forward(ctx, x, target, eps):
        # torch's definition: x . target / (max(|x|, eps) max(|target|, eps))
        x_norm2 = torch.einsum("...c,...c->...", x, x)
        inverse = torch.rsqrt(x_norm2.clamp(min=eps * eps))
        inverse = inverse * torch.rsqrt(torch.einsum("...c,...c->...", target, target).clamp(min=eps * eps))
        cosine = torch.einsum("...c,...c->...", x, target) * inverse
        # d cos / dx = target * inverse - cos * x / |x|^2 (no second term where eps clamps |x|)
        x_coefficient = torch.where(x_norm2 > eps * eps, cosine / x_norm2, torch.zeros_like(cosine))
        ctx.save_for_backward(x, target, inverse, x_coefficient)
        return cosine

    @staticmethod
    def backward(ctx, grad_cosine):
        x, target, inverse, x_coefficient = ctx.saved_tensors
        grad_x = torch.addcmul(
            target * (grad_cosine * inverse)[..., None], x, (grad_cosine * x_coefficient)[..., None], value=-1
        )
        return grad_x, None, None


@dataclass
class FitTargets:
    """What L_fit compares the render with, prepared once per fit (the same every step)."""

    features: Tensor  # [B, V, G, G, C] teacher features F_sem
    depth: Tensor  # [B, V, G, G] teacher depth on M_geo, 0 elsewhere
    valid_weight: Tensor  # [B, V, G, G] 1 / (M_geo cells of the sample) on M_geo, 0 elsewhere
    invalid_weight: Tensor  # [B, V, G, G] the same for the other cells
    depth_scale: Tensor  # [B] mean M_geo depth of each sample

    @classmethod
    def of(cls, obs: GridObservation) -> FitTargets:
        valid = obs.geo_valid
        return cls(
            features=obs.features,
            depth=torch.where(valid, obs.depth, torch.zeros_like(obs.depth)),
            valid_weight=_mean_weights(valid),
            invalid_weight=_mean_weights(~valid),
            depth_scale=_masked_mean(torch.where(valid, obs.depth, 0.0), valid).clamp(min=1e-6),
        )


def _mean_weights(mask: Tensor) -> Tensor:  # [B, ...] bool -> [B, ...], each sample's mask / its count
    weights = mask.float()
    return weights / weights.flatten(1).sum(-1).clamp(min=1.0).view(-1, *[1] * (mask.ndim - 1))


def _weighted_sum(values: Tensor, weights: Tensor) -> Tensor:  # [B, ...] -> [B]
    return (values * weights).flatten(1).sum(-1)


def fit_losses(rendered: RenderOutput, targets: FitTargets) -> dict[str, Tensor]:  # each [B]
    """The data terms of L_fit, one value per sample.

    - sem: cosine distance between rendered and teacher features on M_geo cells;
    - depth: L1 between rendered and teacher depth on M_geo cells, relative to
      the sample's mean depth (scale-free, as VGGT depth is up to scale);
    - cov: 1 - coverage on M_geo cells plus coverage elsewhere (each a mean).
    """
    cosine = _CosineSimilarity.apply(rendered.features, targets.features, 1e-8)
    depth_error = (rendered.depth - targets.depth).abs()
    return {
        "sem": _weighted_sum(1.0 - cosine, targets.valid_weight),
        "depth": _weighted_sum(depth_error, targets.valid_weight) / targets.depth_scale,
        "cov": _weighted_sum(1.0 - rendered.alpha, targets.valid_weight)
        + _weighted_sum(rendered.alpha, targets.invalid_weight),
    }


@functools.cache
def _compiled_fit_losses():
    return torch.compile(fit_losses, dynamic=False)


class _FieldParameters(torch.nn.Module):
    """The optimised quantities, reparameterised so one learning rate suits every scene:
    centre offsets in units of the initial footprint, log-scales, opacity logits."""

    def __init__(self, field: GaussianField, footprint: Tensor, optimize_features: bool) -> None:
        super().__init__()
        self.initial = field.detach()
        self.footprint = footprint.detach()[..., None]  # [B, N, 1]
        self.center_offset = torch.nn.Parameter(torch.zeros_like(field.means))
        self.quats = torch.nn.Parameter(field.quats.detach().clone())
        self.log_scales = torch.nn.Parameter(field.scales.detach().log())
        self.opacity_logits = torch.nn.Parameter(torch.logit(field.opacities.detach()))
        self.feature_offset = torch.nn.Parameter(torch.zeros_like(field.features)) if optimize_features else None
        self.mask_weight = _mean_weights(field.mask)  # [B, N]: means over each sample's real Gaussians
        self.initial_log_scales = field.scales.detach().log()

    def field(self) -> GaussianField:
        features = self.initial.features
        if self.feature_offset is not None:
            features = features + self.feature_offset
        return GaussianField(
            means=self.initial.means + self.center_offset * self.footprint,
            quats=self.quats,
            scales=self.log_scales.exp(),
            opacities=torch.sigmoid(self.opacity_logits),
            features=features,
            mask=self.initial.mask,
        )

    def regularisers(self) -> dict[str, Tensor]:  # each [B], means over each sample's real Gaussians
        weight = self.mask_weight
        terms = {
            "scale": _weighted_sum((self.log_scales - self.initial_log_scales).square().mean(-1), weight),
            "drift": _weighted_sum(self.center_offset.square().sum(-1), weight),
        }
        if self.feature_offset is not None:
            terms["feature"] = _weighted_sum(self.feature_offset.square().mean(-1), weight)
        return terms

    def optimizer(self, config: FitConfig) -> torch.optim.Adam:
        optim = config.optim
        groups = [
            {"params": [self.center_offset], "lr": optim.lr_center},
            {"params": [self.quats], "lr": optim.lr_rotation},
            {"params": [self.log_scales], "lr": optim.lr_scale},
            {"params": [self.opacity_logits], "lr": optim.lr_opacity},
        ]
        if self.feature_offset is not None:
            groups.append({"params": [self.feature_offset], "lr": optim.lr_feature})
        # fused: one kernel per parameter tensor instead of a dozen small ops.
        return torch.optim.Adam(groups, fused=True)


def _total(terms: dict[str, Tensor], config: FitConfig) -> Tensor:  # [B]
    w = config.loss
    total = w.lambda_sem * terms["sem"] + w.lambda_depth * terms["depth"] + w.lambda_cov * terms["cov"]
    total = total + w.weight_scale * terms["scale"] + w.weight_drift * terms["drift"]
    if "feature" in terms:
        total = total + w.weight_feature * terms["feature"]
    return total


def fit_gaussian_field(
    field: GaussianField,
    footprint: Tensor,  # [B, N] world size of each Gaussian's initial cell
    obs: GridObservation,
    config: FitConfig,
) -> tuple[GaussianField, FitHistory]:
    """Optimise centres, rotations, scales and opacities (and features when
    ``config.optim.optimize_features``) of every sample's field for
    ``config.optim.steps`` Adam steps on L_fit over all views jointly."""
    targets = FitTargets.of(obs)
    params = _FieldParameters(field, footprint, config.optim.optimize_features)
    optimizer = params.optimizer(config)
    history: dict[str, list[Tensor]] = {}
    losses = _compiled_fit_losses() if config.compile else fit_losses

    def evaluate() -> Tensor:
        rendered = render_field(params.field(), obs, config)
        terms = {**losses(rendered, targets), **params.regularisers()}
        total = _total(terms, config)
        for name, value in {"total": total, **terms}.items():
            history.setdefault(name, []).append(value.detach())
        return total

    with torch.enable_grad():
        for _ in range(config.optim.steps):
            optimizer.zero_grad(set_to_none=True)
            evaluate().sum().backward()
            optimizer.step()
        with torch.no_grad():
            evaluate()
    stacked = {name: torch.stack(values) for name, values in history.items()}
    return params.field().detach(), FitHistory(loss=stacked.pop("total"), terms=stacked)
