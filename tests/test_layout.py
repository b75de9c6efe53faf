import pytest
import torch

from lerobot_gaussianwam.teacher.layout import TokenLayout, cosmos_layout, fastwam_layout, make_layout
from lerobot_gaussianwam.teacher.targets import TargetMaps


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
    layout = fastwam_layout(num_views=2)
    assert layout.token_grid == (1, 7, 14) and layout.num_tokens == 98
    tokens = layout.compose(maps_with_view_values())
    assert tokens.depth.shape == (1, 1, 7, 14) and tokens.semantic.shape == (1, 1, 7, 14, 4)
    assert (tokens.depth[0, 0, :, :7] == 1).all() and (tokens.depth[0, 0, :, 7:] == 2).all()
    assert tokens.valid.all()


def test_cosmos_layout_keeps_each_view_a_14_by_14_frame():
    layout = cosmos_layout(num_views=2)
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
    tokens = fastwam_layout().compose(maps)
    assert tokens.depth[0, 0, 0, 0].item() == pytest.approx(2.0)
    assert tokens.valid[0, 0, 0, 0] and not tokens.valid[0, 0, 0, 1]
    assert tokens.depth[0, 0, 0, 1] == 0 and (tokens.semantic[0, 0, 0, 1] == 0).all()


def test_layout_errors():
    with pytest.raises(ValueError, match="expects 2 views, the targets have 3"):
        fastwam_layout(num_views=2).compose(maps_with_view_values(views=3))
    with pytest.raises(ValueError, match="unknown layout 'grid'"):
        make_layout("grid")
    with pytest.raises(ValueError, match="each view 0..V-1 once"):
        TokenLayout("broken", ((0, 0),), (7, 7))
    with pytest.raises(ValueError, match="does not split"):
        fastwam_layout(num_views=3, image_size=(224, 448))


def test_direct_teacher_maps_are_valid_on_geometry_only():
    from lerobot_gaussianwam.teacher.targets import targets_from_teacher_maps

    features = torch.randn(1, 2, 14, 14, 8)
    depth = torch.rand(1, 2, 14, 14) + 0.5
    geo = torch.rand(1, 2, 14, 14) > 0.3
    depth[~geo] = float("nan")
    maps = targets_from_teacher_maps(features, depth, geo)
    assert torch.equal(maps.valid, geo) and torch.isfinite(maps.depth).all()
    torch.testing.assert_close(maps.semantic[geo], features[geo])
    assert (maps.depth[~geo] == 0).all()
    tokens = fastwam_layout().compose(maps)
    assert tokens.valid.shape == (1, 1, 7, 14)
