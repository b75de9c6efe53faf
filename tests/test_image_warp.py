"""Targets that follow the images: a transform's warp moves the targets on the token grid
exactly where torchvision moves the pixels."""

import pytest
import torch
import torch.nn.functional as F
from torchvision.transforms.v2 import functional as TF

from lerobot_gaussianwam.distillation.image_warp import (
    crop_warp,
    identity_warp,
    rotation_warp,
    warp_targets,
)
from lerobot_gaussianwam.gaussian_field.layout import TokenLayout
from lerobot_gaussianwam.image_frame import MIRROR
from lerobot_gaussianwam.policies.cosmos_policy.images import ImageAugmentation, augment, draw_augmentation

ONE_VIEW = TokenLayout("one", ((0,),), (14, 14))
TWO_VIEWS = TokenLayout("two", ((0, 1),), (7, 7))


def coordinate_images(batch: int, height: int, width: int) -> torch.Tensor:  # [B, 3, H, W] in [0, 1]
    """Each pixel holds its own centre (x, y) in normalised coordinates, mapped to [0, 1],
    and a third channel of 1 that a transform's black fill sets to 0."""
    x = (torch.arange(width) + 0.5) / width
    y = (torch.arange(height) + 0.5) / height
    return (
        torch.stack([x.expand(height, width), y[:, None].expand(height, width), torch.ones(height, width)])[None]
        .expand(batch, 3, height, width)
        .clone()
    )


