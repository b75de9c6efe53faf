"""The footprint-sparse backend against the dense reference: values, gradients, fits."""

import pytest
import torch

from lerobot_gaussianwam.config_errors import ConfigError
from lerobot_gaussianwam.gaussian_field import cpu_splatting, renderer
from lerobot_gaussianwam.gaussian_field.compositing import composite
from lerobot_gaussianwam.gaussian_field.config import FitOptimConfig, RenderConfig, FitConfig
from lerobot_gaussianwam.gaussian_field.gaussians import init_gaussian_field
from lerobot_gaussianwam.gaussian_field.fitting import render_field
from lerobot_gaussianwam.gaussian_field.pipeline import GaussianTeacher
from lerobot_gaussianwam.gaussian_field.renderer import (
    _pixel_basis,
    _quadratic_coefficients,
    project_gaussians,
    render_gaussians,
    resolve_backend,
)
from lerobot_gaussianwam.gaussian_field.cpu_splatting import composite_sparse, project_gaussians_cpu
from lerobot_gaussianwam.teachers.sim import sim_teacher_inputs

WIDTH, HEIGHT = 7, 5


def random_splats(dtype=torch.float64, batch=2, views=2, num=12, channels=3, ties=True, seed=0):
    """Random 2D Gaussians of every size, from a fraction of a pixel to the whole view:
    means2d in pixels, conics, per-sample log peaks, depths (with ``ties``, two pairs
    equal), features and what each view draws (some are not drawn)."""
    generator = torch.Generator().manual_seed(seed)

    def rand(*shape):
        return torch.rand(*shape, generator=generator, dtype=dtype)

    means2d = (rand(batch, views, num, 2) * 1.4 - 0.2) * torch.tensor([WIDTH, HEIGHT], dtype=dtype)
    sigma = 0.3 + 3.0 * rand(batch, views, num, 2)
    angle = rand(batch, views, num) * 3.14
    cos, sin = angle.cos(), angle.sin()
    # conic = R diag(1 / sigma^2) R^T
    pa, pb = 1 / sigma[..., 0] ** 2, 1 / sigma[..., 1] ** 2
    conics = torch.stack([cos**2 * pa + sin**2 * pb, cos * sin * (pa - pb), sin**2 * pa + cos**2 * pb], -1)
    log_opacity = torch.log(0.05 + 0.9 * rand(batch, num))
    depth = 1.0 + rand(batch, views, num)
    if ties:  # equal depths composite by index
        depth[..., 3] = depth[..., 1]
        depth[..., num - 1] = depth[..., 2]
    features = torch.randn(batch, num, channels, generator=generator, dtype=dtype)
    visible = rand(batch, views, num) > 0.15
    visible[..., :2] = torch.tensor([True, False])
    return means2d, conics, log_opacity, depth, features, visible


def dense_composite(means2d, conics, log_opacity, depth, features, visible):
    """The same splats through the dense compositor (every pair), sorted as the renderer sorts."""
    order = torch.where(visible, depth, torch.inf).argsort(dim=-1, stable=True)
    basis = _pixel_basis(HEIGHT, WIDTH, means2d.dtype, means2d.device)
    centred = means2d - means2d.new_tensor([WIDTH / 2, HEIGHT / 2])
    sorted_means = centred.gather(-2, order[..., None].expand(*order.shape, 2))
    sorted_conics = conics.gather(-2, order[..., None].expand(*order.shape, 3))
    sorted_log_opacity = log_opacity[:, None].expand_as(order).gather(-1, order)
    coeffs = _quadratic_coefficients(sorted_means, sorted_conics, sorted_log_opacity)
    sorted_features = features[:, None].expand(-1, order.shape[1], -1, -1)
    sorted_features = sorted_features.gather(-2, order[..., None].expand(*order.shape, features.shape[-1]))
    return composite(basis, coeffs, sorted_features, depth.gather(-1, order), visible.gather(-1, order))


def weighted_sum(outputs, seed=3):
    generator = torch.Generator().manual_seed(seed)
    return sum((o * torch.randn(o.shape, generator=generator, dtype=o.dtype)).sum() for o in outputs)


