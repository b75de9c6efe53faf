"""lerobot-gaussianwam-record: a LeRobotDataset from LIBERO with simulator channels that the
preprocessing pass reads."""

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from cli import LIBERO_EPISODE_LENGTH

from lerobot_gaussianwam.gaussian_field.cameras import backproject_depth, project, world_to_camera
from lerobot_gaussianwam.sim_channels import SimChannels

CAMERAS = ["observation.images.image", "observation.images.image2"]
LENGTH = LIBERO_EPISODE_LENGTH
FRAMES = 2 * LENGTH


@pytest.fixture(scope="module")
def recorded(libero_object_recording) -> Path:
    """The run's libero_object recording: 2 scripted episodes of LIBERO_EPISODE_LENGTH frames."""
    return libero_object_recording


def test_recorded_dataset_loads_with_policy_inputs(recorded):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset("local/libero", root=recorded)
    assert dataset.meta.total_frames == FRAMES and dataset.meta.total_episodes == 2
    frame = dataset[7]
    assert frame["observation.images.image"].shape == frame["observation.images.image2"].shape == (3, 64, 64)
    assert frame["observation.state"].shape == (8,) and frame["action"].shape == (7,)
    assert "alphabet soup" in frame["task"]
    # the arm moves: the end effector is elsewhere at the end of the episode
    second_episode = dataset[LENGTH]["observation.state"][:3], dataset[FRAMES - 1]["observation.state"][:3]
    assert torch.linalg.norm(second_episode[1] - second_episode[0]) > 0.01


