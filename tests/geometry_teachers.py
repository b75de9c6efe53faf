"""What every multi-view geometry teacher must do, checked the same way for each."""

from __future__ import annotations

from typing import Callable

import torch


def assert_reloads_alike_and_views_attend(make_teacher: Callable, images: torch.Tensor, out: dict) -> None:
    """``out`` (the teacher's prediction for ``images`` [B, V, 3, H, W]) is the same from a
    second load of the same weights, and view 0's depth depends on view 1's image."""
    teacher = make_teacher()
    again = teacher.predict(images)
    for key in out:
        assert torch.equal(out[key], again[key]), key
    other = images.clone()
    other[:, 1] = torch.rand_like(other[:, 1])
    assert not torch.equal(teacher.predict(other)["depth"][:, 0], out["depth"][:, 0])


def assert_cameras_and_maps_on_the_camera_grid(out: dict, shape: tuple[int, int, int, int]) -> None:
    """``out`` holds depth and confidence on the cameras' ``shape`` [B, V, H, W] grid (depth > 0,
    confidence >= 1), their intrinsics, and rotations (orthonormal, det 1) with translations."""
    batch, views = shape[:2]
    assert out["depth"].shape == out["confidence"].shape == shape
    assert out["intrinsics"].shape == (batch, views, 3, 3) and out["extrinsics"].shape == (batch, views, 3, 4)
    assert (out["depth"] > 0).all() and (out["confidence"] >= 1).all()
    rotation = out["extrinsics"][..., :3]
    eye = torch.eye(3).expand(batch, views, 3, 3)
    torch.testing.assert_close(rotation @ rotation.transpose(-1, -2), eye, atol=1e-5, rtol=0)
    assert torch.allclose(torch.linalg.det(rotation), torch.ones(batch, views), atol=1e-5)
