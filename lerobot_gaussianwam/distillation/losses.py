"""The heads on a WAM's current-observation tokens and the masked losses L_G.

    T_sem_hat = phi_sem(H), T_depth_hat = phi_depth(H), T_alpha_hat = sigmoid(phi_alpha(H))
    L_G = lambda_sem L_sem + lambda_depth L_depth + lambda_alpha L_alpha

with L_sem the masked mean of 1 - cosine and L_depth, L_alpha masked mean L1,
all over the valid cells of T_valid. Training-time only: nothing here runs at inference.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from .data_parallel import global_masked_means
from .targets import TARGET_KEYS


@dataclass(frozen=True)
class DistillationWeights:
    """The weights and switches of L_G's three terms (defaults: ``DistillationConfig``)."""

    lambda_sem: float
    lambda_depth: float
    lambda_alpha: float
    use_semantic: bool
    use_depth: bool
    use_alpha: bool

    @property
    def any_enabled(self) -> bool:
        return self.use_semantic or self.use_depth or self.use_alpha


def _head(in_dim: int, out_dim: int, hidden_dim: int) -> nn.Module:
    if hidden_dim <= 0:
        return nn.Linear(in_dim, out_dim)
    return nn.Sequential(nn.Linear(in_dim, hidden_dim), nn.GELU(), nn.Linear(hidden_dim, out_dim))


def in_float32(device: torch.device) -> contextlib.AbstractContextManager:
    """Autocast switched off. The base trains under lerobot-train's mixed precision, the heads
    and L_G do not: bf16 keeps 8 bits of mantissa, too few for the depth differences of a few
    millimetres and the cosines near 1 that L_G is made of, and the heads are too small for
    bf16 to save time. (A device without autocast, such as ``meta``, has nothing to switch off.)"""
    if not torch.amp.is_autocast_available(device.type):
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, enabled=False)


# Added to the run's seed for the heads' own stream, so that it is not the base's.
HEADS_SEED_OFFSET = 0x6A57


def heads_seed() -> int:
    """The heads' seed for this run: the global generator's seed (lerobot-train's ``--seed``)
    plus ``HEADS_SEED_OFFSET``. Reading it draws nothing."""
    return (torch.initial_seed() + HEADS_SEED_OFFSET) % 2**63


class GaussianDistillationHeads(nn.Module):
    """phi_sem, phi_depth, phi_alpha: small MLPs (or linear maps) per token.

    Their initialisation draws from a generator of their own, seeded by ``seed``, and leaves
    the global one where it was: a policy with the heads makes the same random draws as its
    base without them (parameters, noise, dropout, data order), so that two arms that differ
    in their loss differ in nothing else."""

    def __init__(self, token_dim: int, feature_dim: int = 64, hidden_dim: int = 256, seed: int = 0) -> None:
        super().__init__()
        self.token_dim, self.feature_dim = token_dim, feature_dim
        with torch.random.fork_rng(devices=[]):  # the CPU generator's state is restored on exit
            torch.manual_seed(seed)
            self.semantic = _head(token_dim, feature_dim, hidden_dim)
            self.depth = _head(token_dim, 1, hidden_dim)
            self.alpha = _head(token_dim, 1, hidden_dim)

    def forward(self, tokens: Tensor) -> dict[str, Tensor]:  # [..., D] -> semantic [..., C], depth/alpha [...]
        """float32 predictions from tokens of any precision, also inside a bf16 / fp16 autocast."""
        if tokens.shape[-1] != self.token_dim:
            raise ValueError(f"tokens have {tokens.shape[-1]} channels, the heads expect {self.token_dim}")
        with in_float32(tokens.device):
            tokens = tokens.float()
            return {
                "semantic": self.semantic(tokens),
                "depth": self.depth(tokens)[..., 0],
                "alpha": torch.sigmoid(self.alpha(tokens)[..., 0]),
            }


