"""Cosmos Policy's LIBERO sequence: nine latent frames, one item each.

The pixel video is 1 blank frame, then each item as 4 identical frames (the Wan
VAE's first latent frame is pixel frame 0, every further one 4 pixel frames), at
224 x 224: 33 frames -> latents [16, 9, 28, 28]. Vector items (proprio, the
action chunk, the value) are encoded as blank images and their latent frame is
then overwritten with the vector tiled over its C x H x W values; the model's
vector is read back as the mean of those copies.
"""

from __future__ import annotations

import torch
from torch import Tensor

# Latent frame of every item.
BLANK, PROPRIO, WRIST, AGENTVIEW, ACTION, FUTURE_PROPRIO, FUTURE_WRIST, FUTURE_AGENTVIEW, VALUE = range(9)
NUM_LATENT_FRAMES = 9
# Clean conditioning frames (no noise, timestep 0, no loss): the blank frame and the current observation.
NUM_CONDITION_FRAMES = 4
PIXEL_FRAMES_PER_ITEM = 4  # the VAE's temporal stride
BLANK_PIXEL = -1.0  # a black image in the VAE's [-1, 1] range
VALUE_KEY = "value_target"  # the value target of a training sample, [B] in [-1, 1] (the cosmos_value step adds it)


def pixel_video(
    images: dict[int, Tensor],  # latent frame -> [B, 3, H, W] in [-1, 1]
    latent_frames: int = NUM_LATENT_FRAMES,
) -> Tensor:  # [B, 3, 1 + 4 (latent_frames - 1), H, W]
    """The pixel video whose latents put ``images[f]`` in latent frame f and a black
    image everywhere else (the blank first frame, the vector items, and the frames
    not given: at inference, the future)."""
    first = next(iter(images.values()))
    blank = torch.full_like(first, BLANK_PIXEL)
    frames = [blank]
    for frame in range(1, latent_frames):
        image = images.get(frame, blank)
        if image.shape != first.shape:
            raise ValueError(
                f"the image of latent frame {frame} has shape {list(image.shape)}, expected {list(first.shape)}"
            )
        frames += [image] * PIXEL_FRAMES_PER_ITEM
    return torch.stack(frames, dim=2)


def inject_vector(
    latents: Tensor,  # [B, C, T, H, W]
    frame: int,
    vector: Tensor,  # [B, N], N <= C * H * W
) -> Tensor:
    """``latents`` with frame ``frame`` replaced by ``vector`` tiled over its C x H x W
    values in (C, H, W) order (the last copy cut short)."""
    batch, channels, _, height, width = latents.shape
    size = channels * height * width
    if vector.ndim != 2 or vector.shape[0] != batch or vector.shape[1] > size:
        raise ValueError(f"a vector for latent frame {frame} must be [{batch}, <= {size}], got {list(vector.shape)}")
    copies = -(-size // vector.shape[1])
    tiled = vector.repeat(1, copies)[:, :size].reshape(batch, channels, height, width)
    out = latents.clone()
    out[:, :, frame] = tiled.to(latents.dtype)
    return out


def read_vector(
    latents: Tensor,  # [B, C, T, H, W]
    frame: int,
    length: int,
) -> Tensor:  # [B, length]
    """The mean of the whole copies of a vector of ``length`` tiled into frame ``frame``."""
    batch = latents.shape[0]
    flat = latents[:, :, frame].reshape(batch, -1)
    copies = flat.shape[1] // length
    if copies < 1:
        raise ValueError(f"latent frame {frame} holds {flat.shape[1]} values, fewer than a vector of {length}")
    return flat[:, : copies * length].reshape(batch, copies, length).mean(dim=1)