# A cut of -60 keeps every pair that matters in float64: the two are the same function.
# At the default -20 each dropped pair weighs < 2e-9: < 12 * 2e-9 * |feature| on a pixel.
@pytest.mark.parametrize(
    ("dtype", "cut", "atol", "grad_tol"),
    [(torch.float64, -60.0, 1e-12, 1e-12), (torch.float64, -20.0, 1e-7, 1e-7), (torch.float32, -20.0, 1e-5, 1e-5)],
)
def test_sparse_composite_equals_the_dense_one_in_values_and_gradients(dtype, cut, atol, grad_tol):
    splats = random_splats(dtype)
    sparse_inputs = [t.clone().requires_grad_() if t.is_floating_point() else t for t in splats]
    dense_inputs = [t.clone().requires_grad_() if t.is_floating_point() else t for t in splats]
    sparse = composite_sparse(*sparse_inputs, WIDTH, HEIGHT, log_alpha_cut=cut)
    dense = dense_composite(*dense_inputs)
    for name, s, d in zip(("features", "depth", "coverage"), sparse, dense):
        torch.testing.assert_close(s, d, atol=atol, rtol=0, msg=name)
    assert dense[2].max() > 0.9 and dense[2].min() < 0.2  # covered and thinly covered pixels both present
    floating = [i for i, t in enumerate(splats) if t.is_floating_point()]
    sparse_grads = torch.autograd.grad(weighted_sum(sparse), [sparse_inputs[i] for i in floating])
    dense_grads = torch.autograd.grad(weighted_sum(dense), [dense_inputs[i] for i in floating])
    for index, s, d in zip(floating, sparse_grads, dense_grads):
        torch.testing.assert_close(s, d, atol=grad_tol * d.abs().max().item(), rtol=0, msg=str(index))


def test_normalised_sparse_composite_is_the_sums_over_the_coverage():
    splats = list(random_splats(torch.float64))
    splats[5] = splats[5].clone()
    splats[5][1, 0] = False  # a view with nothing in it: coverage 0, maps 0
    inputs = [[t.clone().requires_grad_() if t.is_floating_point() else t for t in splats] for _ in range(2)]
    normalised = composite_sparse(*inputs[0], WIDTH, HEIGHT, normalise=True)
    features, depth, coverage = composite_sparse(*inputs[1], WIDTH, HEIGHT)
    divisor = coverage.clamp(min=1e-12)
    expected = (features / divisor[..., None], depth / divisor, coverage)
    for name, n, e in zip(("features", "depth", "coverage"), normalised, expected):
        torch.testing.assert_close(n, e, atol=1e-12, rtol=1e-12, msg=name)
    assert (coverage[1, 0] == 0).all() and (normalised[0][1, 0] == 0).all()
    floating = [i for i, t in enumerate(splats) if t.is_floating_point()]
    grads = torch.autograd.grad(weighted_sum(normalised), [inputs[0][i] for i in floating])
    expected_grads = torch.autograd.grad(weighted_sum(expected), [inputs[1][i] for i in floating])
    for index, g, e in zip(floating, grads, expected_grads):
        torch.testing.assert_close(g, e, atol=1e-10 * e.abs().max().item(), rtol=0, msg=str(index))


def test_sparse_composite_skips_only_the_pairs_below_the_cut():
    splats = random_splats(torch.float64)
    loose = composite_sparse(*splats, WIDTH, HEIGHT, log_alpha_cut=-2.0)
    every_pair = dense_composite(*splats)
    # A cut at -2 drops footprints up to e^-2 = 0.135: the coverage visibly falls, by at most
    # what the dropped pairs would have added.
    dropped = every_pair[2] - loose[2]
    assert dropped.min() >= -1e-12 and dropped.max() > 0.05


def test_sparse_composite_gradcheck():
    # A cut far below any footprint in play and no equal depths, so that no pair crosses the
    # cut and no two swap places under the finite differences.
    splats = random_splats(torch.float64, batch=1, views=2, num=6, channels=2, ties=False, seed=1)
    inputs = tuple(t.clone().requires_grad_() if t.is_floating_point() else t for t in splats)
    assert torch.autograd.gradcheck(lambda *x: composite_sparse(*x, WIDTH, HEIGHT, log_alpha_cut=-60.0), inputs)


