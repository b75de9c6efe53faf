import pytest
import torch

from conftest import look_at_extrinsics, pinhole
from lerobot_gaussianwam.gaussian_field.cameras import (
    backproject_depth,
    camera_centers,
    check_cameras,
    geometry_valid_mask,
    pixel_centers,
    project,
    resize_features_to_grid,
    resize_to_grid,
    world_to_camera,
)
from lerobot_gaussianwam.gaussian_field.config import GeometryMaskConfig


def test_backproject_then_project_returns_cell_centres():
    intrinsics = pinhole(14)
    extrinsics = look_at_extrinsics((0.3, -0.8, 0.9), (0.0, 0.0, 0.1))
    depth = torch.rand(14, 14) * 2 + 0.5
    points = backproject_depth(depth, intrinsics, extrinsics)
    camera_points = world_to_camera(points, extrinsics)
    torch.testing.assert_close(camera_points[:, 2], depth.flatten(), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(
        project(camera_points, intrinsics), pixel_centers(14, 14).reshape(-1, 2), atol=1e-4, rtol=0
    )


def test_extrinsics_are_opencv_camera_from_world():
    extrinsics = look_at_extrinsics((0.0, -1.0, 0.0), (0.0, 0.0, 0.0))
    torch.testing.assert_close(camera_centers(extrinsics), torch.tensor([0.0, -1.0, 0.0]), atol=1e-6, rtol=0)
    # The looked-at point is straight ahead (+z) at distance 1; world up is image up (-y).
    ahead = world_to_camera(torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.5]]), extrinsics)
    torch.testing.assert_close(ahead[0], torch.tensor([0.0, 0.0, 1.0]), atol=1e-6, rtol=0)
    assert ahead[1, 1] < 0


def test_resize_to_grid_scales_intrinsics_consistently():
    intrinsics = pinhole(224)[None, None]
    extrinsics = look_at_extrinsics((0.2, -0.7, 0.8), (0.0, 0.0, 0.0))[None, None]
    point = torch.tensor([[0.05, 0.02, 0.03]])
    depth = torch.rand(1, 1, 224, 224) + 1
    _, _, intrinsics_grid = resize_to_grid(depth, torch.ones_like(depth), intrinsics, 14)
    cam = world_to_camera(point, extrinsics[0, 0])
    full = project(cam, intrinsics[0, 0])
    grid = project(cam, intrinsics_grid[0, 0])
    torch.testing.assert_close(grid, full * 14 / 224, atol=1e-5, rtol=1e-5)


def test_resize_to_grid_takes_the_depth_under_each_cell_centre():
    depth = torch.arange(28 * 28, dtype=torch.float32).reshape(1, 1, 28, 28)
    depth_grid, conf_grid, _ = resize_to_grid(depth, depth.clone(), pinhole(28)[None, None], 14)
    # Cell (i, j) covers pixels 2i..2i+1; its centre at pixel coordinate 2i + 1 lies in pixel 2i + 1.
    expected = depth[0, 0, 1::2, 1::2]
    torch.testing.assert_close(depth_grid[0, 0], expected)
    torch.testing.assert_close(conf_grid[0, 0], expected)


def test_resize_features_area_averages():
    features = torch.arange(16, dtype=torch.float32).reshape(1, 1, 1, 4, 4)
    pooled = resize_features_to_grid(features, 2)
    assert pooled.shape == (1, 1, 2, 2, 1)
    torch.testing.assert_close(pooled[0, 0, :, :, 0], torch.tensor([[2.5, 4.5], [10.5, 12.5]]))


def test_geometry_mask_rejects_nan_inf_negative_and_low_confidence():
    depth = torch.tensor([[[[1.0, float("nan"), float("inf"), -1.0, 0.0, 2.0]]]])
    conf = torch.tensor([[[[0.9, 0.9, 0.9, 0.9, 0.9, 0.1]]]])
    mask = geometry_valid_mask(depth, conf, GeometryMaskConfig(mode="absolute", threshold=0.5))
    assert mask.tolist() == [[[[True, False, False, False, False, False]]]]


def test_geometry_mask_quantile_is_per_view():
    depth = torch.ones(1, 2, 1, 10)
    conf = torch.stack([torch.arange(10.0), 100 + torch.arange(10.0)])[None, :, None]
    mask = geometry_valid_mask(depth, conf, GeometryMaskConfig(mode="quantile", quantile=0.5))
    # Each view keeps its own upper half, whatever its confidence scale.
    assert mask.sum(-1).flatten().tolist() == [5, 5]
    all_nan = geometry_valid_mask(depth, torch.full_like(conf, float("nan")), GeometryMaskConfig(mode="quantile"))
    assert not all_nan.any()


def test_bad_cameras_are_refused_with_a_clear_message():
    with pytest.raises(ValueError, match="intrinsics contain NaN"):
        check_cameras(torch.full((1, 2, 3, 3), float("nan")), torch.zeros(1, 2, 3, 4))
    with pytest.raises(ValueError, match=r"extrinsics must be \[..., 3, 4\]"):
        check_cameras(torch.eye(3)[None], torch.zeros(1, 3, 3))
