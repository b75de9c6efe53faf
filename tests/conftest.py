import json
import math
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from filelock import FileLock

from lerobot_gaussianwam.gaussian_field.config import FitConfig

if os.environ.get("PYTEST_XDIST_WORKER"):
    # The suite runs in one worker per core (make test): one thread each, for the worker and
    # the commands it starts, so that the workers do not fight over the cores.
    os.environ["OMP_NUM_THREADS"] = os.environ["MKL_NUM_THREADS"] = "1"
    torch.set_num_threads(1)


# The modules that run for minutes (end-to-end commands), longest first as `--durations=0`
# measured them: make test hands whole modules to its workers in this order (the rest after,
# as collected), so that no long module starts last and keeps one worker busy alone.
LONGEST_MODULES = (
    "test_cosmos_end_to_end",
    "test_libero",
    "test_training_and_export",
    "test_cpu_study",
    "test_gpu_check",
    "test_demo_and_package",
    "test_data_parallel",
    "test_libero_plus",
    "test_precompute_and_cache",
    "test_paper_size",
    "test_libero_recorder",
    "test_hub_cache",
)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    def rank(item: pytest.Item) -> int:
        name = item.path.stem
        return LONGEST_MODULES.index(name) if name in LONGEST_MODULES else len(LONGEST_MODULES)

    items.sort(key=rank)  # stable: a module's tests keep their order


def look_at_extrinsics(position, target, up=(0.0, 0.0, 1.0)) -> torch.Tensor:  # [3, 4] OpenCV camera-from-world
    position, target, up = (torch.tensor(x, dtype=torch.float64) for x in (position, target, up))
    forward = torch.nn.functional.normalize(target - position, dim=0)
    right = torch.nn.functional.normalize(torch.linalg.cross(forward, up), dim=0)
    down = torch.linalg.cross(forward, right)
    rotation = torch.stack([right, down, forward])  # rows: camera axes in world
    return torch.cat([rotation, (-rotation @ position)[:, None]], dim=1).float()


def pinhole(grid: int, fov_deg: float = 60.0) -> torch.Tensor:  # [3, 3]
    focal = 0.5 * grid / math.tan(math.radians(fov_deg) / 2)
    return torch.tensor([[focal, 0.0, grid / 2], [0.0, focal, grid / 2], [0.0, 0.0, 1.0]])


def plane_depth(intrinsics, extrinsics, grid, plane_z=0.0):
    """z-depth of the world plane z = plane_z seen by a camera, NaN where the ray misses it."""
    uv = torch.stack(torch.meshgrid(torch.arange(grid) + 0.5, torch.arange(grid) + 0.5, indexing="xy"), -1)
    rays_cam = torch.cat([(uv - intrinsics[:2, 2]) / intrinsics.diagonal()[:2], torch.ones(grid, grid, 1)], -1)
    rotation, translation = extrinsics[:, :3], extrinsics[:, 3]
    center = -rotation.T @ translation
    rays_world = rays_cam @ rotation  # R^T d
    t = (plane_z - center[2]) / rays_world[..., 2]  # along rays with unit camera z, t is the z-depth
    return torch.where(t > 0, t, torch.nan)


@pytest.fixture
def plane_two_views():
    """Two cameras above the plane z = 0, both looking at the origin: depth, K, E on a 14 grid."""
    grid = 14
    intrinsics = torch.stack([pinhole(grid), pinhole(grid)])
    extrinsics = torch.stack(
        [
            look_at_extrinsics((0.0, -0.3, 1.0), (0, 0, 0), up=(0, 1, 0)),
            look_at_extrinsics((0.4, 0.0, 1.0), (0, 0, 0), up=(0, 1, 0)),
        ]
    )
    depth = torch.stack([plane_depth(intrinsics[v], extrinsics[v], grid) for v in range(2)])
    return depth[None], intrinsics[None], extrinsics[None]


@pytest.fixture
def plane_observation(plane_two_views):
    """The plane's two views on the teacher grid, every cell valid, with random 64-D features."""
    from lerobot_gaussianwam.gaussian_field.pipeline import GaussianTeacher

    depth, intrinsics, extrinsics = plane_two_views
    features = torch.randn(1, 2, 64, 14, 14, generator=torch.Generator().manual_seed(0))
    return GaussianTeacher(FitConfig()).prepare(depth, torch.ones_like(depth), intrinsics, extrinsics, features)


@pytest.fixture
def config():
    return FitConfig()


@pytest.fixture(scope="session")
def tabletop_views():
    from lerobot_gaussianwam.sim.mujoco_cameras import CameraRenderer
    from lerobot_gaussianwam.sim.tabletop import CAMERAS, make_tabletop

    model, data = make_tabletop(seed=0)
    with CameraRenderer(model, 112, 112) as renderer:
        return renderer.render(data, CAMERAS)


