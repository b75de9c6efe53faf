"""Where the teacher's per-view maps land on a policy's visual token grid.

A layout is the single place a policy reads its token grid from: each base
policy's config builds its own (camera order included), the preprocessing pass
composes targets with it, the targets step checks the cache against it and the
policy restores its hidden tokens to the same (frames, h, w) grid.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from .targets import TargetMaps


@dataclass(frozen=True)
class TokenLayout:
    """Views tiled left to right inside token frames.

    ``frames[f]`` lists the views (indices into ``cameras``, the policy's camera
    order) placed side by side in token frame f; each view occupies
    ``view_tokens`` = (h, w) tokens. Tokens are ordered (frame, row, column).
    ``cameras`` names the dataset key of every view (empty: views unnamed).
    """

    name: str
    frames: tuple[tuple[int, ...], ...]
    view_tokens: tuple[int, int]
    cameras: tuple[str, ...] = ()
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
        if self.cameras and (len(self.cameras) != len(views) or len(set(self.cameras)) != len(self.cameras)):
            raise ValueError(
                f"layout {self.name!r}: cameras {list(self.cameras)} must name its {len(views)} views once each"
            )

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

    def view_cells(self, view: int) -> tuple[int, slice]:
        """Where view ``view``'s tokens sit on the grid: its token frame and its columns there."""
        for frame, views in enumerate(self.frames):
            if view in views:
                width = self.view_tokens[1]
                slot = views.index(view)
                return frame, slice(slot * width, (slot + 1) * width)
        raise ValueError(f"layout {self.name!r} has views 0..{self.num_views - 1}, not {view}")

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
            return torch.stack(
                [torch.cat([tensor[:, v] for v in frame], dim=width_dim) for frame in self.frames], dim=1
            )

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
        [
            maps.semantic.flatten(0, 1).permute(0, 3, 1, 2),
            maps.depth.flatten(0, 1)[:, None],
            maps.alpha.flatten(0, 1)[:, None],
        ],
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


def tiled_layout(
    name: str,
    cameras: Sequence[str],
    image_size: tuple[int, int],  # (H, W) of the cameras side by side
    token_stride: int,
) -> TokenLayout:
    """The cameras side by side in one image of ``image_size``, each ``W / V`` wide,
    one token per ``token_stride`` x ``token_stride`` pixels: one token frame."""
    height, width = image_size
    views = len(cameras)
    if views == 0:
        raise ValueError(f"layout {name!r} needs at least one camera")
    if height < token_stride or width < token_stride * views:
        raise ValueError(
            f"image size {height}x{width} gives no token: {views} views of {token_stride}-px tokens "
            f"need at least {token_stride}x{token_stride * views}"
        )
    if height % token_stride or width % (token_stride * views):
        raise ValueError(
            f"image size {height}x{width} does not split into {views} views of {token_stride}-px tokens: "
            f"the height must be a multiple of {token_stride} and the width of {token_stride * views}"
        )
    view_tokens = (height // token_stride, width // token_stride // views)
    return TokenLayout(name, (tuple(range(views)),), view_tokens, tuple(cameras))


def layout_dict(layout: TokenLayout) -> dict:
    """The layout as recorded in a cache manifest (JSON types)."""
    return {
        "name": layout.name,
        "frames": [list(f) for f in layout.frames],
        "view_tokens": list(layout.view_tokens),
        "cameras": list(layout.cameras),
    }


def layout_from_dict(data: dict) -> TokenLayout:
    """The inverse of ``layout_dict``."""
    return TokenLayout(
        data["name"],
        tuple(tuple(f) for f in data["frames"]),
        tuple(data["view_tokens"]),
        tuple(data.get("cameras", ())),
    )
