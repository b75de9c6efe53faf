"""``lerobot-gaussianwam-cosmos-data``: Cosmos Policy's own LIBERO training data as one LeRobotDataset.

    lerobot-gaussianwam-cosmos-data --source=nvidia/LIBERO-Cosmos-Policy --suite=libero_object \\
        --dataset.root=outputs/libero_object_cosmos

The original trains on HDF5 files (``cosmos_policy/datasets/libero_dataset.py``):

- ``success_only/``: the demonstrations, one file per task named ``<instruction>_demo.hdf5``
  (words split on ``_``, restarting after a word containing ``SCENE``), groups
  ``data/demo_<i>`` with ``obs/agentview_rgb`` and ``obs/eye_in_hand_rgb`` (uint8
  [T, H, W, 3], or ``*_jpeg``: one JPEG byte array a frame), ``actions`` [T, 7] and
  ``robot_states`` [T, 9] = [gripper_qpos (2), eef_pos (3), eef_quat (4, x y z w)];
- ``all_episodes/``: policy rollouts, one file per episode, ``primary_images`` and
  ``wrist_images`` (or ``*_jpeg``), ``actions``, ``proprio`` (the same 9-D) and the
  attributes ``task_description`` and ``success``.

Every episode becomes one of the dataset's, with lerobot's LIBERO features: the images as
lerobot's LIBERO env gives them (the original's are the cameras' views, lerobot's their
mirror: ``image_frame``), the 8-D state [eef_pos, axis-angle, gripper_qpos] and the actions,
the instruction as its task, and the per-episode ``episode.rollout`` and ``episode.success``
flags (``rollouts``) that Cosmos Policy's value targets and sampling mix read. The
instructions' T5 embeddings (``t5_embeddings.pkl`` beside the demonstrations), when present,
are written as ``t5_embeddings.safetensors`` in the dataset's root for ``--policy.text_embeddings``.
"""

from __future__ import annotations

import io
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...config_errors import reported_config_errors
from ...commands import DatasetArgs, parse_command, reported_user_errors
from ...files import atomic_directory, check_output_directory
from ...image_frame import CAMERA, CHANNELS_LAST, MIRROR, convert
from ...sim.libero_format import episode_flags, libero_features, libero_state

DATA_REPO = "nvidia/LIBERO-Cosmos-Policy"
DEMONSTRATIONS, ROLLOUTS = "success_only", "all_episodes"
HDF5_SUFFIXES = (".h5", ".hdf5", ".he5")
EMBEDDINGS_PICKLE, EMBEDDINGS_FILE = "t5_embeddings.pkl", "t5_embeddings.safetensors"
CONVERTED_KIND = "converted Cosmos Policy dataset"
ORIGINAL_FRAME, LEROBOT_FRAME = CAMERA, MIRROR  # the original's images are the cameras' views; lerobot's mirror them
LIBERO_FPS = 20  # LIBERO's control rate (the original's loader hard-codes 16, which it does not use as a rate)


@dataclass
class Episode:
    task: str
    agentview: np.ndarray  # [T, H, W, 3] uint8, in the original's frame
    wrist: np.ndarray  # [T, H, W, 3] uint8
    actions: np.ndarray  # [T, 7]
    proprio: np.ndarray  # [T, 9]
    rollout: bool
    success: bool


def instruction_from_file_name(name: str) -> str:
    """``KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5`` -> ``turn on the stove``, as the original reads it."""
    words = []
    for word in Path(name).name[: -len("_demo.hdf5")].split("_"):
        words = [] if "SCENE" in word else [*words, word]
    return " ".join(words)


def lerobot_state(proprio: np.ndarray) -> np.ndarray:  # [T, 9] -> [T, 8]
    """The original's [gripper_qpos, eef_pos, eef_quat] as lerobot's LIBERO state [eef_pos, axis-angle, gripper_qpos]."""
    return libero_state(proprio[:, 2:5], proprio[:, 5:9], proprio[:, 0:2])