def test_nan_reaches_the_output_as_in_the_dense_compositor():
    means2d, conics, log_opacity, depth, features, visible = random_splats(torch.float64)
    conics[0, 1, 0] = float("nan")
    sparse = composite_sparse(means2d, conics, log_opacity, depth, features, visible, WIDTH, HEIGHT)
    dense = dense_composite(means2d, conics, log_opacity, depth, features, visible)
    assert sparse[2][0, 1].isnan().all() and dense[2][0, 1].isnan().all()
    assert not sparse[2][0, 0].isnan().any() and not sparse[2][1].isnan().any()


def test_composite_sparse_checks_its_inputs():
    means2d, conics, log_opacity, depth, features, visible = random_splats(torch.float64)
    with pytest.raises(ValueError, match=r"visible must be bool \[2, 2, 12\], got torch.int64 \[2, 2, 12\]"):
        composite_sparse(means2d, conics, log_opacity, depth, features, visible.long(), WIDTH, HEIGHT)


def test_composite_sparse_names_a_wrong_shape():
    means2d, conics, log_opacity, depth, features, visible = random_splats(torch.float64)
    with pytest.raises(RuntimeError, match=r"log_opacity must be \[B, N\], got \[2, 11\]"):
        composite_sparse(means2d, conics, log_opacity[:, :11], depth, features, visible, WIDTH, HEIGHT)


def render(field, obs, backend, **render_settings):
    return render_field(field, obs, FitConfig(render=RenderConfig(backend=backend, **render_settings)))


@pytest.fixture(scope="module")
def tabletop_field(tabletop_views):
    config = FitConfig()
    obs = GaussianTeacher(config).prepare(**sim_teacher_inputs(tabletop_views))
    field, _ = init_gaussian_field(obs.depth, obs.geo_valid, obs.intrinsics, obs.extrinsics, obs.features, config)
    return field, obs


@pytest.fixture
def one_projection(monkeypatch):
    """The reference backend projecting with the CPU kernel, so that what is compared is the
    two compositors: the two projections agree to float rounding (tested above), which is
    enough to swap the order of Gaussians whose depths tie, as level cameras over a floor make them."""
    monkeypatch.setattr(renderer, "_project_reference", lambda *arguments: renderer._project_cpu(*arguments[:8]))


def assert_renders_alike(sparse, dense):
    torch.testing.assert_close(sparse.alpha, dense.alpha, atol=1e-5, rtol=0)
    # Normalised maps are ratios to the coverage: compared where something covers the pixel
    # (T_valid's threshold), and as accumulated sums (times coverage) everywhere.
    covered = dense.alpha > 1e-4
    for name in ("features", "depth"):
        s, d = getattr(sparse, name), getattr(dense, name)
        if name == "features":
            s, d, weight = s, d, dense.alpha[..., None]
        else:
            weight = dense.alpha
        torch.testing.assert_close(s * weight, d * weight, atol=1e-5, rtol=0, msg=name)
        assert torch.allclose(s[covered], d[covered], atol=1e-3, rtol=0), name
    torch.testing.assert_close(sparse.depth[dense.alpha > 0.5], dense.depth[dense.alpha > 0.5], atol=1e-5, rtol=0)


def test_sparse_backend_renders_the_tabletop_as_the_dense_one(tabletop_field, one_projection):
    field, obs = tabletop_field
    assert_renders_alike(render(field, obs, "cpu"), render(field, obs, "reference"))