def test_stored_images_are_the_mirror_of_the_channels_cameras(recorded):
    """The images are what lerobot's LIBERO env gives a policy; the channels are the physical
    pinhole cameras, whose views are their left-right mirror."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    channels = SimChannels(recorded)
    assert channels.image_flip == "horizontal" and channels.cameras == CAMERAS
    image = LeRobotDataset("local/libero", root=recorded)[0]["observation.images.image"]
    segmentation = channels.batch([0], CAMERAS)["segmentation"][0, 0]
    # edges of the image follow the edges of the segmentation, mirrored
    gray = image.mean(0)
    image_edges = (gray[:, 1:] - gray[:, :-1]).abs() > 0.08
    seg_edges = segmentation[:, 1:] != segmentation[:, :-1]
    mirrored, straight = (image_edges & seg_edges.flip(-1)).sum(), (image_edges & seg_edges).sum()
    upside_down = (image_edges & seg_edges.flip(-2)).sum()
    assert mirrored > 1.4 * max(straight, upside_down), (mirrored, straight, upside_down)


def test_depth_and_cameras_reproject_between_the_two_cameras(recorded):
    batch = SimChannels(recorded).batch([0, LENGTH], CAMERAS)
    for i in range(2):
        depth, intrinsics, extrinsics = batch["depth"][i], batch["intrinsics"][i], batch["extrinsics"][i]
        points = backproject_depth(depth[0].double(), intrinsics[0].double(), extrinsics[0].double())
        points = points[torch.isfinite(points).all(-1)]
        in_wrist = world_to_camera(points, extrinsics[1].double())
        uv = project(in_wrist, intrinsics[1].double())
        inside = (in_wrist[:, 2] > 0.05) & (uv >= 0).all(-1) & (uv[:, 0] < 64) & (uv[:, 1] < 64)
        cols, rows = uv[inside].floor().long().unbind(-1)
        wrist_depth = depth[1].double()[rows, cols]
        predicted = in_wrist[inside, 2]
        seen = torch.isfinite(wrist_depth)
        relative = (wrist_depth[seen] - predicted[seen]).abs() / predicted[seen]
        assert seen.sum() > 50
        # most agentview points the wrist camera sees land on its depth (the rest are occluded)
        assert (relative < 0.05).float().mean() > 0.5, relative.median()


def test_the_pass_runs_on_the_recorded_dataset(recorded, tmp_path):
    from lerobot_gaussianwam.cache import GaussianCache
    from lerobot_gaussianwam.policies.gaussianwam_fastwam.configuration_gaussianwam_fastwam import (
        GaussianWamFastWamConfig,
        fastwam_layout,
    )
    from lerobot_gaussianwam.precompute import DatasetArgs, PrecomputeConfig, run_precompute
    from lerobot_gaussianwam.gaussian_field.config import FitOptimConfig, FitConfig
    from lerobot_gaussianwam.gaussian_field.pipeline import GaussianTeacher
    from lerobot_gaussianwam.gaussian_field.targets import targets_from_teacher_maps
    from lerobot_gaussianwam.image_frame import CAMERA, MIRROR
    from lerobot_gaussianwam.teachers.sim import sim_teacher_batch

    config = PrecomputeConfig(
        dataset=DatasetArgs(repo_id="local/libero", root=recorded),
        output_dir=tmp_path / "cache",
        batch_size=8,
        policy=GaussianWamFastWamConfig(preset="tiny", device="cpu"),
        direct_2d=True,
        fit=FitConfig(optim=FitOptimConfig(steps=5)),
    )
    summary = run_precompute(config)
    assert summary["frames"] == FRAMES
    cache = GaussianCache(tmp_path / "cache")
    valid = cache.lookup(torch.arange(FRAMES))["valid"]
    assert 0.3 < valid.float().mean() <= 1.0
    # the targets are mirrored to the stored images: the teacher's own depth map, flipped left-right
    inputs = sim_teacher_batch(SimChannels(recorded).batch([0], CAMERAS), 64, grid_size=14)
    obs = GaussianTeacher(FitConfig()).prepare(**inputs)
    direct = targets_from_teacher_maps(obs.features, obs.depth, obs.geo_valid)
    layout = fastwam_layout(CAMERAS)
    cached = cache.lookup(torch.tensor([0]), direct=True)["depth"].flatten()
    torch.testing.assert_close(cached, layout.compose(direct.converted(CAMERA, MIRROR)).depth.flatten().float())
    assert not torch.allclose(cached, layout.compose(direct).depth.flatten().float())


def test_scripted_controller_reaches_the_object_and_closes_on_it():
    import lerobot_gaussianwam  # noqa: F401
    from lerobot.envs.libero import LiberoEnv

    from lerobot_gaussianwam.lerobot_internals import libero_suite, libero_task_env

    from lerobot_gaussianwam.sim.libero_recorder import GraspScript

    env = LiberoEnv(
        libero_suite("libero_object"),
        0,
        "libero_object",
        obs_type="pixels_agent_pos",
        observation_width=32,
        observation_height=32,
        hard_reset=False,
    )
    try:
        obs, _ = env.reset(seed=0)
        problem = libero_task_env(env)
        script = GraspScript(problem, length=60, seed=0)
        start = np.linalg.norm(obs["robot_state"]["eef"]["pos"][:2] - problem.sim.data.body_xpos[script.grasp_body][:2])
        grippers = []
        for t in range(int(script.phase_ends[1])):  # above, then down
            action = script(t, obs)
            grippers.append(action[-1])
            obs, *_ = env.step(action)
        eef = obs["robot_state"]["eef"]["pos"]
        target = problem.sim.data.body_xpos[script.grasp_body]
        assert np.linalg.norm(eef[:2] - target[:2]) < min(0.04, 0.5 * start)
        assert eef[2] - target[2] < 0.08  # down at the object
        assert set(grippers) == {-1.0} and script.phase(int(script.phase_ends[1]))[1] == 1.0  # then it closes
    finally:
        env.close()


def test_recorder_refuses_unknown_tasks_and_controllers(tmp_path, capsys):
    from lerobot_gaussianwam.sim.libero_recorder import main

    for argv, message in (
        (["--controller=teleop"], "--controller must be one of scripted, explore, policy, got 'teleop'"),
        (
            ["--controller=policy"],
            "--controller=policy drives the episodes with --policy.path=CHECKPOINT, and only it does",
        ),
        (["--env.task_ids=[99]"], "libero_object has tasks 0..9, not [99]"),
        (  # LiberoEnv would wrap round to init state 0
            ["--first_init_state=49", "--num_episodes=2"],
            "--first_init_state=49 and --num_episodes=2 need init states 49..50, but libero_object task 0 has 50 "
            "(0..49)",
        ),
    ):
        with pytest.raises(SystemExit) as exit_info:
            main([*argv, f"--dataset.root={tmp_path / 'x'}"])
        assert exit_info.value.code == 2
        assert (
            capsys.readouterr().err.splitlines()[-1] == f"lerobot-gaussianwam-record: {message}"
        )  # after robosuite's warnings
    assert sorted(tmp_path.iterdir()) == []


def test_exploratory_actions_are_smooth_bounded_and_seeded():
    from lerobot_gaussianwam.sim.libero_recorder import exploratory_actions

    actions = exploratory_actions(40, seed=3)
    assert actions.shape == (40, 7) and np.abs(actions).max() <= 1.0
    assert np.array_equal(actions, exploratory_actions(40, seed=3)) and not np.array_equal(
        actions, exploratory_actions(40, seed=4)
    )
    # smooth: two sines of amplitude 0.3 at <= 0.08 cycles a step change by <= 2 * 0.3 * 2 pi * 0.08 a step
    assert np.abs(np.diff(actions[:, :6], axis=0)).max() <= 2 * 0.3 * 2 * np.pi * 0.08
    assert set(actions[:20, 6]) == {-1.0} and set(actions[20:, 6]) == {1.0}  # the gripper closes halfway
    assert actions[:, 2].mean() < 0  # drifting down towards the objects


def _frames(root: Path) -> list[dict]:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset("local/libero", root=root)
    return [dataset[i] for i in range(dataset.num_frames)]


@pytest.fixture(scope="module")
def perturbed_recordings(tmp_path_factory) -> dict[str, Path]:
    """Init state 1 (the fixture's second episode) recorded clean, under sensor noise and
    under paraphrased instructions, in one process."""
    from lerobot_gaussianwam.sim.libero_recorder import (
        LiberoDatasetArgs,
        LiberoRecordConfig,
        RecordEnvArgs,
        record_libero_dataset,
    )

    base = tmp_path_factory.mktemp("perturbed")
    roots = {}
    for name, kwargs in (
        ("clean", {}),
        ("noise", {"perturbation": "noise", "level": 5, "sim_channels": False}),
        ("language", {"perturbation": "language", "level": 5, "sim_channels": False}),
    ):
        roots[name] = base / name
        record_libero_dataset(
            LiberoRecordConfig(
                env=RecordEnvArgs(task="libero_object", task_ids=[0]),
                num_episodes=1,
                episode_length=LENGTH,
                image_size=64,
                dataset=LiberoDatasetArgs(root=roots[name]),
                first_init_state=1,
                **kwargs,
            )
        )
    return roots


def test_first_init_state_starts_where_the_fixtures_second_episode_starts(recorded, perturbed_recordings):
    second_episode = _frames(recorded)[LENGTH:]
    again = _frames(perturbed_recordings["clean"])
    for key in ("observation.state", "action", "observation.images.image2"):
        torch.testing.assert_close(torch.stack([f[key] for f in again]), torch.stack([f[key] for f in second_episode]))


def test_a_noise_recording_corrupts_the_agentview_only_and_keeps_the_scripted_actions(perturbed_recordings):
    clean, noisy = _frames(perturbed_recordings["clean"]), _frames(perturbed_recordings["noise"])
    for key in ("action", "observation.state", "observation.images.image2"):
        torch.testing.assert_close(torch.stack([f[key] for f in noisy]), torch.stack([f[key] for f in clean]))
    change = (noisy[0]["observation.images.image"] - clean[0]["observation.images.image"]).abs().mean()
    assert change > 0.02
    assert not (perturbed_recordings["noise"] / "sim_channels").exists()  # --sim_channels=false


def test_a_language_recording_stores_the_paraphrase_in_an_unchanged_scene(perturbed_recordings):
    clean, paraphrased = _frames(perturbed_recordings["clean"]), _frames(perturbed_recordings["language"])
    assert clean[0]["task"] == "pick up the alphabet soup and place it in the basket"
    assert paraphrased[0]["task"] != clean[0]["task"] and len(paraphrased[0]["task"]) > len(clean[0]["task"])
    torch.testing.assert_close(paraphrased[0]["observation.images.image"], clean[0]["observation.images.image"])


def test_the_channels_name_the_body_of_every_geom(recorded):
    from lerobot_gaussianwam.sim_channels import episode_geom_bodies

    bodies = episode_geom_bodies(recorded, 0)
    segmentation = SimChannels(recorded).batch([0], CAMERAS)["segmentation"]
    assert int(segmentation.max()) < len(bodies)
    assert any(b.startswith("robot0_") for b in bodies) and any(b.startswith("alphabet_soup") for b in bodies)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"perturbation": "wind"}, r"--perturbation='wind' is not one of \['background', 'camera'"),
        ({"perturbation": "camera", "level": 0}, r"--level must be in 1..5, got 0"),
        ({"first_init_state": -1}, r"--first_init_state must be >= 0, got -1"),
        ({"num_episodes": 0}, r"--num_episodes must be an integer >= 1, got 0"),
        ({"image_size": -64}, r"--image_size must be an integer >= 1, got -64"),
    ],
)
def test_the_recorder_refuses_bad_perturbation_settings(kwargs, message):
    from lerobot_gaussianwam.sim.libero_recorder import LiberoRecordConfig

    with pytest.raises(ValueError, match=message):
        LiberoRecordConfig(**kwargs)


def test_recording_over_a_dataset_that_holds_more_than_its_recording_is_refused(recorded, tmp_path):
    from lerobot_gaussianwam.files import OutputRefused
    from lerobot_gaussianwam.sim.libero_recorder import (
        LiberoDatasetArgs,
        LiberoRecordConfig,
        RecordEnvArgs,
        record_libero_dataset,
    )

    copy = tmp_path / "dataset"
    shutil.copytree(recorded, copy)
    (copy / "gaussian_cache").mkdir()
    (copy / "gaussian_cache" / "manifest.json").write_text("{}")  # a pass's cache: not the recorder's to delete
    before = {str(p): p.read_bytes() for p in copy.rglob("*") if p.is_file()}
    with pytest.raises(
        OutputRefused,
        match=rf"^--dataset.root={copy} is an earlier recorded dataset but also holds files "
        r"it did not write \(gaussian_cache/manifest.json\)",
    ):
        record_libero_dataset(
            LiberoRecordConfig(
                env=RecordEnvArgs(task="libero_object", task_ids=[0]),
                num_episodes=1,
                episode_length=2,
                image_size=64,
                dataset=LiberoDatasetArgs(root=copy),
            )
        )
    assert {str(p): p.read_bytes() for p in copy.rglob("*") if p.is_file()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dataset"]
