"""Geometric image transforms as affine maps, and the targets moved with them.

A warp ``theta`` [..., 2, 3] maps a point of a transformed image to the point of the
original image it shows, both in normalised coordinates: x to the right, y down,
-1 and 1 at the outer edges of the first and last pixels (torch's
``align_corners=False``, what ``torch.nn.functional.affine_grid`` takes). The
transforms an augmentation applies one after another are its stages, built from the
same numbers that move its images.

The targets sit on a token grid whose cells tile the image, so a cell's target in
the transformed image is the original target map sampled at the point its centre
shows: bilinearly for values, and the valid mask is 1 only where every cell the
sample touches is valid and the point lies inside the image at every stage of the
transform (a transform never interpolates a cell into validity, and what it brings
in from outside, a rotation's black corners included, is invalid). A transform is a
list of stages, one warp per step in the order they are applied.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from ..gaussian_field.layout import TokenLayout

# A sample touching an invalid cell reads below this (bilinear weights sum to 1).
_ALL_VALID = 1.0 - 1e-4


def identity_warp(batch: int, device: torch.device | None = None) -> Tensor:  # [B, 2, 3]
    return torch.eye(2, 3, device=device).expand(batch, 2, 3).clone()


def crop_warp(
    top: Tensor,  # [B] first row of the crop, pixels
    left: Tensor,  # [B] first column, pixels
    height: Tensor | float,  # [B] or one: rows of the crop
    width: Tensor | float,  # [B] or one: columns
    image_size: tuple[int, int],  # (H, W) of the image cropped
) -> Tensor:  # [B, 2, 3]
    """A crop resized back to any size (``torchvision``'s ``resized_crop``): the output's
    edges are the crop's edges."""
    image_height, image_width = image_size
    top, left = torch.as_tensor(top, dtype=torch.float32), torch.as_tensor(left, dtype=torch.float32)
    height = torch.as_tensor(height, dtype=torch.float32).expand_as(top)
    width = torch.as_tensor(width, dtype=torch.float32).expand_as(left)
    theta = torch.zeros(len(top), 2, 3)
    theta[:, 0, 0] = width / image_width
    theta[:, 0, 2] = (2 * left + width) / image_width - 1
    theta[:, 1, 1] = height / image_height
    theta[:, 1, 2] = (2 * top + height) / image_height - 1
    return theta


def rotation_warp(
    degrees: Tensor,  # [B] counter-clockwise, as seen (y down), about the image centre
    image_size: tuple[int, int],  # (H, W)
) -> Tensor:  # [B, 2, 3]
    """``torchvision``'s ``rotate(image, degrees)`` (centre, no expansion). The rotation is
    in pixels, so a non-square image's normalised coordinates are scaled around it."""
    height, width = image_size
    angle = torch.deg2rad(torch.as_tensor(degrees, dtype=torch.float32))
    cos, sin = torch.cos(angle), torch.sin(angle)
    theta = torch.zeros(len(angle), 2, 3)
    # Output pixel offset (x, y) from the centre shows the original at (x cos - y sin, x sin + y cos).
    theta[:, 0, 0] = cos
    theta[:, 0, 1] = -sin * height / width
    theta[:, 1, 0] = sin * width / height
    theta[:, 1, 1] = cos
    return theta


def warp_view_maps(
    maps: Tensor,  # [N, C, h, w] one view's maps on its token grid
    valid: Tensor,  # [N, h, w] bool
    stages: Sequence[Tensor],  # each [N, 2, 3], in the order the transforms were applied
) -> tuple[Tensor, Tensor]:  # [N, C, h, w], [N, h, w] bool
    """Each cell of the transformed view reads the maps at the point its centre shows; it
    is valid only if that point lies inside the image at every stage (a crop's rotation
    brings in black corners though the original goes on) and every cell it reads is."""
    identity = torch.eye(2, 3).to(maps).expand(len(maps), 2, 3)
    grid = F.affine_grid(identity, list(maps.shape), align_corners=False)  # [N, h, w, 2]: the cell centres
    inside = torch.ones(grid.shape[:-1], dtype=torch.bool, device=maps.device)
    for stage in reversed(stages):  # from the output back, through each stage's input image
        stage = stage.to(maps)
        grid = torch.einsum("nij,nhwj->nhwi", stage[:, :, :2], grid) + stage[:, None, None, :, 2]
        inside &= (grid.abs() <= 1.0).all(-1)
    # Border padding: a point inside the image but beyond the last cell centre reads that cell.
    values = F.grid_sample(maps, grid, mode="bilinear", padding_mode="border", align_corners=False)
    touched = F.grid_sample(valid[:, None].to(maps), grid, mode="bilinear", padding_mode="border", align_corners=False)
    return values, (touched[:, 0] >= _ALL_VALID) & inside


def warp_targets(
    targets: dict[str, Tensor],  # semantic [B, F, h, w, C]; depth, alpha [B, F, h, w]; valid [B, F, h, w] bool
    stages: Sequence[Tensor],  # each [B, V, 2, 3], one per view of the layout (its camera order)
    layout: TokenLayout,
) -> dict[str, Tensor]:
    """The targets on the token grid of images transformed by ``stages`` (applied in that
    order), view by view (a view's tokens are its block of the layout's grid); invalid
    cells hold 0."""
    batch = targets["valid"].shape[0]
    for stage in stages:
        if stage.shape != (batch, layout.num_views, 2, 3):
            raise ValueError(
                f"image warps have shape {list(stage.shape)}, expected {[batch, layout.num_views, 2, 3]} "
                f"(one per sample and view of layout {layout.name!r})"
            )
    names = [name for name in ("semantic", "depth", "alpha") if name in targets]
    out = {name: torch.zeros_like(targets[name], dtype=torch.float32) for name in names}
    out["valid"] = torch.zeros_like(targets["valid"], dtype=torch.bool)
    for view in range(layout.num_views):
        frame, columns = layout.view_cells(view)
        stacked = torch.cat([_channels_first(targets[name][:, frame, :, columns]) for name in names], dim=1)
        valid = targets["valid"][:, frame, :, columns].bool()
        values, moved_valid = warp_view_maps(stacked.float(), valid, [stage[:, view] for stage in stages])
        start = 0
        for name in names:
            count = targets[name].shape[-1] if name == "semantic" else 1
            part = values[:, start : start + count]
            part = part.permute(0, 2, 3, 1) if name == "semantic" else part[:, 0]
            out[name][:, frame, :, columns] = torch.where(
                moved_valid[..., None] if name == "semantic" else moved_valid, part, 0.0
            )
            start += count
        out["valid"][:, frame, :, columns] = moved_valid
    return out


def _channels_first(tensor: Tensor) -> Tensor:  # [N, h, w, C] -> [N, C, h, w]; [N, h, w] -> [N, 1, h, w]
    return tensor.permute(0, 3, 1, 2) if tensor.ndim == 4 else tensor[:, None]
