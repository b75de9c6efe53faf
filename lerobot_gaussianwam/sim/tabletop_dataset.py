"""A small LeRobotDataset recorded from the tabletop scene, with Gaussian targets.

Each episode places the objects from its own seed and pushes the red box along
a scripted straight line with a mocap target: ``action`` is the commanded
displacement (xyz, three zero rotation channels, a zero gripper), and
``observation.state`` is the box pose (position, axis-angle) and a zero
gripper pair, like a LIBERO arm's 8-D state. Both cameras are stored as
``observation.images.*``; the simulator teacher's targets, composed to
FastWAM's token grid, are stored per frame as ``observation.gaussian.*``, and
the teacher's own maps (the direct 2D baseline's targets) as ``observation.teacher2d.*``.
The simulator's per-camera depth, segmentation and cameras are stored beside the
dataset (``sim_channels.write_sim_episode``), for the preprocessing pass's sim teacher.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import draccus
import numpy as np
import torch

from ..commands import reported_user_errors
from ..distillation import DIRECT_TARGET_KEYS, TARGET_KEYS
from ..config_errors import check_number, reported_config_errors
from ..files import atomic_directory
from ..gaussian_field.config import TeacherConfig
from ..policies.gaussianwam_fastwam.configuration_gaussianwam_fastwam import fastwam_layout
from ..gaussian_field.layout import TokenLayout
from ..gaussian_field.pipeline import GaussianTeacher
from ..gaussian_field.targets import TargetMaps
from ..sim_channels import write_sim_episode
from ..teachers.sim import sim_teacher_inputs
from . import DATASET_KIND
from .mujoco_cameras import CameraRenderer, mujoco
from .tabletop import CAMERAS, tabletop_xml

FPS = 10


def camera_keys() -> list[str]:
    return [f"observation.images.{name}" for name in CAMERAS]


def _mocap_scene(seed: int) -> tuple[mujoco.MjModel, mujoco.MjData]:
    """The tabletop with the red box welded to a mocap body that the script moves."""
    xml = (
        tabletop_xml(seed)
        .replace("<worldbody>", '<worldbody><body name="pusher" mocap="true" pos="0 0 1"/>', 1)
        .replace("</worldbody>", '</worldbody><equality><weld body1="pusher" body2="red_box"/></equality>', 1)
    )
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    box = model.body("red_box").id
    mujoco.mj_forward(model, data)
    data.mocap_pos[0] = data.xpos[box]
    data.mocap_quat[0] = data.xquat[box]
    mujoco.mj_forward(model, data)
    return model, data


def _box_state(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:  # [8]
    box = model.body("red_box").id
    axis_angle = np.zeros(3)
    mujoco.mju_quat2Vel(axis_angle, data.xquat[box], 1.0)
    return np.concatenate([data.xpos[box], axis_angle, np.zeros(2)]).astype(np.float32)


def dataset_features(
    image_size: int, layout: TokenLayout, feature_dim: int, with_targets: bool = False, videos: bool = False
) -> dict:
    frames, height, width = layout.token_grid
    grid = (frames, height, width)
    features = {
        f"observation.images.{name}": {
            "dtype": "video" if videos else "image",
            "shape": (image_size, image_size, 3),
            "names": ["height", "width", "channels"],
        }
        for name in CAMERAS
    }
    features["observation.state"] = {"dtype": "float32", "shape": (8,), "names": None}
    features["action"] = {"dtype": "float32", "shape": (7,), "names": None}
    if not with_targets:
        return features
    features[TARGET_KEYS["semantic"]] = {"dtype": "float32", "shape": (*grid, feature_dim), "names": None}
    for name in ("depth", "alpha", "valid"):
        features[TARGET_KEYS[name]] = {"dtype": "float32", "shape": grid, "names": None}
    features[DIRECT_TARGET_KEYS["semantic"]] = {"dtype": "float32", "shape": (*grid, feature_dim), "names": None}
    for name in ("depth", "valid"):
        features[DIRECT_TARGET_KEYS[name]] = {"dtype": "float32", "shape": grid, "names": None}
    return features


def record_tabletop_dataset(
    root: str | Path,
    repo_id: str = "local/tabletop",
    num_episodes: int = 2,
    episode_length: int = 12,
    image_size: int = 224,
    teacher_config: TeacherConfig | None = None,
    with_targets: bool = False,
    videos: bool = False,
):
    """Render, fit the teacher on every frame (unless ``with_targets`` is off: then
    the targets come from the preprocessing pass), and write the dataset at ``root``;
    the cameras as PNG frames, or with ``videos`` as MP4 files like the Hub's LIBERO.
    The dataset appears at ``root`` whole, or not at all; ``root`` must be new (or
    an empty directory). Returns its metadata."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    with atomic_directory(Path(root), DATASET_KIND, flag="--root") as staging:
        _record(staging, repo_id, num_episodes, episode_length, image_size, teacher_config, with_targets, videos)
    return LeRobotDatasetMetadata(repo_id, root=root)