def _images(group, key: str) -> np.ndarray:  # [T, H, W, 3] uint8, raw or JPEG-decoded
    from PIL import Image

    if key in group:
        return np.asarray(group[key][()], dtype=np.uint8)
    if f"{key}_jpeg" in group:
        frames = []
        for encoded in group[f"{key}_jpeg"]:
            with Image.open(io.BytesIO(np.asarray(encoded, dtype=np.uint8).tobytes())) as image:
                frames.append(np.asarray(image.convert("RGB")))
        return np.stack(frames)
    raise ValueError(f"{group.file.filename}: {group.name} has neither {key!r} nor {key + '_jpeg'!r}")


def _hdf5_files(root: Path, suite: str | None) -> list[Path]:
    files = sorted(p for p in root.rglob("*") if p.suffix in HDF5_SUFFIXES and p.is_file())
    return [p for p in files if suite is None or suite in p.relative_to(root).as_posix()]


def demonstrations(root: Path, suite: str | None = None) -> Iterator[Episode]:
    import h5py

    for path in _hdf5_files(root, suite):
        task = instruction_from_file_name(path.name)
        with h5py.File(path, "r") as f:
            for name in sorted(f["data"], key=lambda n: int(n.split("_")[1])):
                demo = f["data"][name]
                yield Episode(
                    task,
                    _images(demo["obs"], "agentview_rgb"),
                    _images(demo["obs"], "eye_in_hand_rgb"),
                    np.asarray(demo["actions"], dtype=np.float32),
                    np.asarray(demo["robot_states"], dtype=np.float32),
                    rollout=False,
                    success=True,
                )


def rollouts(root: Path, suite: str | None = None) -> Iterator[Episode]:
    import h5py

    for path in _hdf5_files(root, suite):
        with h5py.File(path, "r") as f:
            task = f.attrs.get("task_description", "")
            task = task.decode() if isinstance(task, bytes) else str(task)
            if not task:
                raise ValueError(f"{path} has no task_description attribute: its instruction is unknown")
            if "success" not in f.attrs:
                raise ValueError(f"{path} has no success attribute: whether the rollout succeeded is unknown")
            yield Episode(
                task,
                _images(f, "primary_images"),
                _images(f, "wrist_images"),
                np.asarray(f["actions"], dtype=np.float32),
                np.asarray(f["proprio"], dtype=np.float32),
                rollout=True,
                success=bool(f.attrs["success"]),
            )


def _check(episode: Episode, where: str) -> None:
    lengths = {len(episode.agentview), len(episode.wrist), len(episode.actions), len(episode.proprio)}
    if len(lengths) != 1 or 0 in lengths:
        raise ValueError(f"{where}: images, actions and proprio have {sorted(lengths)} frames; they must agree")
    if episode.actions.shape[1:] != (7,) or episode.proprio.shape[1:] != (9,):
        raise ValueError(
            f"{where}: actions {list(episode.actions.shape)} and proprio {list(episode.proprio.shape)} "
            "must be [T, 7] and [T, 9]"
        )
    if episode.agentview.shape[1:] != episode.wrist.shape[1:]:
        raise ValueError(f"{where}: the two cameras' images differ in size")


@dataclass
class CosmosDatasetArgs(DatasetArgs):
    repo_id: str = "local/libero_cosmos"
    root: Path | None = Path("outputs/libero_cosmos")


@dataclass
class CosmosDataConfig:
    """Convert Cosmos Policy's LIBERO data into a LeRobotDataset (``--dataset.root``)."""

    source: str = DATA_REPO  # a Hub dataset id or a directory holding success_only/ and all_episodes/
    dataset: CosmosDatasetArgs = field(default_factory=CosmosDatasetArgs)  # the LeRobotDataset to write
    suite: str | None = None  # keep only files whose path names this suite (e.g. libero_object)
    rollouts: bool = True  # also convert all_episodes/ (the recipe's other half)
    use_videos: bool = True  # store the cameras as videos (as lerobot's LIBERO datasets); false: images

    def __post_init__(self) -> None:
        with reported_config_errors():
            self.dataset.check_rooted("write the converted dataset into")