def test_a_gaussian_grown_over_the_whole_view_renders_alike(tabletop_field, one_projection):
    field, obs = tabletop_field
    grown = type(field)(**{name: getattr(field, name).clone() for name in vars(field)})
    camera_centre = -obs.extrinsics[0, 0, :3, :3].T @ obs.extrinsics[0, 0, :3, 3]
    nearest = (grown.means[0] - camera_centre).norm(dim=-1).masked_fill(~grown.mask[0], torch.inf).argmin()
    grown.scales[0, nearest] *= 80.0
    grown.opacities[0, nearest] = 0.5
    dense = render(grown, obs, "reference")
    assert dense.alpha[0, 0].min() > 0.4  # it covers every pixel of the view
    assert_renders_alike(render(grown, obs, "cpu"), dense)


def test_sparse_backend_gradients_match_the_dense_ones(tabletop_field, one_projection):
    field, obs = tabletop_field
    grads = {}
    for backend in ("reference", "cpu"):
        params = {
            name: getattr(field, name).double().clone().requires_grad_()
            for name in ("means", "quats", "scales", "opacities")
        }
        out = render_gaussians(
            **params,
            features=field.features.double(),
            viewmats=obs.extrinsics.double(),
            intrinsics=obs.intrinsics.double(),
            width=obs.grid_size,
            height=obs.grid_size,
            mask=field.mask,
            config=RenderConfig(backend=backend),
        )
        # Normalised maps on well-covered pixels: where the coverage is ~1e-4, the dropped
        # ~1e-7 is a 1e-3 change of the ratio, which the gradient of a ratio shows.
        covered = (out.alpha > 0.5).detach()
        loss = (
            ((out.features * obs.features.double()).sum(-1) * covered).sum()
            + (out.depth * covered).sum()
            + out.alpha.sum()
        )
        grads[backend] = torch.autograd.grad(loss, list(params.values()))
    for name, s, d in zip(("means", "quats", "scales", "opacities"), grads["cpu"], grads["reference"]):
        torch.testing.assert_close(s, d, atol=1e-6 * d.abs().max().item(), rtol=0, msg=name)


def test_sparse_and_dense_teachers_fit_alike(tabletop_views, one_projection):
    inputs = sim_teacher_inputs(tabletop_views)
    results = {}
    for backend in ("reference", "cpu"):
        config = FitConfig(optim=FitOptimConfig(steps=10), render=RenderConfig(backend=backend))
        results[backend] = GaussianTeacher(config)(**inputs)
    sparse, dense = results["cpu"], results["reference"]
    # The first render is the same; after it the gradients agree to float rounding, which
    # Adam's normalised steps grow on Gaussians whose gradient is ~0 (as for a sample fitted
    # in another batch): the fits part slowly, so they are compared as fits.
    torch.testing.assert_close(sparse.history.loss[0], dense.history.loss[0], atol=1e-6, rtol=0)
    torch.testing.assert_close(sparse.history.loss, dense.history.loss, atol=2e-4, rtol=0)
    valid = dense.targets.valid
    assert torch.equal(sparse.targets.valid, valid)
    depth_error = (sparse.targets.depth - dense.targets.depth).abs()[valid]
    assert (depth_error > 1e-3).float().mean() < 0.02 and depth_error.mean() < 2e-4
    cosine = torch.nn.functional.cosine_similarity(sparse.targets.semantic, dense.targets.semantic, dim=-1)
    assert cosine[valid].min() > 0.9999


def projection_inputs(tabletop_field, dtype):
    field, obs = tabletop_field
    params = [getattr(field, name).to(dtype).clone().requires_grad_() for name in ("means", "quats", "scales")]
    # A Gaussian behind the near plane and one far outside the image, where the Jacobian's clamps act.
    with torch.no_grad():
        params[0][0, 0] = params[0][0, 0] + 5.0 * obs.extrinsics[0, 0, 2, :3].to(dtype) * -1
        params[0][0, 1, 0] += 3.0
    cameras = (obs.extrinsics[..., :3, :].to(dtype), obs.intrinsics.to(dtype))
    return params, cameras, obs.grid_size


