"""The Depth Anything 3 geometry teacher, on the package's own smallest network with random
weights: preprocessing, the maps and cameras brought back to each camera, loading, and the
preprocessing pass running it through the teacher interface alone."""

import json
import re
import sys

import pytest
import torch
from geometry_teachers import assert_cameras_and_maps_on_the_camera_grid, assert_reloads_alike_and_views_attend
from passes import precompute_config
from test_precompute_and_cache import assert_direct_2d_is_the_teachers_own, first_frame_images, precompute_main

from lerobot_gaussianwam.cache import GaussianCache
from lerobot_gaussianwam.config_errors import ConfigError
from lerobot_gaussianwam.gaussian_field.cameras import project
from lerobot_gaussianwam.gaussian_field.config import GeometryMaskConfig, FitConfig
from lerobot_gaussianwam.precompute import DatasetArgs, PrecomputeConfig, run_precompute
from lerobot_gaussianwam.teachers.choice import TeacherArgs
from lerobot_gaussianwam.teachers.depth_anything import (
    DepthAnything3GeometryTeacher,
    DepthAnything3LoadError,
    build_network,
    load_depth_anything_3,
    processed_size,
)


@pytest.mark.parametrize(
    ("size", "expected"),
    [((224, 224), (504, 504)), ((96, 128), (378, 504)), ((128, 64), (504, 252)), ((37, 200), (98, 504))],
)
def test_processed_size_follows_the_packages_upper_bound_resize(size, expected):
    assert processed_size(*size) == expected


def test_the_processing_resolution_is_a_setting():
    assert processed_size(96, 128, process_res=252) == (196, 252)  # 189 rows round up to 196
    with pytest.raises(ConfigError, match=r"^--teacher.da3_process_res must be an integer >= 14, got 10$"):
        PrecomputeConfig(
            dataset=DatasetArgs("local/tabletop"),
            teacher=TeacherArgs(geometry="depth_anything_3", da3_process_res=10),
            fit=FitConfig(geometry=GeometryMaskConfig(mode="quantile")),
        )


def test_an_image_too_narrow_to_process_is_refused():
    with pytest.raises(ValueError, match=r"^a 1x1000 image is too narrow for Depth Anything 3's 504-px preprocessing$"):
        processed_size(1, 1000)


def test_teacher_outputs_on_each_cameras_own_grid(tiny_da3_dir):
    teacher = DepthAnything3GeometryTeacher(str(tiny_da3_dir), process_res=252)
    images = torch.rand(2, 2, 3, 96, 128, generator=torch.Generator().manual_seed(1))
    out = teacher.predict(images)
    assert_cameras_and_maps_on_the_camera_grid(out, (2, 2, 96, 128))
    # the network's principal point is the centre of its 252 x 196 input in integer pixel
    # coordinates, (126, 98); at pixel centres +0.5 and scaled to 128 x 96:
    torch.testing.assert_close(out["intrinsics"][..., 0, 2], torch.full((2, 2), 126.5 * 128 / 252))
    torch.testing.assert_close(out["intrinsics"][..., 1, 2], torch.full((2, 2), 98.5 * 96 / 196))
    # deterministic, the same from a second load of the same weights, and the views attend to each other
    assert_reloads_alike_and_views_attend(
        lambda: DepthAnything3GeometryTeacher(str(tiny_da3_dir), process_res=252), images, out
    )


def test_intrinsics_follow_the_resize(tiny_da3_dir):
    """A point projected with the network's K lands, moved to pixel centres at +0.5 and
    after undoing the resize, where the camera's K projects it."""
    teacher = DepthAnything3GeometryTeacher(str(tiny_da3_dir), process_res=252)
    images = torch.rand(1, 2, 3, 128, 64, generator=torch.Generator().manual_seed(2))
    out = teacher.predict(images)
    x = teacher.preprocess(images)
    assert x.shape[-2:] == (252, 126)
    with torch.no_grad():
        k_network = teacher.model(x, export_feat_layers=[], ref_view_strategy="first")["intrinsics"]
    points = torch.tensor([[0.1, -0.05, 2.0], [-0.3, 0.2, 1.5]]).expand(1, 2, 2, 3)  # camera frame [1, V, N, 3]
    uv_network, uv_camera = project(points, k_network), project(points, out["intrinsics"])
    torch.testing.assert_close(uv_camera[..., 0], (uv_network[..., 0] + 0.5) * 64 / 126, atol=1e-3, rtol=1e-5)
    torch.testing.assert_close(uv_camera[..., 1], (uv_network[..., 1] + 0.5) * 128 / 252, atol=1e-3, rtol=1e-5)


