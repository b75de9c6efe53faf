"""The VGGT geometry teacher: architecture against the published checkpoint's tensors,
preprocessing and the mapping back to each camera, camera conventions, loading."""

import math
from pathlib import Path

import pytest
import torch
from geometry_teachers import assert_cameras_and_maps_on_the_camera_grid, assert_reloads_alike_and_views_attend

from lerobot_gaussianwam.gaussian_field.cameras import project
from lerobot_gaussianwam.teachers.vggt import (
    VGGTGeometryTeacher,
    VGGTLoadError,
    load_vggt,
    preprocess_size,
)
from lerobot_gaussianwam.teachers.vggt_model import (
    VGGT,
    apply_rope_2d,
    pose_encoding_to_cameras,
    quat_xyzw_to_rotmat,
    tiny_vggt_config,
)

KEY_LIST = Path(__file__).parent / "data" / "vggt_1b_keys.txt"


def published_tensors() -> dict[str, tuple[int, ...]]:
    rows = [line.split() for line in KEY_LIST.read_text().splitlines() if line and not line.startswith("#")]
    return {name: tuple(int(n) for n in shape.split("x")) for name, shape in rows}


@pytest.fixture
def tiny_dir(tiny_vggt_dir) -> Path:
    return tiny_vggt_dir


def test_full_size_model_has_exactly_the_published_tensors():
    with torch.device("meta"):
        model = VGGT()
    ours = {name: tuple(t.shape) for name, t in model.state_dict().items()}
    published = published_tensors()
    assert sorted(set(ours) - set(published)) == []
    assert sorted(set(published) - set(ours)) == []
    assert {n: s for n, s in ours.items() if published[n] != s} == {}
    assert sum(math.prod(s) for s in ours.values()) == 1_157_941_492


def test_rope_scores_depend_only_on_relative_position():
    torch.manual_seed(0)
    q, k = torch.randn(1, 1, 2, 16).unbind(2)
    q, k = q[:, :, None], k[:, :, None]

    def score(pq, pk):
        rq = apply_rope_2d(q, torch.tensor([[pq]]), 100.0)
        rk = apply_rope_2d(k, torch.tensor([[pk]]), 100.0)
        return (rq * rk).sum()

    assert score([1, 2], [3, 5]) == pytest.approx(score([4, 4], [6, 7]).item(), abs=1e-5)
    assert score([1, 2], [3, 5]) != pytest.approx(score([1, 2], [5, 3]).item(), abs=1e-3)


def test_pose_encoding_decodes_to_opencv_cameras():
    angle = math.pi / 2  # 90 degrees about the camera z axis, quaternion (x, y, z, w)
    encoding = torch.tensor(
        [[0.1, -0.2, 0.3, 0.0, 0.0, math.sin(angle / 2), math.cos(angle / 2), 2 * math.atan(0.5), 2 * math.atan(1.0)]]
    )
    extrinsics, intrinsics = pose_encoding_to_cameras(encoding, (100, 200))
    torch.testing.assert_close(
        extrinsics[0, :, :3], torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]), atol=1e-6, rtol=0
    )
    torch.testing.assert_close(extrinsics[0, :, 3], torch.tensor([0.1, -0.2, 0.3]))
    # tan(fov_h / 2) = 0.5 -> fy = 50 / 0.5; tan(fov_w / 2) = 1 -> fx = 100
    torch.testing.assert_close(intrinsics[0], torch.tensor([[100.0, 0, 100], [0, 100, 50], [0, 0, 1]]))
    # any norm of the quaternion gives a rotation
    rotation = quat_xyzw_to_rotmat(torch.tensor([0.3, -1.0, 2.0, 0.5]))
    torch.testing.assert_close(rotation @ rotation.T, torch.eye(3), atol=1e-6, rtol=0)


@pytest.mark.parametrize(
    ("size", "expected"), [((224, 224), (56, 56, 0)), ((96, 128), (42, 56, 0)), ((128, 64), (112, 56, 28))]
)
def test_preprocess_size_follows_the_crop_mode(size, expected):
    assert preprocess_size(*size, img_size=56, patch_size=14) == expected


