"""Front-to-back alpha compositing of depth-sorted Gaussians on every pixel.

The renderer spends almost all its time here, on dense [P, N] tensors (all
pixel-Gaussian pairs of a view), so the step is an autograd Function with a
hand-derived backward: it keeps two [P, N] tensors for backward instead of
autograd's six and makes about a third of the passes over memory (one exp,
no log). ``composite_reference`` is the same computation left to autograd;
the tests check one against the other and against finite differences.

With alpha_i = exp(l_i), w_i = alpha_i T_i, T_i = prod_{j<i} (1 - alpha_j) and
coverage A = sum_i w_i (= 1 - prod_i (1 - alpha_i)), the gradient is

    dLoss/dl_i = g_i w_i - (alpha_i / (1 - alpha_i)) sum_{k>i} g_k w_k

with g_i = dLoss/dw_i: every later weight holds the factor (1 - alpha_i).
"""

from __future__ import annotations

import torch
from torch import Tensor

# exp() is exactly representable (a normal float32) down to here, and takes a
# slow path below it; a footprint of e^-80 is nothing anyway.
LOG_ALPHA_FLOOR = -80.0


def _values(features: Tensor, depth: Tensor, present: Tensor) -> Tensor:  # [..., N, C + 2]
    """What each Gaussian deposits: its feature, its depth and 1 (its coverage), or
    nothing at all when it is not present."""
    present = present.to(features.dtype)[..., None]
    return torch.cat([features * present, depth[..., None] * present, present], dim=-1)


class _Composite(torch.autograd.Function):
    @staticmethod
    def forward(ctx, basis, coeffs, features, depth, present):
        alpha = (basis @ coeffs).clamp_(min=LOG_ALPHA_FLOOR).exp_()  # [..., P, N]
        one_minus_alpha = torch.rsub(alpha, 1.0)
        transmittance_incl = torch.cumprod(one_minus_alpha, dim=-1)
        odds = alpha.div_(one_minus_alpha)  # alpha / (1 - alpha)
        del one_minus_alpha
        weights = transmittance_incl.mul_(odds)  # T_{i+1} alpha_i / (1 - alpha_i) = alpha_i T_i
        values = _values(features, depth, present)
        accumulated = weights @ values
        ctx.save_for_backward(basis, values, weights, odds)
        num_features = features.shape[-1]
        return accumulated[..., :num_features], accumulated[..., num_features], accumulated[..., num_features + 1]

    @staticmethod
    def backward(ctx, grad_features, grad_depth, grad_coverage):
        basis, values, weights, odds = ctx.saved_tensors
        grad_accumulated = torch.cat([grad_features, grad_depth[..., None], grad_coverage[..., None]], dim=-1)
        gw = (grad_accumulated @ values.transpose(-1, -2)).mul_(weights)  # g_i w_i
        partial = torch.cumsum(gw, dim=-1)
        # sum_{k>i} g_k w_k = total - partial_i
        grad_log_alpha = partial.sub_(partial[..., -1:]).mul_(odds).add_(gw)
        # The floor clamp is treated as identity: its footprints weigh ~1e-35.
        grad_coeffs = basis.transpose(-1, -2) @ grad_log_alpha if ctx.needs_input_grad[1] else None
        grad_feats = grad_dep = None
        present = values[..., -1]
        if ctx.needs_input_grad[2]:
            grad_values = weights.transpose(-1, -2) @ grad_accumulated
            grad_feats = grad_values[..., :-2] * present[..., None]
            grad_dep = grad_values[..., -2] * present
        elif ctx.needs_input_grad[3]:
            grad_dep = (weights.transpose(-1, -2) @ grad_depth[..., None])[..., 0] * present
        return None, grad_coeffs, grad_feats, grad_dep, None


def composite(
    basis: Tensor,  # [P, 6] quadratic pixel basis (u^2, uv, v^2, u, v, 1)
    coeffs: Tensor,  # [..., 6, N] per-Gaussian coefficients: log alpha = basis @ coeffs
    features: Tensor,  # [..., N, C] in front-to-back order
    depth: Tensor,  # [..., N] in front-to-back order
    present: Tensor | None = None,  # [..., N] bool; absent Gaussians must come last
) -> tuple[Tensor, Tensor, Tensor]:  # sum w f [..., P, C], sum w z [..., P], coverage [..., P]
    """Composite Gaussians already sorted front to back along N.

    ``log alpha`` must stay below 0 (opacities below 1 and a positive
    quadratic form guarantee it): alpha is not clamped from above. Absent
    Gaussians deposit nothing; placed after every present one, they also
    occlude nothing, so they have exactly no effect.
    """
    if basis.requires_grad:
        raise ValueError("the pixel basis is a constant; it must not require grad")
    if present is None:
        present = torch.ones_like(depth, dtype=torch.bool)
    return _Composite.apply(basis, coeffs, features, depth, present)


def composite_reference(
    basis: Tensor, coeffs: Tensor, features: Tensor, depth: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """The same as ``composite`` (every Gaussian present) in plain autograd ops, for tests."""
    alpha = torch.exp((basis @ coeffs).clamp(min=LOG_ALPHA_FLOOR))
    transmittance = torch.cumprod(torch.cat([torch.ones_like(alpha[..., :1]), 1 - alpha[..., :-1]], -1), -1)
    weights = alpha * transmittance
    return weights @ features, (weights @ depth[..., None])[..., 0], weights.sum(-1)
