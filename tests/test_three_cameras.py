"""Three cameras end to end (pass, cache, layout, training, export) on a dataset shaped like
RoboTwin 2.0's: head, left and right cameras at 240 x 320, 14-D joint state and actions."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from cli import BIN, lerobot_train, run_cli

from lerobot_gaussianwam.cache import GaussianCache

REPO_ID = "local/robotwin_like"
CAMERAS = {"head_camera": (0.0, -0.9, 1.1), "left_camera": (-0.7, -0.5, 0.9), "right_camera": (0.7, -0.5, 0.9)}
POLICY_FLAGS = [
    "--policy.type=gaussianwam_fastwam",
    "--policy.preset=tiny",
    "--policy.image_size=[224,672]",
    "--policy.proprio_dim=14",
    "--policy.action_dim=14",
]


def run(command: list[str], cwd: Path) -> str:
    result = run_cli(command, cwd, in_process=True)
    return result.stdout + result.stderr


def record_three_camera_dataset(root: Path, episodes: int = 2, length: int = 6) -> None:
    """The tabletop seen by RoboTwin's three cameras, with simulator channels beside it."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_gaussianwam.sim.mujoco_cameras import CameraRenderer, mujoco
    from lerobot_gaussianwam.sim.tabletop import make_tabletop
    from lerobot_gaussianwam.sim_channels import write_sim_episode

    keys = [f"observation.images.{name}" for name in CAMERAS]
    features = {
        key: {"dtype": "image", "shape": (240, 320, 3), "names": ["height", "width", "channels"]} for key in keys
    }
    features["observation.state"] = {"dtype": "float32", "shape": (14,), "names": None}
    features["action"] = {"dtype": "float32", "shape": (14,), "names": None}
    dataset = LeRobotDataset.create(
        repo_id=REPO_ID, fps=25, root=root, robot_type="aloha-agilex", use_videos=False, features=features
    )
    for episode in range(episodes):
        model, data = make_tabletop(seed=episode, camera_positions=CAMERAS)
        rng = np.random.default_rng(episode)
        joints = rng.uniform(-0.5, 0.5, 14).astype(np.float32)
        views = []
        with CameraRenderer(model, 240, 320) as renderer:
            for _ in range(length):
                view = renderer.render(data, tuple(CAMERAS))
                views.append(view)
                action = (joints + rng.normal(0, 0.05, 14)).astype(np.float32)
                dataset.add_frame(
                    {
                        **{key: view.rgb[v] for v, key in enumerate(keys)},
                        "observation.state": joints,
                        "action": action,
                        "task": "lift the red box",
                    }
                )
                joints = action
                for _ in range(5):
                    mujoco.mj_step(model, data)
        dataset.save_episode()
        write_sim_episode(root, episode, dataset.meta.total_frames - length, views, keys)
    dataset.finalize()


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("robotwin") / "data"
    record_three_camera_dataset(root)
    run(
        [
            str(BIN / "lerobot-gaussianwam-precompute"),
            f"--dataset.repo_id={REPO_ID}",
            f"--dataset.root={root}",
            *POLICY_FLAGS,
            "--batch_size=6",
            "--fit.optim.steps=5",
        ],
        cwd=root.parent,
    )
    return root