def test_loading_names_what_is_wrong_with_a_checkpoint(tiny_da3_dir, tmp_path):
    from safetensors.torch import load_file, save_file

    state = load_file(tiny_da3_dir / "model.safetensors")
    loaded = load_depth_anything_3(str(tiny_da3_dir)).state_dict()
    assert all(torch.equal(loaded[key.removeprefix("model.")], value) for key, value in state.items())
    # the auxiliary heads' shared convolution is stored once and loaded into every head
    shared = [f"head.scratch.output_conv2_aux.{k}.2.weight" for k in range(4)]
    assert [f"model.{key}" in state for key in shared].count(True) == 1
    assert all(torch.equal(loaded[key], loaded[shared[0]]) for key in shared)

    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "config.json").write_text(json.dumps({"model_name": "da3-small"}))
    del state["model.cam_dec.fc_t.weight"]
    save_file(state, bad / "model.safetensors")
    with pytest.raises(
        DepthAnything3LoadError,
        match=r"is not a da3-small checkpoint: 1 missing \(e\.g\. \['model\.cam_dec\.fc_t\.weight'\]\)$",
    ):
        load_depth_anything_3(str(bad))
    (bad / "config.json").write_text(json.dumps({"model_name": "da3-tiny"}))
    with pytest.raises(
        DepthAnything3LoadError, match=r"^Depth Anything 3 has no model 'da3-tiny'; it has \['da3-base', "
    ):
        load_depth_anything_3(str(bad))
    (bad / "config.json").write_text("{}")
    with pytest.raises(DepthAnything3LoadError, match=r"config.json names no model_name \(e.g. 'da3-large'\)$"):
        load_depth_anything_3(str(bad))
    with pytest.raises(
        DepthAnything3LoadError,
        match=r"is not a Depth Anything 3 checkpoint: it has no \['config.json', 'model.safetensors'\]$",
    ):
        load_depth_anything_3(str(tmp_path))


def test_without_the_package_the_error_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "depth_anything_3.cfg", None)  # what an environment without it imports
    with pytest.raises(
        ImportError,
        match=r"pip install 'lerobot_policy_gaussianwam\[depth_anything_3\]' && pip install --no-deps depth-anything-3==0\.1\.1",
    ):
        build_network("da3-small")


def test_the_pass_names_the_missing_package_in_one_line_before_any_work(tabletop_root, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "depth_anything_3.cfg", None)
    output = tmp_path / "cache"
    argv = [
        "--dataset.repo_id=local/tabletop",
        f"--dataset.root={tabletop_root}",
        "--policy.type=gaussianwam_fastwam",
        "--policy.preset=tiny",
        "--teacher.geometry=depth_anything_3",
        "--fit.geometry.mode=quantile",
        f"--output_dir={output}",
    ]
    status, stderr = precompute_main(argv, capsys)
    assert status == 2 and not output.exists()
    assert re.fullmatch(
        r"lerobot-gaussianwam-precompute: --teacher.geometry=depth_anything_3 needs the depth-anything-3 "
        r"package: pip install .*\n",
        stderr,
    ), stderr


def test_an_absolute_threshold_that_keeps_every_cell_is_refused():
    with pytest.raises(
        ConfigError, match=r"threshold=0.5 keeps every Depth Anything 3 cell \(its confidences are >= 1\)"
    ):
        PrecomputeConfig(dataset=DatasetArgs("local/tabletop"), teacher=TeacherArgs(geometry="depth_anything_3"))


def test_the_pass_runs_depth_anything_3_through_the_teacher_interface(tabletop_root, tiny_da3_dir, tmp_path):
    config = precompute_config(tabletop_root, tmp_path / "cache", direct_2d=True)
    config.teacher.geometry = "depth_anything_3"
    config.teacher.da3_model = str(tiny_da3_dir)
    config.teacher.da3_process_res = 252  # a quarter of the default's patches: the same code, faster
    config.fit.geometry = GeometryMaskConfig(mode="quantile", quantile=0.25)
    summary = run_precompute(config)
    cache = GaussianCache(tmp_path / "cache")
    assert cache.manifest.fingerprint["teachers"] == {
        "geometry": "depth_anything_3",
        "semantic": "sim",
        "da3_model": str(tiny_da3_dir),
        "da3_preprocess": "upper_bound_resize 252",
    }
    assert summary["frames"] == 10 and summary["quality"]["frames"] == 10
    valid = cache.lookup(torch.arange(10))["valid"]
    assert 0.5 < valid.float().mean() < 0.9  # the least confident cells of every view are dropped
    # the direct-2D targets of frame 0 are Depth Anything 3's own depth and confidence mask on
    # the token grid, and the Gaussian targets are valid within that mask, nearly all of it
    teacher = DepthAnything3GeometryTeacher(str(tiny_da3_dir), process_res=252)
    geometry = teacher.predict(first_frame_images(tabletop_root))
    direct = assert_direct_2d_is_the_teachers_own(cache, tabletop_root, config, **geometry)
    assert (valid[0] <= direct["valid"][0]).all() and valid[0].sum() >= 0.9 * direct["valid"][0].sum()
