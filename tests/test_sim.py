import numpy as np
import pytest
import torch

from lerobot_gaussianwam.sim.mujoco_cameras import CameraRenderer, camera_id
from lerobot_gaussianwam.sim.tabletop import CAMERAS, make_tabletop
from lerobot_gaussianwam.gaussian_field.cameras import backproject_depth, project, world_to_camera
from lerobot_gaussianwam.teachers.sim import segmentation_codes, sim_teacher_inputs


def test_depth_and_cameras_reproject_consistently_between_the_two_views(tabletop_views):
    views = tabletop_views
    depth = torch.from_numpy(views.depth)
    intrinsics, extrinsics = torch.from_numpy(views.intrinsics), torch.from_numpy(views.extrinsics)
    height, width = depth.shape[1:]
    points = backproject_depth(depth[0], intrinsics[0], extrinsics[0])
    in_second = world_to_camera(points, extrinsics[1])
    uv = project(in_second, intrinsics[1])
    inside = torch.isfinite(points).all(-1) & (uv >= 0).all(-1) & (uv[:, 0] < width) & (uv[:, 1] < height)
    pixel = uv[inside].long()
    seen_depth = depth[1][pixel[:, 1], pixel[:, 0]]
    error = (seen_depth - in_second[inside, 2]).abs()
    # Visible points land on their own surface; occluded ones are hidden by a nearer one,
    # so the second camera never sees farther than the point.
    assert inside.sum() > 1000
    assert error.nanmedian() < 0.01
    assert (seen_depth <= in_second[inside, 2] + 0.03)[torch.isfinite(seen_depth)].float().mean() > 0.97


def test_segmentation_and_missing_geometry_agree(tabletop_views):
    views = tabletop_views
    assert views.rgb.dtype == np.uint8 and views.rgb.shape == (2, 112, 112, 3)
    missing = np.isnan(views.depth)
    assert missing.any() and not missing.all()
    assert ((views.segmentation < 0) == missing).all()


def test_segmentation_codes_are_fixed_unit_vectors_per_id():
    ids = torch.tensor([[3, -1], [7, 3]])
    codes = segmentation_codes(ids, dim=16, seed=0)
    assert codes.shape == (2, 2, 16)
    torch.testing.assert_close(codes[0, 0], codes[1, 1])
    assert codes[0, 1].abs().sum() == 0
    torch.testing.assert_close(codes[[0, 1], [0, 0]].norm(dim=-1), torch.ones(2))
    # An id's code does not depend on the other ids present.
    torch.testing.assert_close(segmentation_codes(torch.tensor([3]), dim=16)[0], codes[0, 0])
    assert not torch.allclose(segmentation_codes(torch.tensor([3]), dim=16, seed=1)[0], codes[0, 0])


def test_sim_teacher_inputs_shapes(tabletop_views):
    inputs = sim_teacher_inputs(tabletop_views, feature_dim=64)
    assert inputs["depth"].shape == (1, 2, 112, 112)
    assert inputs["features"].shape == (1, 2, 64, 112, 112)
    assert set(inputs["confidence"].unique().tolist()) == {0.0, 1.0}


def test_unknown_camera_names_are_refused():
    model, _ = make_tabletop(0)
    with pytest.raises(ValueError, match=r"no camera named 'top' in the model; it has \['front', 'side'\]"):
        camera_id(model, "top")
    assert CAMERAS == ("front", "side")


def test_scene_seed_moves_objects():
    model_a, data_a = make_tabletop(0)
    model_b, data_b = make_tabletop(1)
    with CameraRenderer(model_a, 32, 32) as ra, CameraRenderer(model_b, 32, 32) as rb:
        a, b = ra.render(data_a, ["front"]), rb.render(data_b, ["front"])
    assert not np.array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.extrinsics, b.extrinsics)


def test_pooled_codes_equal_pooling_the_full_code_map():
    from lerobot_gaussianwam.gaussian_field.cameras import resize_features_to_grid
    from lerobot_gaussianwam.teachers.sim import pooled_segmentation_codes

    ids = torch.randint(-1, 5, (2, 2, 56, 56))
    full = segmentation_codes(ids, dim=16).permute(0, 1, 4, 2, 3)
    expected = resize_features_to_grid(full, 14).permute(0, 1, 4, 2, 3)
    torch.testing.assert_close(pooled_segmentation_codes(ids, 14, dim=16), expected, atol=1e-6, rtol=1e-5)


def test_the_tabletop_recorder_refuses_sizes_that_record_nothing():
    from lerobot_gaussianwam.config_errors import ConfigError
    from lerobot_gaussianwam.sim.tabletop_dataset import RecordConfig

    with pytest.raises(ConfigError, match=r"^--episode_length must be an integer >= 1, got 0$"):
        RecordConfig(episode_length=0)


def test_the_tabletop_recorder_writes_a_new_dataset_or_nothing(tabletop_root, tmp_path):
    from lerobot_gaussianwam.files import OutputRefused
    from lerobot_gaussianwam.sim.tabletop_dataset import record_tabletop_dataset

    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    with pytest.raises(
        OutputRefused,
        match=r"--dataset.root=.*mine already exists and is not written by this package as a "
        r"recorded dataset \(1 files: notes.txt\)",
    ):
        record_tabletop_dataset(tmp_path / "mine", num_episodes=1, episode_length=1)
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["mine", "notes.txt"]
    assert sorted(p.name for p in tabletop_root.iterdir()) == [
        ".gaussianwam_output.json",
        "data",
        "images",
        "meta",
        "sim_channels",
    ]
