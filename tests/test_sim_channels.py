"""The simulator channels' side store: written per episode, read lazily, no simulator needed."""

import os
import re
import shutil
import subprocess
import sys
import tarfile
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from documented_commands import script_module
from safetensors.torch import load_file

from lerobot_gaussianwam.sim_channels import (
    SimChannels,
    episode_geom_bodies,
    episode_path,
    keep_sim_channels,
    write_sim_episode,
)

PACK = "bench/pack_gpu_study_data.py"

CAMERAS = ["observation.images.front", "observation.images.side"]


def views(frames: int, offset: float) -> list:
    """``frames`` instants of two 4 x 5 cameras whose depth tells the frame apart."""
    return [
        SimpleNamespace(
            depth=np.full((2, 4, 5), offset + t, dtype=np.float32),
            segmentation=np.full((2, 4, 5), t % 3, dtype=np.int32),
            intrinsics=np.tile(np.eye(3, dtype=np.float32), (2, 1, 1)),
            extrinsics=np.tile(np.eye(3, 4, dtype=np.float32), (2, 1, 1)),
        )
        for t in range(frames)
    ]


@pytest.fixture
def three_episodes(tmp_path):
    first = 0
    for episode, frames in enumerate((3, 2, 4)):
        write_sim_episode(
            tmp_path,
            episode,
            first,
            views(frames, 100.0 * episode),
            CAMERAS,
            image_flip="horizontal",
            geom_bodies=["world", "robot0_base", f"object_{episode}"],
        )
        first += frames
    return tmp_path


def test_frames_of_any_episode_come_back_in_the_cameras_asked_for(three_episodes):
    channels = SimChannels(three_episodes)
    assert channels.cameras == CAMERAS and channels.image_flip == "horizontal"
    batch = channels.batch(
        [4, 0, 8], list(reversed(CAMERAS))
    )  # episode 1 frame 1, episode 0 frame 0, episode 2 frame 3
    assert batch["depth"].shape == (3, 2, 4, 5)
    assert batch["depth"][:, 0, 0, 0].tolist() == [101.0, 0.0, 203.0]
    assert batch["segmentation"][:, 1, 0, 0].tolist() == [1, 0, 0]


def test_episodes_are_loaded_when_asked_for_and_the_oldest_dropped(three_episodes):
    channels = SimChannels(three_episodes, cached_episodes=1)
    assert len(channels._cache) == 0  # opening reads the frame indices only
    channels.batch([0], CAMERAS)
    late = channels.batch([7], CAMERAS)
    assert list(channels._cache) == [2]
    on_disk = load_file(episode_path(three_episodes, 2))
    torch.testing.assert_close(late["depth"][0], on_disk["depth"][2])  # frame 7 = its third


def test_a_frame_outside_every_episode_is_named(three_episodes):
    with pytest.raises(ValueError, match="frame 9 has no simulator channels"):
        SimChannels(three_episodes).batch([9], CAMERAS)


def test_each_episode_names_its_geoms_bodies(three_episodes):
    assert episode_geom_bodies(three_episodes, 2) == ["world", "robot0_base", "object_2"]


def test_an_unknown_image_flip_is_refused_before_anything_is_written(tmp_path):
    with pytest.raises(ValueError, match=r"image_flip must be one of \('none', 'horizontal'\), got 'vertical'"):
        write_sim_episode(tmp_path, 0, 0, views(1, 0.0), CAMERAS, image_flip="vertical")
    assert not episode_path(tmp_path, 0).exists()


def test_reading_channels_and_the_pass_import_no_simulator():
    code = (
        "import os, sys, lerobot_gaussianwam.sim_channels, lerobot_gaussianwam.teachers.sim, lerobot_gaussianwam.precompute; "
        "import lerobot_gaussianwam.sim.camera_views; "
        "print(sorted(m for m in ('mujoco', 'robosuite') if m in sys.modules), os.environ.get('MUJOCO_GL'))"
    )
    environment = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=environment)
    assert out.stdout.strip() == "[] None"  # nor the renderer's GL choice


def test_kept_channels_read_as_before_and_a_dropped_one_is_named(three_episodes):
    before = SimChannels(three_episodes).batch([0, 4, 8], CAMERAS)
    keep_sim_channels(three_episodes, ("segmentation",))
    channels = SimChannels(three_episodes)
    assert channels.image_flip == "horizontal" and episode_geom_bodies(three_episodes, 1)[2] == "object_1"
    kept = channels.batch([0, 4, 8], CAMERAS, ("segmentation",))
    assert list(kept) == ["segmentation"]
    torch.testing.assert_close(kept["segmentation"], before["segmentation"], rtol=0, atol=0)
    assert sorted(load_file(episode_path(three_episodes, 2))) == ["index", "segmentation"]
    message = f"{episode_path(three_episodes, 0)} holds no ['depth', 'intrinsics', 'extrinsics'] channels, only ['segmentation']"
    with pytest.raises(ValueError, match=re.escape(message)):
        channels.batch([0], CAMERAS)


def test_keeping_an_unknown_channel_is_refused_and_the_files_stay_whole(three_episodes):
    before = episode_path(three_episodes, 0).read_bytes()
    with pytest.raises(
        ValueError,
        match=r"^the simulator channels are \('depth', 'segmentation', 'intrinsics', 'extrinsics'\), not \['rgb'\]$",
    ):
        keep_sim_channels(three_episodes, ("segmentation", "rgb"))
    assert episode_path(three_episodes, 0).read_bytes() == before


def test_the_gpu_studys_pack_holds_the_data_with_the_segmentation_only(three_episodes, tmp_path, capsys):
    data = tmp_path / "study_data"
    shutil.copytree(three_episodes / "sim_channels", data / "train" / "sim_channels")
    (data / "train" / "meta.json").write_text('{"frames": 9}')
    output = tmp_path / "out" / "data.tar.gz"
    script_module(PACK).main([f"--data_dir={data}", f"--output={output}"])
    with tarfile.open(output) as tar:
        tar.extractall(tmp_path / "unpacked", filter="data")
    unpacked = tmp_path / "unpacked" / "study_data" / "train"
    assert (unpacked / "meta.json").read_text() == '{"frames": 9}'
    packed = load_file(episode_path(unpacked, 1))
    assert sorted(packed) == ["index", "segmentation"]
    torch.testing.assert_close(packed["segmentation"], load_file(episode_path(three_episodes, 1))["segmentation"])
    assert "depth" in load_file(episode_path(data / "train", 1))  # the data folder is left whole
    assert sorted(p.name for p in output.parent.iterdir()) == ["data.tar.gz"]  # no staging left behind
    line = capsys.readouterr().out.strip()
    assert line.startswith(f"{output}: ") and line.endswith(" MB unpacked (simulator channels: segmentation only)")


def test_packing_without_recordings_names_the_step_that_makes_them(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        script_module(PACK).main([f"--data_dir={tmp_path}", f"--output={tmp_path / 'data.tar.gz'}"])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err == (
        f"pack_gpu_study_data: {tmp_path} holds no study recordings (train/): run make gpu-study-data\n"
    )
    assert not (tmp_path / "data.tar.gz").exists()
