import pytest
import torch

from lerobot_gaussianwam.policies.gaussianwam_fastwam.configuration_gaussianwam_fastwam import fastwam_layout
from lerobot_gaussianwam.gaussian_field.layout import TokenLayout, layout_dict
from lerobot_gaussianwam.gaussian_field.targets import TargetMaps

TWO_CAMERAS = ["observation.images.front", "observation.images.side"]


def maps_with_view_values(views=2, grid=14, channels=4):
    """View v holds value v + 1 everywhere; every cell valid."""
    values = torch.arange(1, views + 1, dtype=torch.float32)[None, :, None, None].expand(1, views, grid, grid)
    return TargetMaps(
        semantic=values[..., None].expand(-1, -1, -1, -1, channels).clone(),
        depth=values.clone(),
        alpha=torch.full((1, views, grid, grid), 0.5),
        valid=torch.ones(1, views, grid, grid, dtype=torch.bool),
    )


def test_fastwam_layout_puts_two_views_side_by_side_on_7_by_14_tokens():
    layout = fastwam_layout(TWO_CAMERAS)
    assert layout.token_grid == (1, 7, 14) and layout.num_tokens == 98
    tokens = layout.compose(maps_with_view_values())
    assert tokens.depth.shape == (1, 1, 7, 14) and tokens.semantic.shape == (1, 1, 7, 14, 4)
    assert (tokens.depth[0, 0, :, :7] == 1).all() and (tokens.depth[0, 0, :, 7:] == 2).all()
    assert tokens.valid.all()


def test_fastwam_layout_tiles_the_cameras_in_sorted_key_order_at_any_count():
    layout = fastwam_layout(["observation.images.image2", "observation.images.image"])
    assert layout.cameras == ("observation.images.image", "observation.images.image2")
    three = fastwam_layout(
        ["observation.images.head_camera", "observation.images.left_camera", "observation.images.right_camera"],
        image_size=(224, 672),
    )
    assert three.token_grid == (1, 7, 21) and three.view_tokens == (7, 7)
    tokens = three.compose(maps_with_view_values(views=3))
    assert [tokens.depth[0, 0, 0, 7 * v].item() for v in range(3)] == [1.0, 2.0, 3.0]
    assert layout_dict(three) == {
        "name": "fastwam",
        "frames": [[0, 1, 2]],
        "view_tokens": [7, 7],
        "cameras": list(three.cameras),
    }


def test_a_layout_of_one_frame_per_view_keeps_each_view_whole():
    layout = TokenLayout("per_view", ((0,), (1,)), (14, 14), ("observation.images.wrist", "observation.images.agent"))
    assert layout.token_grid == (2, 14, 14)
    maps = maps_with_view_values()
    maps.depth[0, 1, 3, 5] = 7.0
    tokens = layout.compose(maps)
    torch.testing.assert_close(tokens.depth, maps.depth)
    torch.testing.assert_close(tokens.semantic, maps.semantic)


def test_pooling_averages_valid_cells_only_and_needs_a_majority():
    maps = maps_with_view_values()
    # Token (0, 0) of view 0 pools cells (0..1, 0..1): make three valid with depths 1, 2, 3.
    maps.depth[0, 0, 0, 0], maps.depth[0, 0, 0, 1], maps.depth[0, 0, 1, 0] = 1.0, 2.0, 3.0
    maps.valid[0, 0, 1, 1] = False
    maps.depth[0, 0, 1, 1] = 100.0  # ignored: not valid
    # Token (0, 1) of view 0: only one of four cells valid -> token invalid.
    maps.valid[0, 0, 0:2, 2:4] = False
    maps.valid[0, 0, 0, 2] = True
    tokens = fastwam_layout(TWO_CAMERAS).compose(maps)
    assert tokens.depth[0, 0, 0, 0].item() == pytest.approx(2.0)
    assert tokens.valid[0, 0, 0, 0] and not tokens.valid[0, 0, 0, 1]
    assert tokens.depth[0, 0, 0, 1] == 0 and (tokens.semantic[0, 0, 0, 1] == 0).all()


def test_layout_errors():
    with pytest.raises(ValueError, match="expects 2 views, the targets have 3"):
        fastwam_layout(TWO_CAMERAS).compose(maps_with_view_values(views=3))
    with pytest.raises(ValueError, match="each view 0..V-1 once"):
        TokenLayout("broken", ((0, 0),), (7, 7))
    with pytest.raises(ValueError, match=r"cameras \['a', 'a'\] must name its 2 views once each"):
        TokenLayout("broken", ((0, 1),), (7, 7), ("a", "a"))
    with pytest.raises(ValueError, match="image size 224x448 does not split into 3 views of 32-px tokens"):
        fastwam_layout(["a", "b", "c"], image_size=(224, 448))


def test_direct_teacher_maps_are_valid_on_geometry_only():
    from lerobot_gaussianwam.gaussian_field.targets import targets_from_teacher_maps

    features = torch.randn(1, 2, 14, 14, 8)
    depth = torch.rand(1, 2, 14, 14) + 0.5
    geo = torch.rand(1, 2, 14, 14) > 0.3
    depth[~geo] = float("nan")
    maps = targets_from_teacher_maps(features, depth, geo)
    assert torch.equal(maps.valid, geo) and torch.isfinite(maps.depth).all()
    torch.testing.assert_close(maps.semantic[geo], features[geo])
    assert (maps.depth[~geo] == 0).all()
    tokens = fastwam_layout(TWO_CAMERAS).compose(maps)
    assert tokens.valid.shape == (1, 1, 7, 14)