def check_targets(
    batch: dict, grid: tuple[int, int, int], feature_dim: int, keys: dict[str, str] = TARGET_KEYS
) -> dict[str, Tensor]:
    """The target tensors named by ``keys`` from a batch, with one clear error for a
    missing key or a grid that does not match the policy's token grid (frames, h, w)."""
    missing = [key for key in keys.values() if key not in batch]
    if missing:
        raise KeyError(
            f"the batch has no distillation targets {missing}: give the preprocessor a gaussianwam_targets "
            "step with a cache from lerobot-gaussianwam-precompute, train on a dataset that has them as "
            "columns, or switch every distillation loss off"
        )
    targets = {name: batch[key] for name, key in keys.items()}
    if targets["valid"].ndim == len(grid) + 2:
        # Stored as dataset columns, the targets are loaded at every observation
        # step of the policy; the current observation is step 0.
        targets = {name: value[:, 0] for name, value in targets.items()}
    valid = targets["valid"]
    if tuple(valid.shape[1:]) != tuple(grid):
        raise ValueError(
            f"Gaussian targets are on a {list(valid.shape[1:])} grid, the policy's token grid is {list(grid)}"
        )
    if tuple(targets["semantic"].shape[1:]) != (*grid, feature_dim):
        raise ValueError(
            f"semantic targets have shape {list(targets['semantic'].shape[1:])}, expected {[*grid, feature_dim]}"
        )
    return targets


def distillation_losses(
    predictions: dict[str, Tensor],  # semantic [B, F, h, w, C], depth / alpha [B, F, h, w]
    targets: dict[str, Tensor],  # the same (alpha optional), plus valid [B, F, h, w] bool
    weights: DistillationWeights,
) -> tuple[Tensor, dict[str, Tensor]]:  # L_G (scalar); its terms, itself and the valid fraction (detached)
    """Masked losses over the valid cells of the whole batch, in float32 (also inside an
    autocast); exactly 0 (no NaN) when none is valid. In a data-parallel run, over the
    global batch: this process's L_G is its share (``data_parallel``), the terms reported
    are the global batch's. Without an alpha target (the direct 2D
    baseline) there is no alpha term."""
    if weights.use_alpha and "alpha" not in targets:
        raise ValueError("the alpha loss is on but the targets have no alpha (coverage) map")
    with in_float32(predictions["depth"].device):
        return _masked_losses({name: value.float() for name, value in predictions.items()}, targets, weights)


def _masked_losses(predictions: dict[str, Tensor], targets: dict[str, Tensor], weights: DistillationWeights):
    valid = targets["valid"].to(torch.bool)
    semantic_target = targets["semantic"].float()
    cosine = nn.functional.cosine_similarity(predictions["semantic"], semantic_target, dim=-1, eps=1e-6)

    def masked_sum(values: Tensor) -> Tensor:
        return torch.where(valid, values, 0.0).sum()

    sums = {
        "loss_sem": masked_sum(1.0 - cosine),
        "loss_depth": masked_sum((predictions["depth"] - targets["depth"].float()).abs()),
    }
    if "alpha" in targets:
        sums["loss_alpha"] = masked_sum((predictions["alpha"] - targets["alpha"].float()).abs())
    # Means over the valid cells of the global batch, also when DDP splits it over processes.
    terms, reported = global_masked_means(sums, valid.sum(), valid.numel())
    reported["loss_gaussian"] = _weighted_sum(reported, weights)
    return _weighted_sum(terms, weights), reported


def _weighted_sum(terms: dict[str, Tensor], weights: DistillationWeights) -> Tensor:  # L_G from its terms
    total = terms["loss_depth"].new_zeros(())
    if weights.use_semantic:
        total = total + weights.lambda_sem * terms["loss_sem"]
    if weights.use_depth:
        total = total + weights.lambda_depth * terms["loss_depth"]
    if weights.use_alpha:
        total = total + weights.lambda_alpha * terms["loss_alpha"]
    return total