def test_the_pass_composes_three_views_side_by_side_in_sorted_camera_order(dataset_root):
    cache = GaussianCache(dataset_root / "gaussian_cache")
    assert cache.manifest.layout == {
        "name": "fastwam",
        "frames": [[0, 1, 2]],
        "view_tokens": [7, 7],
        "cameras": [f"observation.images.{n}" for n in sorted(CAMERAS)],
    }
    targets = cache.lookup(torch.arange(12))
    assert targets["semantic"].shape == (12, 1, 7, 21, 64) and targets["valid"].shape == (12, 1, 7, 21)
    for view in range(3):
        valid = targets["valid"][..., 7 * view : 7 * (view + 1)]
        assert 0.3 < valid.float().mean() < 1.0, view  # each camera sees the table, and floor beyond it
    # each block of tokens holds its own camera's depth: the simulator's map of that camera,
    # composed in sorted order, which the fitted field renders back
    from lerobot_gaussianwam.gaussian_field.layout import layout_from_dict
    from lerobot_gaussianwam.gaussian_field.pipeline import GaussianTeacher
    from lerobot_gaussianwam.gaussian_field.targets import targets_from_teacher_maps
    from lerobot_gaussianwam.sim_channels import SimChannels
    from lerobot_gaussianwam.teachers.sim import sim_teacher_batch

    layout = layout_from_dict(cache.manifest.layout)
    inputs = sim_teacher_batch(SimChannels(dataset_root).batch([0], list(layout.cameras)), 64, grid_size=14)
    obs = GaussianTeacher().prepare(**inputs)
    expected = layout.compose(targets_from_teacher_maps(obs.features, obs.depth, obs.geo_valid)).depth[0, 0]
    cached, valid = targets["depth"][0, 0], targets["valid"][0, 0]

    def error(view: int, camera: int) -> float:  # median relative error of a view's tokens against a camera's
        ours, theirs = (slice(7 * k, 7 * (k + 1)) for k in (view, camera))
        return ((cached[:, ours] - expected[:, theirs]).abs() / expected[:, theirs])[valid[:, ours]].median().item()

    errors = [[error(view, camera) for camera in range(3)] for view in range(3)]
    for view in range(3):
        assert errors[view][view] < 0.1 and errors[view][view] == min(errors[view]), errors


@pytest.fixture(scope="module")
def trained(dataset_root) -> tuple[Path, str]:
    output = dataset_root.parent / "train"
    result = lerobot_train(POLICY_FLAGS, REPO_ID, dataset_root, output, steps=2, cwd=dataset_root.parent)
    log = result.stdout + result.stderr
    return output / "checkpoints" / "last" / "pretrained_model", log


def test_three_camera_training_distills_and_exports_to_a_plain_fastwam(trained, tmp_path):
    from lerobot.policies.fastwam.modeling_fastwam import FastWAMPolicy

    from lerobot_gaussianwam.distillation.export import export_plain_policy
    from lerobot_gaussianwam.policies.gaussianwam_fastwam.modeling_gaussianwam_fastwam import GaussianWamFastWamPolicy
    from lerobot_gaussianwam.policies.tiny_wan import tiny_wan_components

    checkpoint, log = trained
    for name in ("loss_sem:", "loss_depth:", "loss_alpha:", "gaussian_valid_fraction:", "step:2 "):
        assert name in log, name
    config = json.loads((checkpoint / "config.json").read_text())
    assert config["image_size"] == [224, 672] and sorted(config["input_features"]) == sorted(
        [f"observation.images.{n}" for n in CAMERAS] + ["observation.state"]
    )
    exported = export_plain_policy(checkpoint, tmp_path / "plain")
    with tiny_wan_components():
        plain = FastWAMPolicy.from_pretrained(exported, strict=True)
    ours = GaussianWamFastWamPolicy.from_pretrained(checkpoint)
    g = torch.Generator().manual_seed(0)
    observation = {f"observation.images.{n}": torch.rand(1, 3, 240, 320, generator=g) for n in CAMERAS}
    observation |= {"observation.state": torch.randn(1, 14, generator=g), "task": ["lift the red box"]}
    chunk = plain.predict_action_chunk(observation)
    assert chunk.shape == (1, 32, 14)
    assert torch.equal(chunk, ours.predict_action_chunk(observation))


def test_the_pass_from_the_checkpoint_gives_the_same_cache(dataset_root, trained, tmp_path):
    checkpoint, _ = trained
    run(
        [
            str(BIN / "lerobot-gaussianwam-precompute"),
            f"--dataset.repo_id={REPO_ID}",
            f"--dataset.root={dataset_root}",
            f"--policy.path={checkpoint}",
            f"--output_dir={tmp_path / 'again'}",
            "--batch_size=6",
            "--fit.optim.steps=5",
        ],
        cwd=tmp_path,
    )
    first, again = dataset_root / "gaussian_cache", tmp_path / "again"
    assert sorted(p.name for p in again.glob("*.safetensors")) == sorted(p.name for p in first.glob("*.safetensors"))
    for shard in first.glob("*.safetensors"):
        assert (again / shard.name).read_bytes() == shard.read_bytes(), shard.name
    assert (again / "manifest.json").read_text() == (first / "manifest.json").read_text()