def _record(
    root: Path,
    repo_id: str,
    num_episodes: int,
    episode_length: int,
    image_size: int,
    teacher_config: TeacherConfig | None,
    with_targets: bool,
    videos: bool,
) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root.rmdir()  # LeRobotDataset.create makes the dataset's root itself
    teacher = GaussianTeacher(teacher_config or TeacherConfig())
    # The views in sorted camera order, as FastWAM tiles them (CAMERAS is sorted).
    layout = fastwam_layout(camera_keys(), image_size=(image_size, image_size * len(CAMERAS)))
    dataset = LeRobotDataset.create(
        repo_id=repo_id,
        fps=FPS,
        root=root,
        robot_type="tabletop_pusher",
        use_videos=videos,
        features=dataset_features(image_size, layout, teacher.config.feature_dim, with_targets, videos),
    )
    for episode in range(num_episodes):
        model, data = _mocap_scene(seed=episode)
        direction = np.random.default_rng(episode).normal(size=2)
        step = np.append(0.012 * direction / np.linalg.norm(direction), 0.0)
        frames, views = [], []
        with CameraRenderer(model, image_size, image_size) as renderer:
            for _ in range(episode_length):
                views.append(renderer.render(data, CAMERAS))
                state = _box_state(model, data)
                data.mocap_pos[0] = data.mocap_pos[0] + step
                for _ in range(10):
                    mujoco.mj_step(model, data)
                action = np.concatenate([step / 0.012, np.zeros(4)]).astype(np.float32)
                frames.append((state, action))
        if with_targets:
            inputs = [sim_teacher_inputs(v, teacher.config.feature_dim) for v in views]
            result = teacher(**{key: torch.cat([i[key] for i in inputs]) for key in inputs[0]})
            targets, direct = result.token_targets(layout)
        for t, (view, (state, action)) in enumerate(zip(views, frames)):
            frame = {f"observation.images.{name}": view.rgb[v] for v, name in enumerate(CAMERAS)}
            frame["observation.state"] = state
            frame["action"] = action
            frame["task"] = "push the red box"
            if with_targets:
                frame.update(_target_columns(targets, direct, t))
            dataset.add_frame(frame)
        dataset.save_episode()
        first = dataset.meta.total_frames - len(views)
        write_sim_episode(root, episode, first, views, camera_keys())
    dataset.finalize()


def _target_columns(targets: TargetMaps, direct: TargetMaps, t: int) -> dict:
    return {
        TARGET_KEYS["semantic"]: targets.semantic[t].numpy(),
        TARGET_KEYS["depth"]: targets.depth[t].numpy(),
        TARGET_KEYS["alpha"]: targets.alpha[t].numpy(),
        TARGET_KEYS["valid"]: targets.valid[t].float().numpy(),
        DIRECT_TARGET_KEYS["semantic"]: direct.semantic[t].numpy(),
        DIRECT_TARGET_KEYS["depth"]: direct.depth[t].numpy(),
        DIRECT_TARGET_KEYS["valid"]: direct.valid[t].float().numpy(),
    }


@dataclass
class RecordConfig:
    root: Path = Path("outputs/tabletop_dataset")
    repo_id: str = "local/tabletop"
    num_episodes: int = 2
    episode_length: int = 12
    image_size: int = 224
    # Also store the targets as dataset columns (by default the preprocessing pass caches them).
    with_targets: bool = False
    teacher: TeacherConfig = field(default_factory=TeacherConfig)

    def __post_init__(self) -> None:
        with reported_config_errors():
            for name in ("num_episodes", "episode_length", "image_size"):
                check_number(f"--{name}", getattr(self, name), low=1, integer=True)


def main(argv: list[str] | None = None) -> None:
    with reported_user_errors("lerobot-gaussianwam-tabletop"):
        config = draccus.parse(RecordConfig, args=argv)
        dataset = record_tabletop_dataset(
            config.root,
            config.repo_id,
            config.num_episodes,
            config.episode_length,
            config.image_size,
            config.teacher,
            config.with_targets,
        )
    what = "with Gaussian targets" if config.with_targets else "with simulator channels for the teacher"
    print(f"wrote {dataset.total_episodes} episodes, {dataset.total_frames} frames {what} to {config.root}")


if __name__ == "__main__":
    main()
