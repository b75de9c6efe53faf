"""The teacher's outputs: T_sem, T_depth, T_alpha and T_valid."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..image_frame import CHANNELS_LAST, ImageFrame, convert
from .renderer import RenderOutput


@dataclass
class TargetMaps:
    """Distillation targets on a grid: one map per view (teacher grid) or per
    token frame (after a layout has composed the views).

    Outside ``valid`` the semantic and depth maps are 0; ``alpha`` keeps the
    rendered coverage everywhere. Nothing is NaN.
    """

    semantic: Tensor  # [B, S, H, W, C]
    depth: Tensor  # [B, S, H, W]
    alpha: Tensor  # [B, S, H, W]
    valid: Tensor  # [B, S, H, W] bool

    def converted(self, source: ImageFrame, target: ImageFrame) -> "TargetMaps":
        """Every map taken from the image frame ``source`` to ``target``."""
        return TargetMaps(
            convert(self.semantic, source, target, CHANNELS_LAST),
            convert(self.depth, source, target),
            convert(self.alpha, source, target),
            convert(self.valid, source, target),
        )

    def __post_init__(self) -> None:
        lead = tuple(self.valid.shape)
        if len(lead) != 4:
            raise ValueError(f"valid must be [B, S, H, W], got {lead}")
        for name in ("depth", "alpha"):
            if tuple(getattr(self, name).shape) != lead:
                raise ValueError(f"{name} must be {list(lead)}, got {list(getattr(self, name).shape)}")
        if tuple(self.semantic.shape[:-1]) != lead:
            raise ValueError(f"semantic must be {list(lead)} + [C], got {list(self.semantic.shape)}")

    @property
    def valid_fraction(self) -> Tensor:  # [B]
        return self.valid.flatten(1).float().mean(-1)


def targets_from_render(
    rendered: RenderOutput,
    geo_valid: Tensor,  # [B, V, G, G] bool, M_geo
    tau_alpha: float,
) -> TargetMaps:
    """T_valid = M_geo and (T_alpha > tau_alpha); T_sem, T_depth zeroed outside it."""
    valid = geo_valid & (rendered.alpha > tau_alpha)
    valid &= torch.isfinite(rendered.depth) & torch.isfinite(rendered.features).all(-1)
    return TargetMaps(
        semantic=torch.where(valid[..., None], rendered.features, 0.0),
        depth=torch.where(valid, rendered.depth, 0.0),
        alpha=torch.nan_to_num(rendered.alpha, nan=0.0).clamp(0.0, 1.0),
        valid=valid,
    )


def targets_from_teacher_maps(
    features: Tensor,  # [B, V, G, G, C] F_sem on the teacher grid
    depth: Tensor,  # [B, V, G, G] teacher depth on the grid
    geo_valid: Tensor,  # [B, V, G, G] bool, M_geo
) -> TargetMaps:
    """The "Direct CLIP + VGGT" baseline's targets: the teachers' maps themselves on
    the grid (no Gaussian field), valid on M_geo. Its alpha is M_geo, for layouts only."""
    return TargetMaps(
        semantic=torch.where(geo_valid[..., None], features, 0.0),
        depth=torch.where(geo_valid, torch.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0), 0.0),
        alpha=geo_valid.float(),
        valid=geo_valid.clone(),
    )
