import math

import pytest
import torch

from conftest import look_at_extrinsics, pinhole
from lerobot_gaussianwam.gaussian_field.compositing import composite, composite_reference
from lerobot_gaussianwam.gaussian_field.config import RenderConfig, FitConfig
from lerobot_gaussianwam.gaussian_field.gaussians import init_gaussian_field, quat_to_rotmat, rotmat_to_quat
from lerobot_gaussianwam.gaussian_field.renderer import render_gaussians


def render(field, extrinsics, intrinsics, grid=14, config=None):
    return render_gaussians(
        field.means,
        field.quats,
        field.scales,
        field.opacities,
        field.features,
        extrinsics,
        intrinsics,
        grid,
        grid,
        mask=field.mask,
        config=config,
    )


def overhead_cameras(grid=14):
    """Two cameras 1 m above the plane z = 0, looking straight down: the plane is
    fronto-parallel to both, at depth 1 everywhere."""
    intrinsics = torch.stack([pinhole(grid), pinhole(grid)])[None]
    extrinsics = torch.stack(
        [
            look_at_extrinsics((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), up=(0, 1, 0)),
            look_at_extrinsics((0.15, 0.0, 1.0), (0.15, 0.0, 0.0), up=(0, 1, 0)),
        ]
    )[None]
    return intrinsics, extrinsics


def test_fronto_parallel_plane_renders_its_own_depth_and_coverage(config):
    grid = 14
    intrinsics, extrinsics = overhead_cameras(grid)
    depth = torch.ones(1, 2, grid, grid)
    # Only a central patch of view 0 is geometry; view 1 contributes nothing.
    valid = torch.zeros(1, 2, grid, grid, dtype=torch.bool)
    valid[0, 0, 3:11, 3:11] = True
    features = torch.randn(1, 2, grid, grid, 8)
    field, _ = init_gaussian_field(depth, valid, intrinsics, extrinsics, features, config)
    out = render(field, extrinsics, intrinsics)
    inside = torch.zeros(grid, grid, dtype=torch.bool)
    inside[4:10, 4:10] = True
    far = torch.ones(grid, grid, dtype=torch.bool)
    far[1:13, 1:13] = False  # at least two cells from the patch
    torch.testing.assert_close(out.depth[0, 0][inside], torch.ones(36), atol=1e-4, rtol=0)
    assert out.alpha[0, 0][inside].min() > 0.97
    assert out.alpha[0, 0][far].max() < 0.01
    # Seen from view 1 (shifted 0.15 m = 2.1 cells along +x), the same patch is 2 cells further left.
    torch.testing.assert_close(out.depth[0, 1][4:10, 2:8], torch.ones(6, 6), atol=1e-4, rtol=0)
    assert out.alpha[0, 1][4:10, 2:8].min() > 0.97
    assert out.alpha[0, 1][:, 12:].max() < 0.01


def test_tilted_plane_depth_seen_by_two_cameras(plane_two_views, config):
    # Before any fitting, expected depth blends neighbouring centres of a tilted
    # surface: within 4% of the exact depth at every interior cell.
    depth, intrinsics, extrinsics = plane_two_views
    valid = torch.isfinite(depth)
    features = torch.randn(1, 2, 14, 14, 4)
    field, _ = init_gaussian_field(depth, valid, intrinsics, extrinsics, features, config)
    out = render(field, extrinsics, intrinsics)
    interior = torch.zeros(14, 14, dtype=torch.bool)
    interior[2:12, 2:12] = True
    for v in range(2):
        relative = (out.depth[0, v] - depth[0, v]).abs() / depth[0, v]
        assert relative[interior].max() < 0.04, f"view {v}: depth off by {relative[interior].max():.3f}"
        assert out.alpha[0, v][interior].min() > 0.95


def test_near_gaussian_occludes_far_one():
    intrinsics, extrinsics = overhead_cameras(8)
    intrinsics, extrinsics = intrinsics[:, :1], extrinsics[:, :1]
    means = torch.tensor([[[0.0, 0.0, 0.0], [0.0, 0.0, 0.5]]])  # far (depth 1) listed first
    scales = torch.full((1, 2, 3), 0.2)
    quats = torch.tensor([[[1.0, 0, 0, 0], [1.0, 0, 0, 0]]])
    opacities = torch.tensor([[0.99, 0.99]])
    features = torch.tensor([[[1.0, 0.0], [0.0, 1.0]]])
    out = render_gaussians(means, quats, scales, opacities, features, extrinsics, intrinsics, 8, 8)
    centre = out.features[0, 0, 3:5, 3:5]
    assert (centre[..., 1] > 0.95).all(), "the near Gaussian's feature must dominate"
    assert (out.depth[0, 0, 3:5, 3:5] < 0.55).all()


