"""render.backend=gsplat: the arguments handed to gsplat, checked on the CPU against gsplat's
own PyTorch reference projection; the rasterization itself against the sparse renderer on CUDA.

Needs no simulator (the scene is the plane fixture), so it also runs on a GPU machine
that has PyTorch and gsplat but not MuJoCo.
"""

import math
import sys

import pytest
import torch

# gsplat's PyTorch reference of its CUDA projection: the one part of gsplat that runs without
# a GPU, and the statement of its conventions (it has no public CPU entry point).
from gsplat.cuda._torch_impl import _fully_fused_projection, _quat_scale_to_covar_preci

from lerobot_gaussianwam.gaussian_field.config import RenderConfig, FitConfig
from lerobot_gaussianwam.gaussian_field.gaussians import init_gaussian_field
from lerobot_gaussianwam.gaussian_field.renderer import gsplat_arguments, project_gaussians, render_gaussians

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="gsplat rasterizes on CUDA only")


@pytest.fixture
def plane_field(plane_observation):
    """The initial field of two views of a plane, with random 64-D features; Gaussian 0 is
    moved far off every image (where the projection's clamps act) and Gaussian 1 masked out."""
    obs = plane_observation
    field, _ = init_gaussian_field(obs.depth, obs.geo_valid, obs.intrinsics, obs.extrinsics, obs.features, FitConfig())
    field.means[0, 0] += torch.tensor([0.0, 2.0, 0.0])
    field.mask[0, 1] = False
    return field, obs


def render(field, obs, backend, device="cpu", **settings):
    return render_gaussians(
        *(getattr(field, name).to(device) for name in ("means", "quats", "scales", "opacities", "features")),
        obs.extrinsics.to(device),
        obs.intrinsics.to(device),
        obs.grid_size,
        obs.grid_size,
        mask=field.mask.to(device),
        config=RenderConfig(backend=backend, **settings),
    )


def test_gsplat_projects_the_handed_gaussians_as_the_renderer_does(plane_field):
    field, obs = plane_field
    config = RenderConfig()
    tensors = [getattr(field, name).double() for name in ("means", "quats", "scales", "opacities", "features")]
    cameras = (obs.extrinsics.double(), obs.intrinsics.double())
    arguments = gsplat_arguments(*tensors, *cameras, field.mask, config)
    covariances, _ = _quat_scale_to_covar_preci(arguments["quats"], arguments["scales"], compute_preci=False)
    radii, means2d, depth, conics, _ = _fully_fused_projection(
        arguments["means"],
        covariances,
        arguments["viewmats"],
        arguments["Ks"],
        obs.grid_size,
        obs.grid_size,
        eps2d=arguments["eps2d"],
        near_plane=arguments["near_plane"],
    )
    ours = project_gaussians(*tensors[:3], *cameras, obs.grid_size, obs.grid_size, config)
    in_front = ours[3]
    assert in_front.all()
    # The off-image Gaussian projects beyond the Jacobian's clamp in both views (the image
    # plus 15% of its size, the principal point being central), and gsplat culls it.
    off_image = ours[0][0, :, 0]  # [V, 2]
    assert ((off_image < -0.15 * obs.grid_size) | (off_image > 1.15 * obs.grid_size)).any(-1).all()
    assert (radii[0, :, 0] == 0).all()
    assert (radii[0, :, 2:] > 0).any()
    for name, theirs, mine in (("means2d", means2d, ours[0]), ("conics", conics, ours[1]), ("depth", depth, ours[2])):
        torch.testing.assert_close(theirs, mine, atol=1e-10, rtol=1e-10, msg=name)


def test_gsplat_gets_peaks_cameras_and_channels_in_its_terms(plane_field):
    field, obs = plane_field
    config = RenderConfig(alpha_max=0.99)
    arguments = gsplat_arguments(
        field.means,
        field.quats,
        field.scales,
        field.opacities,
        field.features,
        obs.extrinsics,
        obs.intrinsics,
        field.mask,
        config,
    )
    expected_peaks = torch.where(field.mask, field.opacities * 0.99, torch.zeros_like(field.opacities))
    torch.testing.assert_close(arguments["opacities"], expected_peaks, atol=0, rtol=0)
    assert arguments["opacities"][0, 1] == 0.0
    assert arguments["viewmats"].shape == (1, 2, 4, 4)
    torch.testing.assert_close(arguments["viewmats"][..., :3, :], obs.extrinsics, atol=0, rtol=0)
    torch.testing.assert_close(arguments["viewmats"][..., 3, :], torch.tensor([[[0.0, 0, 0, 1]] * 2]), atol=0, rtol=0)
    assert (arguments["render_mode"], arguments["channel_chunk"], arguments["packed"]) == ("RGB+D", 65, False)


