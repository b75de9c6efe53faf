"""camera: the agentview camera's orbit, elevation, distance and field of view."""

from __future__ import annotations

import math

import numpy as np

from .protocol import AGENTVIEW, LiberoPerturbation


def look_rotation(forward: np.ndarray, up_hint: np.ndarray) -> np.ndarray:
    """MuJoCo camera frame (x right, y up, looking along -z) as a world rotation matrix."""
    z = -forward / np.linalg.norm(forward)
    x = np.cross(up_hint, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def rotmat_to_wxyz(rotation: np.ndarray) -> np.ndarray:
    import mujoco

    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, rotation.reshape(-1))
    return quat


class CameraPerturbation(LiberoPerturbation):
    """Orbits the agentview camera about the point it looks at on the table (azimuth up
    to 10 deg x level, elevation up to 4 deg x level), moves it closer or farther (up to
    6% x level) and changes its field of view (up to 3 deg x level)."""

    name = "camera"

    def apply(self, sim) -> None:
        model, data = sim.model, sim.data
        cam = model.camera(AGENTVIEW).id
        if model.cam_bodyid[cam] != 0:
            raise ValueError("the agentview camera is expected in the world body")
        position = data.cam_xpos[cam].copy()
        forward = -data.cam_xmat[cam].reshape(3, 3)[:, 2]
        distance = (position[2] - object_height(model, data)) / max(-forward[2], 1e-3)
        pivot = position + distance * forward
        s, rng = self.level, self.rng
        azimuth = math.radians(10.0 * s) * rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 1.0)
        elevation = math.radians(4.0 * s) * rng.uniform(-1.0, 1.0)
        scale = 1.0 + 0.06 * s * rng.uniform(-1.0, 1.0)
        offset = position - pivot
        radius, heading = np.linalg.norm(offset[:2]), math.atan2(offset[1], offset[0]) + azimuth
        pitch = math.atan2(offset[2], radius) + elevation
        length = np.linalg.norm(offset) * scale
        new_offset = length * np.array(
            [math.cos(pitch) * math.cos(heading), math.cos(pitch) * math.sin(heading), math.sin(pitch)]
        )
        new_position = pivot + new_offset
        rotation = look_rotation(pivot - new_position, np.array([0.0, 0.0, 1.0]))
        self.set_model("cam_pos", cam, new_position)
        self.set_model("cam_quat", cam, rotmat_to_wxyz(rotation))
        self.set_model("cam_fovy", cam, float(model.cam_fovy[cam]) + 3.0 * s * rng.uniform(-1.0, 1.0))


def object_height(model, data) -> float:
    """Median height of the free (task) objects: the surface the camera looks at."""
    import mujoco

    heights = [
        data.qpos[model.jnt_qposadr[j] + 2]
        for j in range(model.njnt)
        if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE
    ]
    return float(np.median(heights)) if heights else 0.0