@pytest.mark.parametrize(("dtype", "tol"), [(torch.float64, 1e-12), (torch.float32, 1e-5)])
def test_cpu_projection_equals_the_torch_one_in_values_and_gradients(tabletop_field, dtype, tol):
    config = RenderConfig()
    results = []
    for project in ("torch", "kernel"):
        params, cameras, grid = projection_inputs(tabletop_field, dtype)
        if project == "torch":
            outputs = project_gaussians(*params, *cameras, grid, grid, config)[:3]
        else:
            outputs = project_gaussians_cpu(*params, *cameras, grid, grid, config.near_plane, config.eps2d)
        grads = torch.autograd.grad(weighted_sum(outputs), params)
        results.append((outputs, grads))
    (torch_outputs, torch_grads), (kernel_outputs, kernel_grads) = results
    assert (torch_outputs[2] < config.near_plane).any()  # the near plane's clamp is exercised
    for name, k, t in zip(("means2d", "conics", "depth"), kernel_outputs, torch_outputs):
        torch.testing.assert_close(k, t, atol=tol * t.abs().max().item(), rtol=tol, msg=name)
    for name, k, t in zip(("means", "quats", "scales"), kernel_grads, torch_grads):
        torch.testing.assert_close(k, t, atol=tol * t.abs().max().item(), rtol=0, msg=name)


def test_cpu_projection_gradcheck(tabletop_field):
    params, cameras, grid = projection_inputs(tabletop_field, torch.float64)
    small = [p.detach()[:, 2:8].clone().requires_grad_() for p in params]
    config = RenderConfig()
    assert torch.autograd.gradcheck(
        lambda *x: project_gaussians_cpu(*x, *cameras, grid, grid, config.near_plane, config.eps2d), tuple(small)
    )


def test_render_settings_are_checked():
    with pytest.raises(
        ConfigError, match="render.backend must be one of 'auto', 'reference', 'cpu', 'gsplat', got 'splat'"
    ):
        RenderConfig(backend="splat")


def test_log_alpha_cut_is_checked():
    with pytest.raises(
        ConfigError, match=r"^render.sparse_log_alpha_cut must be a finite number >= -80 and < 0, got -100.0$"
    ):
        RenderConfig(sparse_log_alpha_cut=-100.0)


def test_cpu_backend_refuses_tensors_off_the_cpu(tabletop_field):
    field, obs = tabletop_field
    on_meta = type(field)(**{name: getattr(field, name).to("meta") for name in vars(field)})
    meta_obs = type(obs)(**{name: getattr(obs, name).to("meta") for name in vars(obs)})
    with pytest.raises(
        ValueError,
        match=r"^render.backend='sparse' runs on the CPU, the tensors are on meta: use render.backend=reference or gsplat there$",
    ):
        render(on_meta, meta_obs, "sparse")


@pytest.mark.parametrize(
    ("backend", "device", "resolved"),
    [
        ("auto", "cpu", "cpu"),
        ("auto", "cuda", "reference"),
        ("auto", "meta", "reference"),
        ("sparse", "cpu", "cpu"),
        ("dense", "cpu", "reference"),
        ("dense", "cuda:1", "reference"),
        ("reference", "cpu", "reference"),
        ("cpu", "cpu", "cpu"),
    ],
)
def test_backends_resolve_to_the_kernels_that_run(backend, device, resolved):
    assert resolve_backend(backend, device) == resolved


def test_a_kernel_that_does_not_build_names_a_backend_that_renders_without_it(tabletop_field, monkeypatch):
    """The build error's advice works: with the C++ kernels unbuildable, the reference
    backend still renders, exactly as it does with them."""
    from torch.utils import cpp_extension

    field, obs = tabletop_field
    expected = render(field, obs, "reference")

    def no_compiler(**kwargs):
        raise OSError("c++: command not found")

    monkeypatch.setattr(cpp_extension, "load", no_compiler)
    monkeypatch.setattr(cpu_splatting, "_kernels", cpu_splatting._kernels.__wrapped__)  # build again, uncached
    with pytest.raises(
        RuntimeError,
        match=r"did not build: c\+\+: command not found.*--fit.render.backend=reference, in the pass and in the demo",
    ):
        render(field, obs, "cpu")
    rendered = render(field, obs, "reference")
    for name in ("features", "depth", "alpha"):
        torch.testing.assert_close(getattr(rendered, name), getattr(expected, name), atol=0, rtol=0)