def coordinate_targets(batch: int, layout: TokenLayout) -> dict[str, torch.Tensor]:
    """Targets whose semantic channels are each cell centre's normalised (x, y) in its view."""
    frames, h, w = layout.token_grid
    view_h, view_w = layout.view_tokens
    centres = coordinate_images(1, view_h, view_w)[0, :2] * 2 - 1  # [2, h, w]
    semantic = centres.permute(1, 2, 0).repeat(1, w // view_w, 1)  # [h, w, 2], every view alike
    return {
        "semantic": semantic.expand(batch, frames, h, w, 2).clone(),
        "depth": torch.ones(batch, frames, h, w),
        "alpha": torch.ones(batch, frames, h, w),
        "valid": torch.ones(batch, frames, h, w, dtype=torch.bool),
    }


def seen_by_cells(images: torch.Tensor, cells: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """The normalised original coordinates [B, h, w, 2] each token cell of transformed
    coordinate images sees (the mean over its pixels), and the part of the cell that is not fill [B, h, w]."""
    mean = F.adaptive_avg_pool2d(images, cells)  # [B, 3, h, w]
    return (mean[:, :2] * 2 - 1).permute(0, 2, 3, 1), mean[:, 2]


def assert_targets_name_the_pixels_seen(moved: dict, images: torch.Tensor, cells: tuple[int, int]) -> None:
    seen, shown = seen_by_cells(images, cells)
    valid, unfilled = moved["valid"][:, 0], shown > 0.999
    token = 2 / cells[1]
    error = (moved["semantic"][:, 0] - seen).abs().amax(-1)[valid & unfilled]
    assert unfilled.float().mean() > 0.5 and valid[unfilled].all()  # what the image still shows keeps its targets
    assert error.max() < token and error.mean() < 0.1 * token, (error.max() / token, error.mean() / token)
    assert not valid[shown == 0].any()  # what the transform brought in from outside has none


def augmentation_without_colour(**kwargs) -> ImageAugmentation:
    # The coordinates are read back from the pixels' colours, so the colour jitter stays off here.
    return ImageAugmentation(brightness=0.0, contrast=0.0, saturation=0.0, hue=0.0, **kwargs)


@pytest.mark.parametrize(
    "augmentation",
    [
        augmentation_without_colour(rotation_degrees=0.0),
        augmentation_without_colour(crop_area=1.0, rotation_degrees=30.0),
        augmentation_without_colour(crop_area=0.7, rotation_degrees=30.0),
    ],
    ids=["crop", "rotation", "crop and rotation"],
)
def test_after_the_cosmos_augmentation_every_valid_target_names_the_pixel_it_sits_on(augmentation):
    images = coordinate_images(6, 224, 224)
    draws = draw_augmentation(6, 224, augmentation, generator=torch.Generator().manual_seed(0))
    augmented = augment(images[:, None], draws, augmentation)[:, 0]
    moved = warp_targets(
        coordinate_targets(6, ONE_VIEW), [w[:, None] for w in draws.warp_stages(augmentation, 224)], ONE_VIEW
    )
    assert_targets_name_the_pixels_seen(moved, augmented, (14, 14))


def test_a_flip_mirrors_the_targets_exactly():
    targets = coordinate_targets(2, ONE_VIEW)
    moved = warp_targets(targets, [MIRROR.warp(2)[:, None]], ONE_VIEW)
    torch.testing.assert_close(moved["semantic"], targets["semantic"].flip(3), rtol=0, atol=1e-6)
    assert moved["valid"].all()
    assert_targets_name_the_pixels_seen(moved, coordinate_images(2, 224, 224).flip(-1), (14, 14))


def test_a_rotation_of_a_wide_image_is_a_rotation_in_pixels():
    images = coordinate_images(2, 112, 224)
    degrees = torch.tensor([25.0, -40.0])
    rotated = torch.stack(
        [TF.rotate(images[b], float(degrees[b]), interpolation=TF.InterpolationMode.NEAREST) for b in range(2)]
    )
    layout = TokenLayout("wide", ((0,),), (7, 14))
    moved = warp_targets(coordinate_targets(2, layout), [rotation_warp(degrees, (112, 224))[:, None]], layout)
    assert_targets_name_the_pixels_seen(moved, rotated, (7, 14))


def test_a_crop_shows_its_own_corner_at_the_output_corner():
    theta = crop_warp(torch.tensor([10.0]), torch.tensor([20.0]), 100.0, 50.0, (200, 100))
    corner = theta[0] @ torch.tensor([-1.0, -1.0, 1.0])
    torch.testing.assert_close(corner, torch.tensor([2 * 20 / 100 - 1, 2 * 10 / 200 - 1]))


def test_the_identity_keeps_targets_bit_for_bit_and_each_view_moves_on_its_own():
    g = torch.Generator().manual_seed(0)
    targets = {
        "semantic": torch.randn(2, 1, 7, 14, 4, generator=g),
        "depth": torch.rand(2, 1, 7, 14, generator=g),
        "alpha": torch.rand(2, 1, 7, 14, generator=g),
        "valid": torch.rand(2, 1, 7, 14, generator=g) < 0.7,
    }
    warps = torch.stack([identity_warp(2), MIRROR.warp(2)], dim=1)  # view 0 kept, view 1 mirrored
    moved = warp_targets(targets, [warps], TWO_VIEWS)
    left, right = slice(0, 7), slice(7, 14)
    assert torch.equal(moved["valid"][..., left], targets["valid"][..., left])
    kept = targets["valid"][..., left]
    torch.testing.assert_close(moved["depth"][..., left][kept], targets["depth"][..., left][kept], rtol=0, atol=1e-6)
    assert torch.equal(moved["valid"][..., right], targets["valid"][..., right].flip(-1))
    mirrored = targets["valid"][..., right].flip(-1)
    torch.testing.assert_close(
        moved["semantic"][..., right, :][mirrored],
        targets["semantic"][..., right, :].flip(-2)[mirrored],
        rtol=0,
        atol=1e-5,
    )
    assert (moved["depth"][~moved["valid"]] == 0).all()


def test_a_cell_is_never_interpolated_into_validity():
    targets = coordinate_targets(1, ONE_VIEW)
    targets["valid"][0, 0, 5, 5] = False
    half_cell_right = identity_warp(1)
    half_cell_right[0, 0, 2] = 1 / 14  # every cell reads half a cell to its right
    moved = warp_targets(targets, [half_cell_right[:, None]], ONE_VIEW)
    invalid = (~moved["valid"][0, 0]).nonzero().tolist()
    assert invalid == [[5, 4], [5, 5]]  # the two cells whose samples touch the invalid one; the border stays valid


def test_warps_must_give_one_per_sample_and_view():
    with pytest.raises(
        ValueError,
        match=r"^image warps have shape \[2, 1, 2, 3\], expected \[2, 2, 2, 3\] "
        r"\(one per sample and view of layout 'two'\)$",
    ):
        warp_targets(coordinate_targets(2, TWO_VIEWS), [identity_warp(2)[:, None]], TWO_VIEWS)
