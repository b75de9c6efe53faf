"""Image frames: one conversion for maps, token grids, pictures and warps."""

import numpy as np
import pytest
import torch

from lerobot_gaussianwam.distillation.image_warp import warp_targets
from lerobot_gaussianwam.gaussian_field.layout import TokenLayout
from lerobot_gaussianwam.image_frame import (
    CAMERA,
    CHANNELS_LAST,
    MIRROR,
    OF_ITS_IMAGES,
    convert,
    frame_named,
    teacher_frame,
)

ALL_FRAMES = [frame_named(name) for name in ("none", "horizontal", "vertical", "both")]
GRID = torch.arange(12.0).reshape(3, 4)  # rows 0..2, columns 0..3


def test_a_frame_flips_the_rows_and_columns_it_names():
    assert torch.equal(convert(GRID, CAMERA, MIRROR), GRID.flip(-1))
    assert torch.equal(convert(GRID, CAMERA, frame_named("vertical")), GRID.flip(-2))
    assert torch.equal(convert(GRID, MIRROR, frame_named("both")), GRID.flip(-2))  # they differ by the rows
    assert torch.equal(convert(GRID, MIRROR, MIRROR), GRID)


@pytest.mark.parametrize("source", ALL_FRAMES)
@pytest.mark.parametrize("target", ALL_FRAMES)
def test_converting_there_and_back_gives_the_maps_back(source, target):
    assert torch.equal(convert(convert(GRID, source, target), target, source), GRID)
    assert source.then(source.change_to(target)) == target


def test_channels_last_maps_and_pictures_flip_along_their_own_columns():
    grid = torch.arange(24.0).reshape(1, 3, 4, 2)  # [B, H, W, C]
    assert torch.equal(convert(grid, CAMERA, MIRROR, CHANNELS_LAST), grid.flip(2))
    picture = np.arange(24, dtype=np.uint8).reshape(2, 4, 3)  # [H, W, 3]
    np.testing.assert_array_equal(convert(picture, CAMERA, MIRROR, CHANNELS_LAST), picture[:, ::-1])


@pytest.mark.parametrize("frame", ALL_FRAMES)
def test_a_frames_warp_moves_the_targets_as_its_flips_move_the_maps(frame):
    layout = TokenLayout("one", ((0,),), (4, 4))
    generator = torch.Generator().manual_seed(0)
    targets = {
        "semantic": torch.randn(2, 1, 4, 4, 3, generator=generator),
        "depth": torch.rand(2, 1, 4, 4, generator=generator),
        "alpha": torch.rand(2, 1, 4, 4, generator=generator),
        "valid": torch.rand(2, 1, 4, 4, generator=generator) > 0.3,
    }
    moved = warp_targets(targets, [frame.warp(2)[:, None]], layout)
    assert torch.equal(moved["valid"], frame.apply(targets["valid"]))
    torch.testing.assert_close(
        moved["depth"], torch.where(moved["valid"], frame.apply(targets["depth"]), 0.0), rtol=0, atol=1e-6
    )
    semantic = frame.apply(targets["semantic"], CHANNELS_LAST)
    torch.testing.assert_close(moved["semantic"][moved["valid"]], semantic[moved["valid"]], rtol=0, atol=1e-6)


def test_a_teacher_of_images_takes_their_frame_and_a_camera_teacher_keeps_its_own():
    assert teacher_frame(OF_ITS_IMAGES, MIRROR) == MIRROR
    assert teacher_frame(CAMERA, MIRROR) == CAMERA


def test_an_unknown_flip_name_is_refused():
    with pytest.raises(
        ValueError, match=r"an image flip is one of \['none', 'horizontal', 'vertical', 'both'\], got 'diagonal'"
    ):
        frame_named("diagonal")


def test_a_teacher_frame_that_is_neither_is_refused():
    with pytest.raises(TypeError, match=r"a teacher's MAP_FRAME is an ImageFrame or 'of its images', got 'cameras'"):
        teacher_frame("cameras", CAMERA)