def test_teacher_outputs_on_each_cameras_own_grid(tiny_dir):
    teacher = VGGTGeometryTeacher(str(tiny_dir))
    images = torch.rand(2, 2, 3, 96, 128, generator=torch.Generator().manual_seed(1))
    out = teacher.predict(images)
    assert_cameras_and_maps_on_the_camera_grid(out, (2, 2, 96, 128))
    # VGGT's principal point is pixel (28, 21) of the 56 x 42 input, in integer pixel coordinates;
    # pixel centres at +0.5 and scaled to 128 x 96, it is (28.5 * 128 / 56, 21.5 * 96 / 42)
    torch.testing.assert_close(out["intrinsics"][..., 0, 2], torch.full((2, 2), 28.5 * 128 / 56))
    torch.testing.assert_close(out["intrinsics"][..., 1, 2], torch.full((2, 2), 21.5 * 96 / 42))
    # deterministic, the same from a second load of the same weights, and the views attend to each other
    assert_reloads_alike_and_views_attend(lambda: VGGTGeometryTeacher(str(tiny_dir)), images, out)


def test_intrinsics_follow_the_resize_and_crop(tiny_dir):
    """A point projected with the preprocessed K (VGGT's integer pixel coordinates) lands,
    moved to pixel centres at +0.5 and after undoing crop and resize, where the camera's K
    projects it."""
    teacher = VGGTGeometryTeacher(str(tiny_dir))
    images = torch.rand(1, 2, 3, 128, 64, generator=torch.Generator().manual_seed(2))  # tall: 112 rows, 28 cropped
    out = teacher.predict(images)
    x, crop_top = teacher.preprocess(images)
    assert x.shape[-2:] == (56, 56) and crop_top == 28
    _, k_pre = pose_encoding_to_cameras(teacher.model(x)["pose_enc"], (56, 56))
    points = torch.tensor([[0.1, -0.05, 2.0], [-0.3, 0.2, 1.5]]).expand(1, 2, 2, 3)  # camera frame [1, V, N, 3]
    uv_pre = project(points, k_pre)
    uv_camera = project(points, out["intrinsics"])
    sx, sy = 56 / 64, 112 / 128
    torch.testing.assert_close(uv_camera[..., 0], (uv_pre[..., 0] + 0.5) / sx, atol=1e-3, rtol=1e-5)
    torch.testing.assert_close(uv_camera[..., 1], (uv_pre[..., 1] + 0.5 + crop_top) / sy, atol=1e-3, rtol=1e-5)
    # rows cut by the crop have no geometry
    depth, confidence = out["depth"][0, 0], out["confidence"][0, 0]
    assert torch.isnan(depth[:30]).all() and torch.isnan(depth[-30:]).all() and (confidence[:30] == 0).all()
    assert torch.isfinite(depth[36:92]).all()


def test_teacher_drives_the_gaussian_teacher(tiny_dir, config):
    from lerobot_gaussianwam.gaussian_field.config import GeometryMaskConfig
    from lerobot_gaussianwam.gaussian_field.pipeline import GaussianTeacher

    geometry = VGGTGeometryTeacher(str(tiny_dir)).predict(
        torch.rand(1, 2, 3, 112, 112, generator=torch.Generator().manual_seed(3))
    )
    config.geometry = GeometryMaskConfig(mode="quantile", quantile=0.2)
    config.optim.steps = 3
    features = torch.randn(1, 2, config.feature_dim, 14, 14)
    result = GaussianTeacher(config)(**geometry, features=features)
    valid = result.targets.valid
    assert 0.5 < valid.float().mean() < 0.9  # the 20% least confident cells of each view are dropped
    assert torch.isfinite(result.targets.depth[valid]).all()


def test_loading_refuses_a_checkpoint_of_another_model(tiny_dir, tmp_path):
    state = load_vggt(str(tiny_dir)).state_dict()
    # a weights-only model.pt with the published extra heads loads; the extras are skipped
    full = {
        **{f"module.{k}": v for k, v in state.items()},
        "track_head.tracker.x": torch.zeros(1),
        "point_head.norm.weight": torch.ones(2),
    }
    (tmp_path / "ok").mkdir()
    torch.save(full, tmp_path / "ok" / "model.pt")
    (tmp_path / "ok" / "config.json").write_text((tiny_dir / "config.json").read_text())
    loaded = load_vggt(str(tmp_path / "ok"))
    assert all(torch.equal(loaded.state_dict()[k], v) for k, v in state.items())

    (tmp_path / "bad").mkdir()
    del state["camera_head.embed_pose.weight"]
    torch.save(state, tmp_path / "bad" / "model.pt")
    (tmp_path / "bad" / "config.json").write_text((tiny_dir / "config.json").read_text())
    with pytest.raises(VGGTLoadError, match=r"1 missing \(e\.g\. \['camera_head\.embed_pose\.weight'\]\)"):
        load_vggt(str(tmp_path / "bad"))
    with pytest.raises(VGGTLoadError, match="holds none of"):
        load_vggt(str(tmp_path))