def made_once_a_run(tmp_path_factory, name: str, make: Callable[[Path], object]) -> Path:
    """``make(folder)`` once for the whole run, into a new folder named ``name``: the
    pytest-xdist workers share one base folder, so the first to ask makes it under a lock
    while the others wait, then read it. Tests copy it to change it."""
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent  # the folder above each worker's own
    path, done = base / name, base / f"{name}.done"
    with FileLock(base / f"{name}.lock"):
        if not done.exists():
            shutil.rmtree(path, ignore_errors=True)  # what a worker that failed to make it left
            path.mkdir()
            make(path)
            done.touch()
    return path


def record_libero_object(folder: Path) -> None:
    from cli import BIN, LIBERO_EPISODE_LENGTH, run_cli

    root = folder / "libero_object_sim"
    result = run_cli(
        [
            str(BIN / "lerobot-gaussianwam-record"),
            "--env.task=libero_object",
            "--env.task_ids=[0]",
            "--num_episodes=2",
            f"--episode_length={LIBERO_EPISODE_LENGTH}",
            "--image_size=64",
            f"--dataset.root={root}",
        ],
        cwd=folder,
    )
    assert f"recorded 2 episodes, {2 * LIBERO_EPISODE_LENGTH} frames" in result.stdout, result.stdout[-2000:]


@pytest.fixture(scope="session")
def libero_object_recording(tmp_path_factory) -> Path:
    """Two scripted libero_object episodes at 64 px with their simulator channels, recorded once
    a run by lerobot-gaussianwam-record: tests read it, and copy it to add a cache."""
    return made_once_a_run(tmp_path_factory, "libero_recording", record_libero_object) / "libero_object_sim"


@pytest.fixture(scope="session")
def tabletop_root(tmp_path_factory) -> Path:
    """A tabletop dataset of 2 episodes of 5 frames with its simulator channels, recorded once
    a run: tests read it, and copy it to change it."""
    return made_once_a_run(tmp_path_factory, "tabletop", record_tabletop) / "tabletop"


def record_tabletop(folder: Path) -> None:
    """By the command, in a process of its own: a worker that has built and closed a LIBERO env
    can no longer make a MuJoCo GL context, and any worker may be the first to ask."""
    from cli import BIN, run_cli

    run_cli(
        [
            str(BIN / "lerobot-gaussianwam-tabletop"),
            f"--dataset.root={folder / 'tabletop'}",
            "--num_episodes=2",
            "--episode_length=5",
        ],
        cwd=folder,
    )


@pytest.fixture(scope="session")
def tiny_vggt_dir(tmp_path_factory):
    """A VGGT at toy size with random weights, saved like a checkpoint directory."""
    from lerobot_gaussianwam.teachers.vggt import save_vggt
    from lerobot_gaussianwam.teachers.vggt_model import VGGT, tiny_vggt_config

    torch.manual_seed(0)
    model = VGGT(tiny_vggt_config())
    with torch.no_grad():  # a camera head whose fields of view are plausible (~1 rad), as a trained one's are
        model.camera_head.pose_branch.fc2.weight[7:] *= 0.01
        model.camera_head.pose_branch.fc2.bias[7:] = 0.25  # four refinement steps add up to ~1
    return save_vggt(model, tmp_path_factory.mktemp("vggt-tiny"))


@pytest.fixture(scope="session")
def tiny_da3_dir(tmp_path_factory):
    """Depth Anything 3's smallest network (da3-small, the package's own classes) with random
    weights, saved as the published checkpoints are: config.json naming the model, and the
    DepthAnything3 wrapper's tensors (the network under ``model.``, shared ones once) in
    model.safetensors."""
    from safetensors.torch import save_model

    from lerobot_gaussianwam.teachers.depth_anything import build_network

    torch.manual_seed(0)
    wrapper = torch.nn.Module()  # where DepthAnything3 holds its network
    wrapper.model = build_network("da3-small")
    with torch.no_grad():  # fields of view of ~1 rad, as a trained camera decoder's are
        wrapper.model.cam_dec.fc_fov[0].weight.mul_(0.01)
        wrapper.model.cam_dec.fc_fov[0].bias.fill_(1.0)
    directory = tmp_path_factory.mktemp("da3-small")
    (directory / "config.json").write_text(json.dumps({"model_name": "da3-small"}))
    save_model(wrapper, str(directory / "model.safetensors"))  # as huggingface_hub's mixin saves it
    return directory


@pytest.fixture
def offline_hub(monkeypatch) -> dict:
    """Stands in for the Hub during ``push_model_to_hub``: fills with the uploaded files (name -> bytes)."""
    from huggingface_hub import ModelCard

    uploaded: dict[str, bytes] = {}

    class OfflineApi:
        def create_repo(self, repo_id, **_):
            return type("Repo", (), {"repo_id": repo_id})()

        def upload_folder(self, folder_path, **_):
            for path in Path(folder_path).iterdir():
                uploaded[path.name] = path.read_bytes()
            return type("Commit", (), {"repo_url": type("Url", (), {"url": "offline"})()})()

    monkeypatch.setattr("lerobot.policies.pretrained.HfApi", OfflineApi)
    monkeypatch.setattr(ModelCard, "validate", lambda self, repo_type=None: None)  # the Hub validates cards online
    return uploaded
