"""Image frames: how a source's pictures relate to the view of the camera they come from.

Three kinds of source declare their frame, each once:

- a dataset, by its simulator channels' ``image_flip`` (``SimChannels.image_frame``):
  lerobot's LIBERO images are the left-right mirror of the simulator's cameras;
- a teacher, by its module's ``MAP_FRAME``: ``CAMERA`` for maps of the physical camera
  (the simulator's depth and segmentation), ``OF_ITS_IMAGES`` for maps of whatever
  images it is given (VGGT, CLIP);
- a policy, by the flips it applies to the dataset's images before its network sees
  them (Cosmos Policy's ``flip_images``: the released checkpoint saw LIBERO mirrored).

Every conversion between two frames goes through ``convert`` (tensors and arrays alike:
maps, token grids, pictures) or, for the warps the targets follow through an
augmentation, ``ImageFrame.warp``. A frame is a set of flips of the camera's view, so
the change from one frame to another is a frame too (the flips that differ).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

# Where a layout keeps its rows and columns: (height_dim, width_dim).
MAPS = (-2, -1)  # [..., H, W]: depth, alpha, valid, images [..., 3, H, W], feature maps [..., C, H, W]
CHANNELS_LAST = (-3, -2)  # [..., H, W, C]: semantic targets, token grids [..., h, w, D], pictures [H, W, 3]


@dataclass(frozen=True)
class ImageFrame:
    """A picture's relation to its camera's view: mirrored left-right, upside down, or both
    (a half turn). ``ImageFrame()`` is the camera's own view."""

    mirrored: bool = False
    upside_down: bool = False

    def then(self, flips: "ImageFrame") -> "ImageFrame":
        """This frame's pictures with ``flips`` applied after."""
        return ImageFrame(self.mirrored != flips.mirrored, self.upside_down != flips.upside_down)

    def change_to(self, other: "ImageFrame") -> "ImageFrame":
        """The flips that take pictures in this frame to ``other`` (flips are their own inverse)."""
        return self.then(other)

    def apply(self, x: Tensor | np.ndarray, dims: tuple[int, int] = MAPS) -> Tensor | np.ndarray:
        """``x`` with this frame's flips applied, its rows along ``dims[0]``, columns along ``dims[1]``."""
        axes = [dim for dim, flipped in zip(dims, (self.upside_down, self.mirrored)) if flipped]
        if not axes:
            return x
        if isinstance(x, np.ndarray):
            return np.flip(x, axis=tuple(axes))
        return x.flip(axes)

    def warp(self, batch: int, device: torch.device | None = None) -> Tensor:  # [B, 2, 3]
        """These flips as a warp stage of ``distillation.image_warp`` (normalised coordinates,
        output point -> source point; a flip is its own inverse)."""
        theta = torch.zeros(batch, 2, 3, device=device)
        theta[:, 0, 0] = -1.0 if self.mirrored else 1.0
        theta[:, 1, 1] = -1.0 if self.upside_down else 1.0
        return theta


CAMERA = ImageFrame()
MIRROR = ImageFrame(mirrored=True)
# A teacher's MAP_FRAME when its maps are of the images it is given, whatever their frame.
OF_ITS_IMAGES = "of its images"

_NAMES = {
    "none": CAMERA,
    "horizontal": MIRROR,
    "vertical": ImageFrame(upside_down=True),
    "both": ImageFrame(mirrored=True, upside_down=True),
}


def frame_named(name: str) -> ImageFrame:
    """``none``, ``horizontal``, ``vertical`` or ``both``: the flips a source's pictures carry."""
    if name not in _NAMES:
        raise ValueError(f"an image flip is one of {list(_NAMES)}, got {name!r}")
    return _NAMES[name]


def teacher_frame(declared: ImageFrame | str, images: ImageFrame) -> ImageFrame:
    """The frame of a teacher's maps, given its module's ``MAP_FRAME`` and the frame of the images it sees."""
    if declared == OF_ITS_IMAGES:
        return images
    if not isinstance(declared, ImageFrame):
        raise TypeError(f"a teacher's MAP_FRAME is an ImageFrame or {OF_ITS_IMAGES!r}, got {declared!r}")
    return declared


def convert(
    x: Tensor | np.ndarray, source: ImageFrame, target: ImageFrame, dims: tuple[int, int] = MAPS
) -> Tensor | np.ndarray:
    """``x``, a map or picture in ``source``'s frame, in ``target``'s (rows, columns along ``dims``)."""
    return source.change_to(target).apply(x, dims)
