"""Where the teacher's per-view maps land on a policy's visual token grid.

A layout is the single place a policy reads its token grid from: the
preprocessing pass composes targets with it, the policy checks the cache
against it and restores its hidden tokens to the same (frames, h, w) grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from .targets import TargetMaps


@dataclass(frozen=True)
class TokenLayout:
    """Views tiled left to right inside token frames.

    ``frames[f]`` lists the views (indices in the policy's camera order) placed
    side by side in token frame f; each view occupies ``view_tokens`` = (h, w)
    tokens. Tokens are ordered (frame, row, column).
    """

    name: str
    frames: tuple[tuple[int, ...], ...]
    view_tokens: tuple[int, int]
    # A token is valid when at least this fraction of its teacher cells is valid
    # (project's choice: a majority).
    min_valid_fraction: float = 0.5

    def __post_init__(self) -> None:
        views = sorted(v for frame in self.frames for v in frame)
        if views != list(range(len(views))):
            raise ValueError(f"layout {self.name!r}: frames must use each view 0..V-1 once, got {self.frames}")
        widths = {len(frame) for frame in self.frames}
        if len(widths) != 1:
            raise ValueError(f"layout {self.name!r}: every frame must tile the same number of views")

    @property
    def num_views(self) -> int:
        return sum(len(frame) for frame in self.frames)

    @property
    def token_grid(self) -> tuple[int, int, int]:  # (frames, h, w)
        h, w = self.view_tokens
        return len(self.frames), h, w * len(self.frames[0])

    @property
    def num_tokens(self) -> int:
        f, h, w = self.token_grid
        return f * h * w

    def compose(self, maps: TargetMaps) -> TargetMaps:
        """Per-view maps [B, V, G, G, ...] -> token maps [B, frames, h, w, ...].

        Each view is pooled to ``view_tokens`` by averaging its valid cells.
        """
        if maps.valid.shape[1] != self.num_views:
            raise ValueError(
                f"layout {self.name!r} expects {self.num_views} views, the targets have {maps.valid.shape[1]}"
            )
        pooled = _masked_pool(maps, self.view_tokens, self.min_valid_fraction)

        def tile(tensor: Tensor, width_dim: int) -> Tensor:  # [B, V, h, w, ...] -> [B, frames, h, w * n, ...]
            return torch.stack([torch.cat([tensor[:, v] for v in frame], dim=width_dim) for frame in self.frames], dim=1)

        return TargetMaps(
            semantic=tile(pooled.semantic, -2),
            depth=tile(pooled.depth, -1),
            alpha=tile(pooled.alpha, -1),
            valid=tile(pooled.valid, -1),
        )


def _masked_pool(maps: TargetMaps, size: tuple[int, int], min_valid_fraction: float) -> TargetMaps:
    batch, views = maps.valid.shape[:2]
    mask = maps.valid.flatten(0, 1)[:, None].float()  # [BV, 1, G, G]
    stacked = torch.cat(
        [maps.semantic.flatten(0, 1).permute(0, 3, 1, 2), maps.depth.flatten(0, 1)[:, None], maps.alpha.flatten(0, 1)[:, None]],
        dim=1,
    )  # [BV, C + 2, G, G]
    fraction = F.adaptive_avg_pool2d(mask, size)
    summed = F.adaptive_avg_pool2d(stacked * mask, size)
    valid = fraction >= min_valid_fraction - 1e-6
    mean = torch.where(valid, summed / fraction.clamp(min=1e-6), 0.0)
    mean = mean.unflatten(0, (batch, views))  # [B, V, C + 2, h, w]
    return TargetMaps(
        semantic=mean[:, :, :-2].permute(0, 1, 3, 4, 2),
        depth=mean[:, :, -2],
        alpha=mean[:, :, -1],
        valid=valid[:, 0].unflatten(0, (batch, views)),
    )


def fastwam_layout(num_views: int = 2, image_size: tuple[int, int] = (224, 448), token_stride: int = 32) -> TokenLayout:
    """FastWAM: the cameras side by side in one image (224 x 448 for two), one token
    per 32 x 32 pixels (Wan2.2 VAE 16x, patch 2), so 7 x 14 tokens and 7 x 7 per view."""
    height, width = image_size
    if height % token_stride or width % (token_stride * num_views):
        raise ValueError(f"image {image_size} does not split into {num_views} views of {token_stride}-px tokens")
    view_tokens = (height // token_stride, width // token_stride // num_views)
    return TokenLayout("fastwam", (tuple(range(num_views)),), view_tokens)


def cosmos_layout(num_views: int = 2, view_tokens: tuple[int, int] = (14, 14)) -> TokenLayout:
    """Cosmos Policy: each camera its own latent frame of 14 x 14 tokens (224 px,
    Wan2.1 VAE 8x, patch 2), in the policy's camera order (wrist, then third-person)."""
    return TokenLayout("cosmos", tuple((v,) for v in range(num_views)), view_tokens)


LAYOUTS = {"fastwam": fastwam_layout, "cosmos": cosmos_layout}


def make_layout(name: str, num_views: int = 2) -> TokenLayout:
    if name not in LAYOUTS:
        raise ValueError(f"unknown layout {name!r}; expected one of {sorted(LAYOUTS)}")
    return LAYOUTS[name](num_views=num_views)
