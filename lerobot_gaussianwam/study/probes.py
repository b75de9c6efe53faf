"""What a trained policy's current-observation tokens hold: captured at any layer,
probed linearly for depth, and sorted by the object each token sees.

The paper's representation analysis freezes the backbone and fits a light depth
probe on its visual tokens; here the probe is linear (ridge regression in closed
form on standardised tokens), fitted on training episodes and scored on held-out
ones, so its score says how linearly the tokens encode depth, not how well a
probe can learn.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from ..gaussian_field.layout import TokenLayout


@torch.no_grad()
def capture_observation_tokens(policy, batch: dict, layers: Sequence[int]) -> dict[int, Tensor]:
    """The current-observation tokens [B, frames, h, w, D] of each 0-based ``layers``
    index, from one run of the base policy's training forward on a preprocessed batch.

    The base's forward is called past the distillation mixin, so a policy trained with
    or without distillation is probed the same way and no targets are needed. For
    FastWAM the current observation is the clean first latent frame, which attends
    only to itself, so its tokens do not depend on the noise the forward draws.
    """
    from ..distillation.policy import GaussianDistillationPolicy

    captured: dict[int, Tensor] = {}

    def keep(index: int):
        def hook(_module, _inputs, output):
            captured[index] = policy.current_observation_tokens(policy.distill_hidden_tokens(output)).detach()

        return hook

    handles = [policy.distill_layer_module(i).register_forward_hook(keep(i)) for i in layers]
    try:
        super(GaussianDistillationPolicy, policy).forward(batch)
    finally:
        for handle in handles:
            handle.remove()
    missing = [i + 1 for i in layers if i not in captured]
    if missing:
        raise RuntimeError(f"layers {missing} did not run in the forward")
    return captured


def fit_linear_probe(features: Tensor, targets: Tensor, ridge: float = 1e-2) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Ridge regression targets [N] ~ features [N, D] on features standardised with
    their own mean and std; returns (weight [D], bias [], mean [D], std [D]), float64."""
    if features.ndim != 2 or targets.shape != features.shape[:1]:
        raise ValueError(
            f"features must be [N, D] and targets [N], got {list(features.shape)} and {list(targets.shape)}"
        )
    x, y = features.double(), targets.double()
    mean, std = x.mean(0), x.std(0).clamp_min(1e-8)
    x = (x - mean) / std
    gram = x.T @ x + ridge * len(x) * torch.eye(x.shape[1], dtype=x.dtype)
    weight = torch.linalg.solve(gram, x.T @ (y - y.mean()))
    return weight, y.mean(), mean, std


def apply_linear_probe(probe: tuple[Tensor, Tensor, Tensor, Tensor], features: Tensor) -> Tensor:  # [N, D] -> [N]
    weight, bias, mean, std = probe
    return ((features.double() - mean) / std) @ weight + bias


def depth_scores(predicted: Tensor, depth: Tensor) -> dict[str, float]:
    """R^2 and absolute relative error (mean |pred - depth| / depth) of depths [N] in metres."""
    if predicted.shape != depth.shape or depth.ndim != 1:
        raise ValueError(f"predicted and depth must both be [N], got {list(predicted.shape)} and {list(depth.shape)}")
    if (depth <= 0).any():
        raise ValueError("depth must be positive to score a relative error")
    predicted, depth = predicted.double(), depth.double()
    residual = ((predicted - depth) ** 2).sum()
    total = ((depth - depth.mean()) ** 2).sum()
    return {"r2": float(1 - residual / total), "abs_rel": float(((predicted - depth).abs() / depth).mean())}


def depth_probe(
    train_tokens: Tensor,  # [N, D]
    train_depth: Tensor,  # [N]
    test_tokens: Tensor,  # [M, D]
    test_depth: Tensor,  # [M]
    ridge: float = 1e-2,
) -> dict[str, float]:
    """Fit on the training tokens, score on the test tokens (only valid ones: pass those)."""
    probe = fit_linear_probe(train_tokens, train_depth, ridge)
    return depth_scores(apply_linear_probe(probe, test_tokens), test_depth)


def knn_accuracy(
    train_tokens: Tensor, train_labels: Tensor, test_tokens: Tensor, test_labels: Tensor, k: int = 10
) -> float:
    """Balanced accuracy (the mean over the test classes of each one's recall) of the
    majority label of a test token's k nearest training tokens (cosine): how well the
    tokens separate the classes, with a large class (the room, the table) counting no
    more than a small object; 1 / classes by chance."""
    train = F.normalize(train_tokens.float(), dim=-1)
    test = F.normalize(test_tokens.float(), dim=-1)
    votes = []
    for chunk in test.split(1024):
        nearest = (chunk @ train.T).topk(min(k, len(train)), dim=-1).indices
        votes.append(torch.mode(train_labels[nearest], dim=-1).values)
    correct = torch.cat(votes) == test_labels
    return float(torch.stack([correct[test_labels == label].float().mean() for label in test_labels.unique()]).mean())


def balanced_subsample(labels: Tensor, count: int, seed: int = 0) -> Tensor:  # [N] -> indices [<= count]
    """Indices of up to ``count`` items with as even a share of every label as there is."""
    generator = torch.Generator().manual_seed(seed)
    groups = [torch.nonzero(labels == label)[:, 0] for label in labels.unique()]
    groups = [g[torch.randperm(len(g), generator=generator)] for g in groups]
    chosen, share = [], count // max(len(groups), 1)
    for group in sorted(groups, key=len):  # small classes give what they have, the rest is shared
        take = group[:share]
        chosen.append(take)
        count -= len(take)
        groups_left = len(groups) - len(chosen)
        share = count // groups_left if groups_left else 0
    return torch.cat(chosen)


def token_classes(
    class_map: Tensor,  # [B, V, H, W] int, one class per pixel of each view, -1 = nothing
    layout: TokenLayout,
    num_classes: int,
) -> Tensor:  # [B, frames, h, w] int, -1 where no class covers a token
    """The majority class of each current-observation token: each view's pixels
    histogrammed onto its ``view_tokens`` cells, the views tiled as the layout tiles them."""
    if class_map.ndim != 4 or class_map.shape[1] != layout.num_views:
        raise ValueError(f"class_map must be [B, {layout.num_views}, H, W], got {list(class_map.shape)}")
    b, v, h, w = class_map.shape
    one_hot = F.one_hot(class_map.clamp_min(-1).long() + 1, num_classes + 1).permute(0, 1, 4, 2, 3).float()
    histogram = F.adaptive_avg_pool2d(one_hot.flatten(0, 1), layout.view_tokens).unflatten(0, (b, v))
    label = histogram[:, :, 1:].argmax(dim=2)
    label = torch.where(histogram[:, :, 1:].amax(dim=2) > 0, label, -1)  # [B, V, h', w']
    return torch.stack([torch.cat([label[:, view] for view in frame], dim=-1) for frame in layout.frames], dim=1)