def _source_root(config: CosmosDataConfig) -> Path:
    root = Path(config.source)
    if root.is_dir():
        return root
    from huggingface_hub import snapshot_download

    parts = [DEMONSTRATIONS] + ([ROLLOUTS] if config.rollouts else [])
    return Path(
        snapshot_download(repo_id=config.source, repo_type="dataset", allow_patterns=[f"{p}/**" for p in parts])
    )


def convert_cosmos_data(config: CosmosDataConfig):
    """Write the converted dataset into ``config.dataset.root`` (whole or not at all): its metadata."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    # Before a download: nothing of the user's is replaced.
    check_output_directory(Path(config.dataset.root), CONVERTED_KIND, flag="--dataset.root")
    root = _source_root(config)
    if not (root / DEMONSTRATIONS).is_dir():
        raise ValueError(f"{config.source} has no {DEMONSTRATIONS}/ directory of demonstrations")
    parts = [demonstrations(root / DEMONSTRATIONS, config.suite)]
    if config.rollouts and (root / ROLLOUTS).is_dir():
        parts.append(rollouts(root / ROLLOUTS, config.suite))
    with atomic_directory(Path(config.dataset.root), CONVERTED_KIND, flag="--dataset.root") as staging:
        staging.rmdir()  # LeRobotDataset.create makes the dataset's root itself
        dataset = None
        for part in parts:
            for number, episode in enumerate(part):
                _check(episode, f"{episode.task!r} episode {number}")
                if dataset is None:
                    dataset = LeRobotDataset.create(
                        repo_id=config.dataset.repo_id,
                        fps=LIBERO_FPS,
                        root=staging,
                        robot_type="panda",
                        use_videos=config.use_videos,
                        features=libero_features(*episode.agentview.shape[1:3], config.use_videos),
                    )
                _add_episode(dataset, episode)
        if dataset is None:
            raise ValueError(
                f"{config.source} holds no demonstration" + (f" of {config.suite}" if config.suite else "")
            )
        dataset.finalize()
        _write_embeddings(root / DEMONSTRATIONS, staging)
    return LeRobotDatasetMetadata(config.dataset.repo_id, root=config.dataset.root)


def _add_episode(dataset, episode: Episode) -> None:
    state = lerobot_state(episode.proprio)
    flags = episode_flags(episode.rollout, episode.success)
    for t in range(len(episode.actions)):
        dataset.add_frame(
            {
                "observation.images.image": np.ascontiguousarray(
                    convert(episode.agentview[t], ORIGINAL_FRAME, LEROBOT_FRAME, CHANNELS_LAST)
                ),
                "observation.images.image2": np.ascontiguousarray(
                    convert(episode.wrist[t], ORIGINAL_FRAME, LEROBOT_FRAME, CHANNELS_LAST)
                ),
                "observation.state": state[t],
                "action": episode.actions[t],
                "task": episode.task,
                **flags,
            }
        )
    dataset.save_episode()


def _write_embeddings(demonstrations_root: Path, dataset_root: Path) -> None:
    from safetensors.torch import save_file

    from .released import read_t5_embeddings_pickle

    found = sorted(demonstrations_root.rglob(EMBEDDINGS_PICKLE))
    if found:
        save_file(read_t5_embeddings_pickle(found[0]), dataset_root / EMBEDDINGS_FILE)


COMMAND = "lerobot-gaussianwam-cosmos-data"
# Former flag names, still taken.
RENAMED_FLAGS = {"output_dir": "dataset.root", "repo_id": "dataset.repo_id"}


def main(argv: list[str] | None = None) -> None:
    with reported_user_errors(COMMAND):
        config = parse_command(COMMAND, CosmosDataConfig, argv, renamed=RENAMED_FLAGS)
        meta = convert_cosmos_data(config)
    print(f"converted {meta.total_episodes} episodes, {meta.total_frames} frames to {config.dataset.root}")


if __name__ == "__main__":
    main()