def test_gsplat_backend_refuses_cpu_tensors(plane_field):
    field, obs = plane_field
    with pytest.raises(
        ValueError,
        match=r"^render.backend='gsplat' runs on CUDA, the tensors are on cpu: use render.backend=cpu or reference there$",
    ):
        render(field, obs, "gsplat")


def test_gsplat_backend_names_the_missing_package(plane_field, monkeypatch):
    field, obs = plane_field
    monkeypatch.setitem(sys.modules, "gsplat", None)  # what an environment without gsplat imports
    with pytest.raises(
        ImportError,
        match=r"render.backend='gsplat' needs the gsplat package \(pip install 'lerobot_policy_gaussianwam\[gsplat\]'\)",
    ):
        render(field, obs, "gsplat")


@needs_cuda
def test_gsplat_renders_as_the_sparse_renderer_cut_where_gsplat_cuts(plane_field):
    """gsplat skips footprints below 1/255: so does the sparse renderer at that cut. What is
    left is gsplat stopping a pixel before the Gaussian that would take its transmittance
    T to 1e-4 or below: with peaks of at most 0.9 that drops at most 1e-4 * 0.9 / 0.1 of coverage."""
    field, obs = plane_field
    sparse = render(field, obs, "cpu", sparse_log_alpha_cut=math.log(1 / 255))
    rasterized = render(field, obs, "gsplat", device="cuda")
    coverage = rasterized.alpha.cpu()
    torch.testing.assert_close(coverage, sparse.alpha, atol=1.1e-3, rtol=0)
    for name in ("features", "depth"):  # accumulated: normalised maps times their own coverage
        accumulated, expected = [
            getattr(output, name).cpu() * (output.alpha.cpu()[..., None] if name == "features" else output.alpha.cpu())
            for output in (rasterized, sparse)
        ]
        scale = getattr(sparse, name).abs().max().item()
        torch.testing.assert_close(accumulated, expected, atol=1.1e-3 * scale, rtol=0, msg=name)


@needs_cuda
def test_gsplat_gradients_follow_the_sparse_renderer_s(plane_field):
    field, obs = plane_field
    generator = torch.Generator().manual_seed(1)
    weights = [torch.randn(1, 2, 14, 14, *extra, generator=generator) for extra in ((64,), (), ())]

    def gradients(backend, device):
        leaves = [getattr(field, name).to(device).clone().requires_grad_() for name in ("means", "scales", "opacities")]
        rendered = render_gaussians(
            leaves[0],
            field.quats.to(device),
            leaves[1],
            leaves[2],
            field.features.to(device),
            obs.extrinsics.to(device),
            obs.intrinsics.to(device),
            obs.grid_size,
            obs.grid_size,
            mask=field.mask.to(device),
            config=RenderConfig(backend=backend, sparse_log_alpha_cut=math.log(1 / 255)),
        )
        outputs = (rendered.features * rendered.alpha[..., None], rendered.depth * rendered.alpha, rendered.alpha)
        loss = sum((output * weight.to(device)).sum() for output, weight in zip(outputs, weights))
        return [gradient.cpu() for gradient in torch.autograd.grad(loss, leaves)]

    for name, rasterized, sparse in zip(
        ("means", "scales", "opacities"), gradients("gsplat", "cuda"), gradients("cpu", "cpu")
    ):
        assert (rasterized - sparse).norm() <= 2e-2 * sparse.norm(), name


@needs_cuda
def test_gsplat_backend_refuses_float64(plane_field):
    field, obs = plane_field
    tensors = [getattr(field, name).cuda().double() for name in ("means", "quats", "scales", "opacities", "features")]
    cameras = (obs.extrinsics.cuda().double(), obs.intrinsics.cuda().double())
    with pytest.raises(ValueError, match="the gsplat renderer renders float32 Gaussians, got torch.float64"):
        render_gaussians(*tensors, *cameras, obs.grid_size, obs.grid_size, config=RenderConfig(backend="gsplat"))
