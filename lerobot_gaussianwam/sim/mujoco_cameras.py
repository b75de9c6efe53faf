"""Exact cameras, depth and segmentation from any MuJoCo model (LIBERO's included).

MuJoCo cameras look down their -z axis with y up; the project's extrinsics are
OpenCV camera-from-world (x right, y down, z forward), so the camera frame is
flipped about its x axis. ``mujoco.Renderer`` returns images with row 0 at the
top and depth as z-depth in metres, matching the teacher's conventions.
"""

from __future__ import annotations

import math
import os

import numpy as np

# MuJoCo picks its GL backend when first imported; headless machines need EGL
# (or OSMesa), and robosuite makes the same choice.
os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402

from .camera_views import CameraViews  # noqa: E402

_OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0])


def camera_id(model: mujoco.MjModel, name: str) -> int:
    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
    if cam < 0:
        names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
        raise ValueError(f"no camera named {name!r} in the model; it has {names}")
    return cam


def camera_intrinsics(model: mujoco.MjModel, cam: int, height: int, width: int) -> np.ndarray:  # [3, 3]
    """Pinhole intrinsics of a MuJoCo camera rendered at height x width (square pixels,
    vertical field of view ``cam_fovy``, principal point at the image centre)."""
    if np.any(model.cam_sensorsize[cam] > 0):
        raise ValueError("cameras with an explicit sensor size are not supported; use fovy cameras")
    focal = 0.5 * height / math.tan(math.radians(model.cam_fovy[cam]) / 2)
    return np.array([[focal, 0.0, width / 2], [0.0, focal, height / 2], [0.0, 0.0, 1.0]])


def camera_extrinsics(data: mujoco.MjData, cam: int) -> np.ndarray:  # [3, 4]
    """OpenCV camera-from-world [R | t] of a camera at the data's current pose."""
    camera_to_world = data.cam_xmat[cam].reshape(3, 3) @ _OPENGL_TO_OPENCV
    rotation = camera_to_world.T
    translation = -rotation @ data.cam_xpos[cam]
    return np.concatenate([rotation, translation[:, None]], axis=1)


class CameraRenderer:
    """Renders RGB, z-depth and geom segmentation from named cameras."""

    def __init__(self, model: mujoco.MjModel, height: int, width: int) -> None:
        self.model, self.height, self.width = model, height, width
        self._renderer = mujoco.Renderer(model, height, width)
        self._far = model.vis.map.zfar * model.stat.extent

    def close(self) -> None:
        self._renderer.close()

    def __enter__(self) -> "CameraRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def render(self, data: mujoco.MjData, camera_names: tuple[str, ...] | list[str]) -> CameraViews:
        r = self._renderer
        rgb, depth, seg, intr, extr = [], [], [], [], []
        for name in camera_names:
            cam = camera_id(self.model, name)
            r.update_scene(data, camera=cam)
            rgb.append(r.render().copy())
            r.enable_depth_rendering()
            r.update_scene(data, camera=cam)
            z = r.render().astype(np.float32)
            r.disable_depth_rendering()
            r.enable_segmentation_rendering()
            r.update_scene(data, camera=cam)
            ids = r.render()[..., 0].astype(np.int32)  # (object id, object type); ids of geoms
            r.disable_segmentation_rendering()
            missing = (ids < 0) | (z >= 0.999 * self._far)
            depth.append(np.where(missing, np.nan, z).astype(np.float32))
            seg.append(np.where(missing, -1, ids))
            intr.append(camera_intrinsics(self.model, cam, self.height, self.width))
            extr.append(camera_extrinsics(data, cam))
        return CameraViews(
            camera_names=tuple(camera_names),
            rgb=np.stack(rgb),
            depth=np.stack(depth),
            segmentation=np.stack(seg),
            intrinsics=np.stack(intr).astype(np.float32),
            extrinsics=np.stack(extr).astype(np.float32),
        )