def test_masked_and_behind_camera_gaussians_do_not_render():
    intrinsics, extrinsics = overhead_cameras(8)
    means = torch.tensor([[[0.0, 0.0, 0.0], [0.0, 0.0, 2.0], [0.1, 0.0, 0.0]]])  # 2nd is behind the cameras
    quats = torch.tensor([[[1.0, 0, 0, 0]] * 3])
    scales = torch.full((1, 3, 3), 0.1)
    opacities = torch.full((1, 3), 0.9)
    features = torch.randn(1, 3, 4)
    mask = torch.tensor([[False, True, True]])
    out = render_gaussians(means, quats, scales, opacities, features, extrinsics, intrinsics, 8, 8, mask=mask)
    only = render_gaussians(
        means[:, 2:], quats[:, 2:], scales[:, 2:], opacities[:, 2:], features[:, 2:], extrinsics, intrinsics, 8, 8
    )
    torch.testing.assert_close(out.alpha, only.alpha)
    torch.testing.assert_close(out.features, only.features)
    nothing = render_gaussians(
        means,
        quats,
        scales,
        opacities,
        features,
        extrinsics,
        intrinsics,
        8,
        8,
        mask=torch.zeros(1, 3, dtype=torch.bool),
    )
    assert nothing.alpha.abs().max() == 0 and torch.isfinite(nothing.depth).all() and nothing.depth.abs().max() == 0


