"""``lerobot-gaussianwam-record``: a LeRobotDataset recorded from LIBERO, with simulator channels.

    lerobot-gaussianwam-record --env.task=libero_object --num_episodes=4 --episode_length=60 \\
        --dataset.root=outputs/libero_object_sim

Episode e starts task ``task_ids[e % n]`` from LIBERO's init state
``first_init_state + e`` (so held-out episodes can start where training ones do not). LIBERO's own
demonstrations are not reachable offline, so the actions come from one of two sources
(``--controller``):
- ``scripted`` (default): a waypoint controller on the simulator state that goes above
  the task's first object of interest, descends, closes the gripper, lifts, and carries
  it over the second object of interest (the basket, plate, ...) where it opens; the
  waypoints get a per-episode jitter. In 150 steps it completes most libero_object
  pick-and-place episodes (5 of 6 tried); an episode ends early when the task succeeds.
- ``explore``: smooth random end-effector deltas (each axis a sum of two sines with
  per-episode frequencies and phases, drifting down) and the gripper closing halfway.
- ``policy``: the actions of a trained policy (``--policy.path=CHECKPOINT``, any lerobot
  policy type), driven as lerobot-eval drives it (lerobot's observation conversion, the
  LIBERO env processors, the policy's own processors). Its episodes are rollouts.

Every recording carries the per-episode ``episode.rollout`` (1 for a policy's episodes) and
``episode.success`` columns (``policies.cosmos_policy.rollouts``) that Cosmos Policy's recipe
reads, so that recordings of demonstrations and of rollouts merge into one dataset
(``lerobot-edit-dataset --operation.type=merge``).

Stored as lerobot's LIBERO env gives observations to a policy after its
``LiberoProcessorStep``: ``observation.images.image`` (agentview) and
``observation.images.image2`` (wrist), both rotated 180 degrees from robosuite's
buffers, ``observation.state`` (eef position, axis-angle, gripper qpos: 8),
``action`` (7, OSC delta pose + gripper) and ``task``. Beside the dataset
(``sim_channels/``, as the tabletop recorder does): per camera the depth,
segmentation, intrinsics and OpenCV extrinsics of the physical pinhole camera;
because the stored images are the horizontal mirror of that camera's view,
the channels carry ``image_flip = "horizontal"`` and the preprocessing pass
mirrors its targets to the stored images. The channels also name each geom's
body (``geom_bodies``), for analyses by object.

``--perturbation=<dimension> --level=<1..5>`` records under one of the LIBERO-Plus
dimensions of ``--env.type=libero_perturbed`` (the same wrappers), from the same init
states and with the same controller seeds as the clean recording: the scripted
controller acts on the simulator state, so its actions stay the ground truth of a
perturbed scene. ``--sim_channels=false`` skips the simulator channels (faster).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from lerobot.configs import PreTrainedConfig

from ..commands import DatasetArgs, PolicyFromCheckpoint, parse_command, reported_user_errors
from ..envs.robosuite_internals import mujoco_data, mujoco_model
from ..config_errors import check_number
from ..files import atomic_directory
from ..lerobot_internals import check_init_state_range, libero_suite, libero_task_env, set_libero_init_state_id
from ..sim_channels import write_sim_episode
from . import DATASET_KIND
from .libero_format import episode_flags, libero_features, libero_state
from .mujoco_cameras import CameraRenderer

CONTROLLERS = ("scripted", "explore", "policy")
CAMERAS = {"agentview": "observation.images.image", "robot0_eye_in_hand": "observation.images.image2"}
RAW_KEYS = {"agentview": "image", "robot0_eye_in_hand": "image2"}  # lerobot's names in observation["pixels"]
IMAGE_FLIP = "horizontal"


@dataclass
class RecordEnvArgs:
    task: str = "libero_object"  # a LIBERO suite
    task_ids: list[int] | None = None  # default: task 0


@dataclass
class LiberoDatasetArgs(DatasetArgs):
    repo_id: str = "local/libero"
    root: Path | None = Path("outputs/libero_dataset")


@dataclass
class LiberoRecordConfig(PolicyFromCheckpoint):
    """Record LIBERO episodes (with the simulator's channels) into a LeRobotDataset."""

    env: RecordEnvArgs = field(default_factory=RecordEnvArgs)
    dataset: LiberoDatasetArgs = field(default_factory=LiberoDatasetArgs)  # the LeRobotDataset to write
    num_episodes: int = 2
    episode_length: int = 150  # the scripted controller needs about 150 steps to place an object
    image_size: int = 128
    seed: int = 0
    controller: str = "scripted"  # scripted | explore | policy
    policy: PreTrainedConfig | None = None  # with --controller=policy: --policy.path=CHECKPOINT
    first_init_state: int = 0  # episode e starts from LIBERO's init state first_init_state + e
    perturbation: str | None = None  # a LIBERO-Plus dimension of --env.type=libero_perturbed
    level: int = 3  # its severity, 1..5 (with --perturbation)
    perturbation_seed: int = 0  # with the episode number, draws each episode's perturbation
    sim_channels: bool = True  # record depth, segmentation and cameras beside the dataset

    def __post_init__(self) -> None:
        from ..envs.perturbations import MAX_LEVEL, PERTURBATIONS

        if self.controller not in CONTROLLERS:
            raise ValueError(f"--controller must be one of {', '.join(CONTROLLERS)}, got {self.controller!r}")
        if self.perturbation is not None and self.perturbation not in PERTURBATIONS:
            raise ValueError(f"--perturbation={self.perturbation!r} is not one of {sorted(PERTURBATIONS)}")
        if self.perturbation is not None and not 1 <= self.level <= MAX_LEVEL:
            raise ValueError(f"--level must be in 1..{MAX_LEVEL}, got {self.level}")
        if self.first_init_state < 0:
            raise ValueError(f"--first_init_state must be >= 0, got {self.first_init_state}")
        for name in ("num_episodes", "episode_length", "image_size"):
            check_number(f"--{name}", getattr(self, name), low=1, integer=True)
        check_number("--seed", self.seed, low=0, integer=True)
        self.dataset.check_rooted("record the dataset into")


def exploratory_actions(length: int, seed: int) -> np.ndarray:  # [length, 7] in [-1, 1]
    rng = np.random.default_rng(seed)
    t = np.arange(length)[:, None]
    freqs = rng.uniform(0.02, 0.08, size=(2, 6))
    phases = rng.uniform(0, 2 * np.pi, size=(2, 6))
    amplitude = np.array([0.6, 0.6, 0.4, 0.15, 0.15, 0.15])
    motion = (
        amplitude * 0.5 * (np.sin(2 * np.pi * freqs[0] * t + phases[0]) + np.sin(2 * np.pi * freqs[1] * t + phases[1]))
    )
    motion[:, 2] -= 0.25  # drift down towards the objects
    gripper = np.where(t[:, 0] < length // 2, -1.0, 1.0)[:, None]
    return np.clip(np.concatenate([motion, gripper], axis=1), -1, 1).astype(np.float32)


class GraspScript:
    """Waypoints on the simulator state: above the object, down, close, lift, over the
    place target, open. Actions are OSC position deltas (1 = 5 cm a step) towards them."""

    PHASES = (
        ("above", 0.22, -1.0),
        ("down", 0.14, -1.0),
        ("close", 0.08, 1.0),
        ("lift", 0.12, 1.0),
        ("carry", 0.32, 1.0),
        ("open", 0.12, -1.0),
    )
    CARRY_HEIGHT = 0.25  # above the place target's base: clears a basket's rim

    def __init__(self, problem, length: int, seed: int) -> None:
        interest = list(problem.obj_of_interest)
        if not interest:
            raise ValueError("the task names no object of interest to grasp")
        self.problem = problem
        self.grasp_body = problem.obj_body_id[interest[0]]
        self.place_body = problem.obj_body_id[interest[1]] if len(interest) > 1 else None
        self.jitter = np.random.default_rng(seed).uniform(-0.015, 0.015, size=3)
        ends = np.cumsum([fraction for _, fraction, _ in self.PHASES])
        self.phase_ends = np.round(ends / ends[-1] * length).astype(int)

    def phase(self, t: int) -> tuple[str, float]:
        index = min(int(np.searchsorted(self.phase_ends, t, side="right")), len(self.PHASES) - 1)
        name, _, gripper = self.PHASES[index]
        return name, gripper

    def __call__(self, t: int, obs: dict) -> np.ndarray:
        eef_pos = np.asarray(obs["robot_state"]["eef"]["pos"])
        positions = self.problem.sim.data.body_xpos
        grasp = positions[self.grasp_body] + self.jitter * np.array([1, 1, 0])
        name, gripper = self.phase(t)
        if name == "above":
            target = grasp + np.array([0.0, 0.0, 0.12])
        elif name in ("down", "close"):
            target = grasp + np.array([0.0, 0.0, 0.01 + max(self.jitter[2], 0.0)])
        elif name == "lift" or self.place_body is None:
            target = eef_pos * np.array([1, 1, 0]) + np.array([0.0, 0.0, grasp[2] + 0.2])
        else:
            target = positions[self.place_body] + np.array([0.0, 0.0, self.CARRY_HEIGHT])
        delta = np.clip((target - eef_pos) / 0.05, -1.0, 1.0)
        return np.concatenate([delta, np.zeros(3), [gripper]]).astype(np.float32)


class PolicyActions:
    """A trained policy's actions in one LIBERO env, as lerobot-eval computes them: the env's
    observation through lerobot's ``preprocess_observation``, the env's processors (LIBERO's
    turn of the images and its 8-D state) and the policy's own, ``select_action``, back out."""

    def __init__(self, policy_config: PreTrainedConfig, suite_name: str) -> None:
        from lerobot.envs.configs import LiberoEnv as LiberoEnvConfig
        from lerobot.envs.factory import make_env_pre_post_processors
        from lerobot.policies import make_policy, make_pre_post_processors

        env_config = LiberoEnvConfig(task=suite_name)
        self.policy = make_policy(policy_config, env_cfg=env_config).eval()
        device = {"device_processor": {"device": policy_config.device}}
        self.preprocessor, self.postprocessor = make_pre_post_processors(
            policy_config, pretrained_path=policy_config.pretrained_path, preprocessor_overrides=device
        )
        self.env_preprocessor, self.env_postprocessor = make_env_pre_post_processors(env_config, policy_config)
        self.task = ""

    def start(self, task: str) -> None:
        self.policy.reset()
        self.task = task

    def __call__(self, t: int, obs: dict) -> np.ndarray:  # [7]
        from lerobot.envs.utils import preprocess_observation
        from lerobot.utils.constants import ACTION

        observation = preprocess_observation(_with_batch_dim(obs)) | {"task": [self.task]}
        observation = self.preprocessor(self.env_preprocessor(observation))
        with torch.inference_mode():
            action = self.postprocessor(self.policy.select_action(observation))
        action = self.env_postprocessor({ACTION: action})[ACTION]
        return action[0].to("cpu").numpy().astype(np.float32)


def _with_batch_dim(obs):  # a single env's observation as a vector env of one gives it
    if isinstance(obs, dict):
        return {key: _with_batch_dim(value) for key, value in obs.items()}
    return np.asarray(obs)[None]


def policy_state(robot_state: dict) -> np.ndarray:
    """The 8-D observation.state that lerobot's LiberoProcessorStep builds."""
    eef, gripper = robot_state["eef"], robot_state["gripper"]
    return libero_state(np.asarray(eef["pos"])[None], np.asarray(eef["quat"])[None], np.asarray(gripper["qpos"])[None])[
        0
    ]


def policy_image(raw: np.ndarray) -> np.ndarray:
    """robosuite's buffer as the policy sees it after LiberoProcessorStep (180-degree turn)."""
    return np.ascontiguousarray(raw[::-1, ::-1])


def geom_bodies(model) -> list[str]:
    """The body name of each geom id of a MuJoCo model (what segmentation ids refer to)."""
    import mujoco

    return [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, int(body)) or "" for body in model.geom_bodyid]


def make_env(suite, task_id: int, config: LiberoRecordConfig):
    """lerobot's LIBERO env for one task, in the perturbation wrapper when one is asked for."""
    from lerobot.envs.libero import LiberoEnv

    from ..envs.perturbations import perturb

    size = config.image_size
    env = LiberoEnv(
        suite, task_id, config.env.task, obs_type="pixels_agent_pos", observation_width=size, observation_height=size
    )
    if config.perturbation is None:
        return env
    return perturb(env, config.perturbation, config.level, config.perturbation_seed)


def record_episode(env, obs: dict, controller, dataset, task: str, config: LiberoRecordConfig) -> list:
    """Step one episode with the controller, adding its frames (for a policy's rollout with
    its success flags, once it is known); the rendered simulator channels of each frame
    (empty with ``sim_channels`` off)."""
    sim = libero_task_env(env.unwrapped).sim
    size = config.image_size
    views, frames, success = [], [], False
    with CameraRenderer(mujoco_model(sim), size, size) if config.sim_channels else contextlib.nullcontext() as renderer:
        for t in range(config.episode_length):
            action = controller(t, obs)
            if renderer is not None:
                views.append(renderer.render(mujoco_data(sim), list(CAMERAS)))
            frame = {key: policy_image(obs["pixels"][RAW_KEYS[cam]]) for cam, key in CAMERAS.items()}
            frames.append(
                frame | {"observation.state": policy_state(obs["robot_state"]), "action": action, "task": task}
            )
            obs, _, terminated, _, info = env.step(action)
            success = bool(info.get("is_success", False))
            if terminated:
                break
    flags = episode_flags(rollout=config.controller == "policy", success=success)
    for frame in frames:
        dataset.add_frame(frame | flags)
    return views


def record_libero_dataset(config: LiberoRecordConfig):
    """Record ``config.num_episodes`` episodes into ``config.dataset.root``, which appears
    whole or not at all and must be new (or an empty directory). Returns its metadata."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from .. import envs  # noqa: F401  (LIBERO offline set-up)

    if (config.controller == "policy") != (config.policy is not None):
        raise ValueError("--controller=policy drives the episodes with --policy.path=CHECKPOINT, and only it does")
    suite = libero_suite(config.env.task)
    task_ids = config.env.task_ids or [0]
    unknown = [t for t in task_ids if not 0 <= t < len(suite.tasks)]
    if unknown:
        raise ValueError(f"{config.env.task} has tasks 0..{len(suite.tasks) - 1}, not {unknown}")
    with atomic_directory(Path(config.dataset.root), DATASET_KIND, flag="--dataset.root") as staging:
        _record(staging, suite, task_ids, config)
    return LeRobotDatasetMetadata(config.dataset.repo_id, root=config.dataset.root)


def _record(root: Path, suite, task_ids: list[int], config: LiberoRecordConfig) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root.rmdir()  # LeRobotDataset.create makes the dataset's root itself
    dataset = LeRobotDataset.create(
        repo_id=config.dataset.repo_id,
        fps=20,
        root=root,
        robot_type="panda",
        use_videos=False,
        features=libero_features(config.image_size, config.image_size),
    )
    policy = PolicyActions(config.policy, config.env.task) if config.controller == "policy" else None
    libero_envs = {}
    try:
        for episode in range(config.num_episodes):
            task_id = task_ids[episode % len(task_ids)]
            if task_id not in libero_envs:
                libero_envs[task_id] = make_env(suite, task_id, config)
                check_init_state_range(
                    libero_envs[task_id].unwrapped,
                    config.first_init_state,
                    config.num_episodes,
                    f"--first_init_state={config.first_init_state} and --num_episodes={config.num_episodes}",
                    f"{config.env.task} task {task_id}",
                )
            env = libero_envs[task_id]
            init_state = config.first_init_state + episode
            set_libero_init_state_id(env.unwrapped, init_state)
            obs, _ = env.reset(seed=config.seed + init_state)
            libero = libero_task_env(env.unwrapped)  # after the reset: the layout dimension builds a new model
            task = env.get_wrapper_attr("task_description")  # the language dimension's paraphrase
            if config.controller == "scripted":
                controller = GraspScript(libero, config.episode_length, config.seed + init_state)
            elif config.controller == "policy":
                policy.start(task)
                controller = policy
            else:
                explore = exploratory_actions(config.episode_length, config.seed + init_state)
                controller = lambda t, _, actions=explore: actions[t]  # noqa: E731
            views = record_episode(env, obs, controller, dataset, task, config)
            dataset.save_episode()
            if config.sim_channels:
                first = dataset.meta.total_frames - len(views)
                write_sim_episode(
                    root,
                    episode,
                    first,
                    views,
                    list(CAMERAS.values()),
                    image_flip=IMAGE_FLIP,
                    geom_bodies=geom_bodies(mujoco_model(libero.sim)),
                )
    finally:
        for env in libero_envs.values():
            env.close()
    dataset.finalize()


COMMAND = "lerobot-gaussianwam-record"
# Former flag names, still taken.
RENAMED_FLAGS = {"output_dir": "dataset.root", "repo_id": "dataset.repo_id"}


def main(argv: list[str] | None = None) -> None:
    with reported_user_errors(COMMAND):
        config = parse_command(COMMAND, LiberoRecordConfig, argv, renamed=RENAMED_FLAGS)
        dataset = record_libero_dataset(config)
    print(f"recorded {dataset.total_episodes} episodes, {dataset.total_frames} frames to {config.dataset.root}")


if __name__ == "__main__":
    main()
