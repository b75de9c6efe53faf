"""A small LeRobotDataset recorded from the tabletop scene, for the preprocessing pass.

Each episode places the objects from its own seed and pushes the red box along
a scripted straight line with a mocap target: ``action`` is the commanded
displacement (xyz, three zero rotation channels, a zero gripper), and
``observation.state`` is the box pose (position, axis-angle) and a zero
gripper pair, like a LIBERO arm's 8-D state. Both cameras are stored as
``observation.images.*``. The simulator's per-camera depth, segmentation and
cameras are stored beside the dataset (``sim_channels.write_sim_episode``), for
the preprocessing pass's sim teacher, which makes the targets.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..commands import DatasetArgs, parse_command, reported_user_errors
from ..config_errors import check_number, reported_config_errors
from ..files import atomic_directory
from ..sim_channels import write_sim_episode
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


def dataset_features(image_size: int, videos: bool = False) -> dict:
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
    return features


def record_tabletop_dataset(
    root: str | Path,
    repo_id: str = "local/tabletop",
    num_episodes: int = 2,
    episode_length: int = 12,
    image_size: int = 224,
    videos: bool = False,
):
    """Render and write the dataset at ``root``, the simulator's channels beside it; the
    cameras as PNG frames, or with ``videos`` as MP4 files like the Hub's LIBERO.
    The dataset appears at ``root`` whole, or not at all; ``root`` must be new (or
    an empty directory). Returns its metadata."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    with atomic_directory(Path(root), DATASET_KIND, flag="--dataset.root") as staging:
        _record(staging, repo_id, num_episodes, episode_length, image_size, videos)
    return LeRobotDatasetMetadata(repo_id, root=root)


def _record(
    root: Path,
    repo_id: str,
    num_episodes: int,
    episode_length: int,
    image_size: int,
    videos: bool,
) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root.rmdir()  # LeRobotDataset.create makes the dataset's root itself
    dataset = LeRobotDataset.create(
        repo_id=repo_id,
        fps=FPS,
        root=root,
        robot_type="tabletop_pusher",
        use_videos=videos,
        features=dataset_features(image_size, videos),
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
        for view, (state, action) in zip(views, frames):
            frame = {f"observation.images.{name}": view.rgb[v] for v, name in enumerate(CAMERAS)}
            frame["observation.state"] = state
            frame["action"] = action
            frame["task"] = "push the red box"
            dataset.add_frame(frame)
        dataset.save_episode()
        first = dataset.meta.total_frames - len(views)
        write_sim_episode(root, episode, first, views, camera_keys())
    dataset.finalize()


COMMAND = "lerobot-gaussianwam-tabletop"
# Former flag names, still taken.
RENAMED_FLAGS = {"root": "dataset.root", "repo_id": "dataset.repo_id"}


@dataclass
class TabletopDatasetArgs(DatasetArgs):
    repo_id: str = "local/tabletop"
    root: Path | None = Path("outputs/tabletop_dataset")


@dataclass
class RecordConfig:
    """Record a tabletop LeRobotDataset with the simulator's channels for the sim teacher."""

    dataset: TabletopDatasetArgs = field(default_factory=TabletopDatasetArgs)
    num_episodes: int = 2
    episode_length: int = 12
    image_size: int = 224

    def __post_init__(self) -> None:
        with reported_config_errors():
            for name in ("num_episodes", "episode_length", "image_size"):
                check_number(f"--{name}", getattr(self, name), low=1, integer=True)
            self.dataset.check_rooted("record the dataset into")


def main(argv: list[str] | None = None) -> None:
    with reported_user_errors(COMMAND):
        config = parse_command(COMMAND, RecordConfig, argv, renamed=RENAMED_FLAGS)
        dataset = record_tabletop_dataset(
            config.dataset.root,
            config.dataset.repo_id,
            config.num_episodes,
            config.episode_length,
            config.image_size,
        )
    print(
        f"wrote {dataset.total_episodes} episodes, {dataset.total_frames} frames with simulator channels "
        f"for the teacher to {config.dataset.root}"
    )


if __name__ == "__main__":
    main()