def test_samples_render_the_same_alone_or_in_a_batch(plane_two_views, config):
    depth, intrinsics, extrinsics = plane_two_views
    field, _ = init_gaussian_field(
        depth, torch.isfinite(depth), intrinsics, extrinsics, torch.randn(1, 2, 14, 14, 4), config
    )
    other, _ = init_gaussian_field(
        depth * 0.8, torch.isfinite(depth), intrinsics, extrinsics, torch.randn(1, 2, 14, 14, 4), config
    )
    batch = [
        torch.cat([getattr(field, k), getattr(other, k)])
        for k in ("means", "quats", "scales", "opacities", "features", "mask")
    ]
    both = render_gaussians(
        *batch[:5], extrinsics.repeat(2, 1, 1, 1), intrinsics.repeat(2, 1, 1, 1), 14, 14, mask=batch[5]
    )
    alone = render(field, extrinsics, intrinsics)
    torch.testing.assert_close(both.features[:1], alone.features, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(both.alpha[:1], alone.alpha, atol=1e-6, rtol=1e-5)


def test_quaternion_round_trip():
    quats = torch.nn.functional.normalize(torch.randn(1000, 4, dtype=torch.float64), dim=-1)
    quats = torch.where(quats[:, :1] < 0, -quats, quats)
    rotmats = quat_to_rotmat(quats)
    torch.testing.assert_close(
        rotmats @ rotmats.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(1000, 3, 3)
    )
    torch.testing.assert_close(rotmat_to_quat(rotmats), quats)
    # 180-degree rotations are where naive trace-based conversions fail.
    flips = torch.diag_embed(torch.tensor([[1.0, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=torch.float64))
    torch.testing.assert_close(quat_to_rotmat(rotmat_to_quat(flips)), flips)


def _random_composite_inputs(dtype=torch.float64):
    generator = torch.Generator().manual_seed(0)
    u = torch.rand(12, 2, generator=generator, dtype=dtype) * 4 - 2
    basis = torch.stack(
        [u[:, 0] ** 2, u[:, 0] * u[:, 1], u[:, 1] ** 2, u[:, 0], u[:, 1], torch.ones(12, dtype=dtype)], -1
    )
    means = torch.rand(2, 9, 2, generator=generator, dtype=dtype) * 4 - 2
    a = torch.rand(2, 9, generator=generator, dtype=dtype) + 0.5
    log_o = torch.log(torch.rand(2, 9, generator=generator, dtype=dtype) * 0.8 + 0.1)
    coeffs = torch.stack(
        [
            -0.5 * a,
            torch.zeros_like(a),
            -0.5 * a,
            a * means[..., 0],
            a * means[..., 1],
            log_o - 0.5 * a * (means**2).sum(-1),
        ],
        -2,
    )
    features = torch.randn(2, 9, 3, generator=generator, dtype=dtype)
    depth = torch.rand(2, 9, generator=generator, dtype=dtype)
    return basis, coeffs, features, depth


def test_composite_matches_autograd_reference_values_and_gradients():
    basis, coeffs, features, depth = _random_composite_inputs()
    inputs = [t.clone().requires_grad_() for t in (coeffs, features, depth)]
    outs = composite(basis, *inputs)
    weights = [torch.randn_like(o) for o in outs]
    grads = torch.autograd.grad(sum((o * w).sum() for o, w in zip(outs, weights)), inputs)
    ref_inputs = [t.clone().requires_grad_() for t in (coeffs, features, depth)]
    ref = composite_reference(basis, *ref_inputs)
    ref_grads = torch.autograd.grad(sum((o * w).sum() for o, w in zip(ref, weights)), ref_inputs)
    for o, r in zip(outs, ref):
        torch.testing.assert_close(o, r)
    for g, r in zip(grads, ref_grads):
        torch.testing.assert_close(g, r)
    # Coverage is the accumulated weight, 1 - prod(1 - alpha).
    alpha = torch.exp(basis @ coeffs)
    torch.testing.assert_close(outs[2], 1 - torch.prod(1 - alpha, dim=-1))


def test_composite_gradcheck():
    basis, coeffs, features, depth = _random_composite_inputs()
    inputs = tuple(t.clone().requires_grad_() for t in (coeffs, features, depth))
    assert torch.autograd.gradcheck(lambda c, f, d: composite(basis, c, f, d), inputs)


def test_renderer_gradients_reach_every_parameter_and_match_finite_differences():
    config = FitConfig()
    grid = 6
    intrinsics, extrinsics = overhead_cameras(grid)
    depth = 1.0 + 0.1 * torch.rand(1, 2, grid, grid)
    valid = torch.ones(1, 2, grid, grid, dtype=torch.bool)
    field, _ = init_gaussian_field(depth, valid, intrinsics, extrinsics, torch.randn(1, 2, grid, grid, 3), config)
    params = {
        name: getattr(field, name).double().clone().requires_grad_()
        for name in ("means", "quats", "scales", "opacities", "features")
    }
    targets = [
        torch.randn(1, 2, grid, grid, 3, dtype=torch.float64),
        torch.randn(1, 2, grid, grid, dtype=torch.float64),
    ]

    def loss(means, quats, scales, opacities, features):
        out = render_gaussians(
            means, quats, scales, opacities, features, extrinsics.double(), intrinsics.double(), grid, grid
        )
        return (out.features * targets[0]).sum() + (out.depth * targets[1]).sum() + out.alpha.square().sum()

    value = loss(**params)
    value.backward()
    for name, p in params.items():
        assert p.grad is not None and p.grad.abs().sum() > 0, f"no gradient reaches {name}"
    # Finite differences on a few coordinates of every parameter.
    generator = torch.Generator().manual_seed(1)
    for name, p in params.items():
        for index in torch.randint(0, p.numel(), (3,), generator=generator).tolist():
            eps = 1e-6
            bumped = {k: v.detach().clone() for k, v in params.items()}
            bumped[name].view(-1)[index] += eps
            plus = loss(**bumped)
            bumped[name].view(-1)[index] -= 2 * eps
            minus = loss(**bumped)
            numeric = (plus - minus) / (2 * eps)
            analytic = p.grad.view(-1)[index]
            assert math.isclose(numeric.item(), analytic.item(), rel_tol=1e-4, abs_tol=1e-6), (
                name,
                index,
                numeric.item(),
                analytic.item(),
            )


def test_renderer_checks_shapes():
    with pytest.raises(ValueError, match=r"quats must be \[1, 5, 4\]"):
        render_gaussians(
            torch.zeros(1, 5, 3),
            torch.zeros(1, 5, 3),
            torch.ones(1, 5, 3),
            torch.ones(1, 5),
            torch.zeros(1, 5, 2),
            torch.zeros(1, 1, 3, 4),
            torch.zeros(1, 1, 3, 3),
            4,
            4,
        )
    with pytest.raises(ValueError, match=r"intrinsics must be \[1, 2, 3, 3\], got \[1, 1, 3, 3\]"):
        render_gaussians(
            torch.zeros(1, 5, 3),
            torch.zeros(1, 5, 4),
            torch.ones(1, 5, 3),
            torch.ones(1, 5),
            torch.zeros(1, 5, 2),
            torch.zeros(1, 2, 3, 4),
            torch.zeros(1, 1, 3, 3),
            4,
            4,
        )


def test_culling_far_gaussians_matches_the_dense_renderer(tabletop_views):
    from lerobot_gaussianwam.teachers.sim import sim_teacher_inputs
    from lerobot_gaussianwam.gaussian_field.pipeline import GaussianTeacher

    config = FitConfig()
    obs = GaussianTeacher(config).prepare(**sim_teacher_inputs(tabletop_views))
    field, _ = init_gaussian_field(obs.depth, obs.geo_valid, obs.intrinsics, obs.extrinsics, obs.features, config)
    # Move a third of the Gaussians far to the side, out of both views: culling must drop them.
    field.means[:, ::3, 0] += 10.0
    culled = render(field, obs.extrinsics, obs.intrinsics, config=RenderConfig(cull_sigma=5.0))
    dense = render(field, obs.extrinsics, obs.intrinsics, config=RenderConfig(cull_sigma=0.0))
    for name in ("features", "depth", "alpha"):
        torch.testing.assert_close(getattr(culled, name), getattr(dense, name), atol=1e-5, rtol=0)
