"""What a simulator's cameras saw at one instant: the record the simulator teacher and the
stored channels read. Apart from the renderer, so that reading it loads no simulator."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class CameraViews:
    """What the simulator teacher needs from V cameras at one instant."""

    camera_names: tuple[str, ...]
    rgb: np.ndarray  # [V, H, W, 3] uint8
    depth: np.ndarray  # [V, H, W] float32 z-depth in metres, NaN where no geometry
    segmentation: np.ndarray  # [V, H, W] int32 geom id, -1 where no geometry
    intrinsics: np.ndarray  # [V, 3, 3] float32, pixels
    extrinsics: np.ndarray  # [V, 3, 4] float32, OpenCV camera-from-world
