"""A small tabletop scene built in code: floor, table, coloured objects, two cameras.

It stands in for a robot workspace wherever the project needs real rendered
multi-view data with exact geometry and no downloaded assets (the demo, the
tests, the benchmarks).
"""

from __future__ import annotations

import numpy as np

from .mujoco_cameras import mujoco

CAMERAS = ("front", "side")
# Where each camera stands; all of them look at the table's centre.
CAMERA_POSITIONS = {"front": (0.0, -0.95, 1.05), "side": (0.75, -0.45, 0.9)}
TABLE_HEIGHT = 0.4

_OBJECTS = (
    ("red_box", "box", "0.05 0.05 0.05", "0.85 0.15 0.15 1"),
    ("green_ball", "sphere", "0.05", "0.2 0.75 0.25 1"),
    ("blue_can", "cylinder", "0.04 0.07", "0.2 0.35 0.9 1"),
    ("yellow_bar", "capsule", "0.025 0.08", "0.9 0.8 0.2 1"),
)


def _look_at_xyaxes(position: np.ndarray, target: np.ndarray) -> str:
    """MuJoCo ``xyaxes`` of a camera at ``position`` looking at ``target`` (world z up)."""
    forward = target - position
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return " ".join(f"{v:.6f}" for v in (*right, *up))


def tabletop_xml(seed: int = 0, camera_positions: dict[str, tuple[float, float, float]] = CAMERA_POSITIONS) -> str:
    """MJCF of the scene; ``seed`` places the objects on the table, ``camera_positions``
    names the cameras and says where they stand."""
    rng = np.random.default_rng(seed)
    top = TABLE_HEIGHT
    bodies = []
    for name, kind, size, rgba in _OBJECTS:
        x, y = rng.uniform(-0.22, 0.22), rng.uniform(-0.15, 0.15)
        yaw = rng.uniform(0, 180)
        euler = "90 0 0" if kind == "capsule" else f"0 0 {yaw:.1f}"
        lift = {"box": 0.05, "sphere": 0.05, "cylinder": 0.07, "capsule": 0.025}[kind]
        bodies.append(
            f'<body name="{name}" pos="{x:.4f} {y:.4f} {top + lift + 0.001:.4f}" euler="{euler}">'
            f'<freejoint/><geom name="{name}" type="{kind}" size="{size}" rgba="{rgba}" mass="0.1"/></body>'
        )
    target = np.array([0.0, 0.0, top])
    cameras = []
    for name, position in camera_positions.items():
        xyaxes = _look_at_xyaxes(np.array(position), target)
        cameras.append(f'<camera name="{name}" pos="{" ".join(map(str, position))}" xyaxes="{xyaxes}" fovy="50"/>')
    return f"""
<mujoco model="tabletop">
  <visual><global offwidth="640" offheight="640"/><quality shadowsize="1024"/></visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" width="256" height="256" rgb1=".55 .55 .6" rgb2=".4 .4 .45"/>
    <material name="floor" texture="grid" texrepeat="6 6"/>
    <material name="wood" rgba=".6 .45 .3 1"/>
  </asset>
  <worldbody>
    <light pos="0.3 -0.3 2.0" dir="-0.1 0.1 -1" diffuse=".8 .8 .8"/>
    <light pos="-1 1 2.5" dir="0.3 -0.3 -1" diffuse=".3 .3 .3" castshadow="false"/>
    <geom name="floor" type="plane" size="1.6 1.6 0.1" material="floor"/>
    <geom name="table_top" type="box" pos="0 0 {top - 0.02}" size="0.4 0.3 0.02" material="wood"/>
    <geom name="table_leg" type="box" pos="0 0 {(top - 0.04) / 2}" size="0.05 0.05 {(top - 0.04) / 2}" material="wood"/>
    {"".join(bodies)}
    {"".join(cameras)}
  </worldbody>
</mujoco>"""


def make_tabletop(
    seed: int = 0, camera_positions: dict[str, tuple[float, float, float]] = CAMERA_POSITIONS
) -> tuple[mujoco.MjModel, mujoco.MjData]:
    model = mujoco.MjModel.from_xml_string(tabletop_xml(seed, camera_positions))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data