def test_backbone_matches_transformers_dinov2_with_registers():
    """The aggregator's patch embedder is DINOv2 with registers: with the same weights it
    gives transformers' patch tokens, also at a grid other than the trained one."""
    from transformers import Dinov2WithRegistersConfig, Dinov2WithRegistersModel

    from lerobot_gaussianwam.teachers.vggt_model import DinoBackbone

    config = tiny_vggt_config()
    torch.manual_seed(0)
    reference = Dinov2WithRegistersModel(
        Dinov2WithRegistersConfig(
            hidden_size=config.embed_dim,
            num_hidden_layers=config.backbone_depth,
            num_attention_heads=config.backbone_num_heads,
            image_size=config.img_size,
            patch_size=config.patch_size,
            num_register_tokens=config.num_register_tokens,
            layerscale_value=0.5,
        )
    ).eval()
    for p in reference.parameters():  # non-trivial values everywhere, including the zero-initialised tokens
        torch.nn.init.normal_(p, std=0.2) if p.ndim > 1 else torch.nn.init.uniform_(p, 0.5, 1.5)
    ref = reference.state_dict()
    ours = {
        "cls_token": ref["embeddings.cls_token"],
        "pos_embed": ref["embeddings.position_embeddings"],
        "register_tokens": ref["embeddings.register_tokens"],
        "mask_token": ref["embeddings.mask_token"],
        "patch_embed.proj.weight": ref["embeddings.patch_embeddings.projection.weight"],
        "patch_embed.proj.bias": ref["embeddings.patch_embeddings.projection.bias"],
        "norm.weight": ref["layernorm.weight"],
        "norm.bias": ref["layernorm.bias"],
    }
    for i in range(config.backbone_depth):
        r, o = f"encoder.layer.{i}.", f"blocks.{i}."
        attention = r + "attention.attention."
        ours |= {
            o + "attn.qkv.weight": torch.cat([ref[attention + n + ".weight"] for n in ("query", "key", "value")]),
            o + "attn.qkv.bias": torch.cat([ref[attention + n + ".bias"] for n in ("query", "key", "value")]),
            o + "attn.proj.weight": ref[r + "attention.output.dense.weight"],
            o + "attn.proj.bias": ref[r + "attention.output.dense.bias"],
            o + "ls1.gamma": ref[r + "layer_scale1.lambda1"],
            o + "ls2.gamma": ref[r + "layer_scale2.lambda1"],
        } | {
            o + n: ref[r + n]
            for n in (
                "norm1.weight",
                "norm1.bias",
                "norm2.weight",
                "norm2.bias",
                "mlp.fc1.weight",
                "mlp.fc1.bias",
                "mlp.fc2.weight",
                "mlp.fc2.bias",
            )
        }
    backbone = DinoBackbone(config).eval()
    backbone.load_state_dict(ours)
    for height, width in ((56, 56), (42, 70)):
        images = torch.randn(2, 3, height, width)
        with torch.no_grad():
            expected = reference(pixel_values=images).last_hidden_state[:, 1 + config.num_register_tokens :]
            torch.testing.assert_close(backbone(images), expected, atol=2e-5, rtol=1e-4)


def test_under_mixed_precision_both_heads_run_in_float32():
    from lerobot_gaussianwam.teachers.vggt_model import VGGT, tiny_vggt_config

    torch.manual_seed(0)
    model = VGGT(tiny_vggt_config()).eval()
    images = torch.rand(1, 2, 3, 28, 28, generator=torch.Generator().manual_seed(1))
    captured = {}
    model.aggregator.register_forward_hook(lambda _m, _i, output: captured.update(tokens=output))
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(images)
    with torch.no_grad():
        tokens = [t.float() for t in captured["tokens"]]
        expected = model.camera_head(tokens)
        depth, _ = model.depth_head(tokens, (28, 28), model.aggregator.patch_start)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            in_bf16 = model.camera_head(tokens)
    assert out["pose_enc"].dtype == torch.float32
    torch.testing.assert_close(out["pose_enc"], expected, rtol=0, atol=0)
    torch.testing.assert_close(out["depth"], depth, rtol=0, atol=0)
    assert (in_bf16.float() - expected).abs().max() > 1e-4  # what the camera head gives when autocast reaches it
