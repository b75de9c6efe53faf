"""Differentiable depth-aware soft splatting of 3D Gaussians, pure PyTorch.

Written by hand because no library renders Gaussians on the CPU (gsplat's
rasterizer is CUDA-only). The conventions follow gsplat's ``rasterization``:
(w, x, y, z) quaternions, camera-from-world view matrices, pixel centres at
``+0.5``, an EWA 2D covariance with a ``eps2d`` low-pass, front-to-back alpha
compositing with per-view depth sorting, opacity-weighted footprints kept
below ``alpha_max``.

Compositing is front-to-back alpha blending rather than a soft z-buffer: it
occludes exactly (a surface hides what is behind it instead of blending with
it at a temperature), its accumulated weight is the usual coverage
``1 - prod(1 - alpha)``, and it is what gsplat computes, so gsplat's CUDA
rasterizer is a third backend (``backend="gsplat"``, ``gsplat_arguments``).

Three backends render the same field (``RenderConfig.backend``, resolved once by
``resolve_backend``): "reference" projects with ``project_gaussians`` and evaluates
every Gaussian-pixel pair as four tensor ops (the Mahalanobis form of all pairs is
one matmul against a quadratic pixel basis, the composited maps one matmul of the
blend weights with the features), on any device; "cpu" projects in a C++ kernel and
composites, for each pixel, only the Gaussians whose footprint reaches it
(cpu_splatting; on the 14 x 14 teacher grid about a quarter of the pairs); "gsplat"
hands the field to gsplat's CUDA rasterizer.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import torch
from torch import Tensor

from .cameras import pixel_centers
from ..config_errors import MissingPackage
from .config import BACKEND_ALIASES, RenderConfig, check_backend_name
from .compositing import composite
from .cpu_splatting import composite_sparse, project_gaussians_cpu
from .gaussians import quat_to_rotmat

# log(alpha) of Gaussians that must not render: exp() of it is exactly 0 in float32.
_INVISIBLE_LOG_ALPHA = -1e4


@dataclass
class RenderOutput:
    features: Tensor  # [B, V, H, W, C] alpha-normalised features
    depth: Tensor  # [B, V, H, W] expected z-depth (alpha-normalised)
    alpha: Tensor  # [B, V, H, W] coverage, 1 - prod(1 - alpha_i)


def _check_inputs(means, quats, scales, opacities, features, viewmats, intrinsics, mask) -> None:
    batch, num = means.shape[:2]
    expected = {
        "means": (means, (batch, num, 3)),
        "quats": (quats, (batch, num, 4)),
        "scales": (scales, (batch, num, 3)),
        "opacities": (opacities, (batch, num)),
    }
    if means.ndim != 3 or means.shape[-1] != 3:
        raise ValueError(f"means must be [B, N, 3], got {tuple(means.shape)}")
    for name, (tensor, shape) in expected.items():
        if tuple(tensor.shape) != shape:
            raise ValueError(f"{name} must be {list(shape)}, got {list(tensor.shape)}")
    if features.ndim != 3 or features.shape[:2] != (batch, num):
        raise ValueError(f"features must be [{batch}, {num}, C], got {list(features.shape)}")
    if viewmats.ndim != 4 or viewmats.shape[0] != batch or viewmats.shape[-2:] not in ((3, 4), (4, 4)):
        raise ValueError(f"viewmats must be [{batch}, V, 3, 4] or [{batch}, V, 4, 4], got {list(viewmats.shape)}")
    if intrinsics.shape != (*viewmats.shape[:2], 3, 3):
        raise ValueError(f"intrinsics must be [{batch}, {viewmats.shape[1]}, 3, 3], got {list(intrinsics.shape)}")
    if mask is not None and tuple(mask.shape) != (batch, num):
        raise ValueError(f"mask must be [{batch}, {num}], got {list(mask.shape)}")


def project_gaussians(
    means: Tensor,  # [B, N, 3]
    quats: Tensor,  # [B, N, 4] (w, x, y, z)
    scales: Tensor,  # [B, N, 3]
    viewmats: Tensor,  # [B, V, 3, 4]
    intrinsics: Tensor,  # [B, V, 3, 3]
    width: int,
    height: int,
    config: RenderConfig,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """EWA projection: means2d [B,V,N,2], conics [B,V,N,3] (a, b, c of the inverse
    2D covariance), z-depths [B,V,N], and in-front mask [B,V,N].

    The 2D covariance is (J R_view R_q S)(J R_view R_q S)^T + eps2d I, formed
    row by row: the 3D covariance is never built.
    """
    rotation, translation = viewmats[..., :3, :3], viewmats[..., :3, 3]
    means_cam = torch.einsum("bvij,bnj->bvni", rotation, means) + translation[:, :, None]  # [B, V, N, 3]
    rotated_axes = torch.einsum("bvij,bnjk->bvnik", rotation, quat_to_rotmat(quats) * scales[..., None, :])
    depth = means_cam[..., 2]
    in_front = depth > config.near_plane
    z = depth.clamp(min=config.near_plane)  # finite everywhere, so no NaN flows back
    fx, fy = intrinsics[..., 0, 0, None], intrinsics[..., 1, 1, None]
    cx, cy = intrinsics[..., 0, 2, None], intrinsics[..., 1, 2, None]
    x_over_z, y_over_z = means_cam[..., 0] / z, means_cam[..., 1] / z
    # As in gsplat, the Jacobian is evaluated with x/z, y/z clamped to the image plus
    # 30% of the half field of view's tangent, so Gaussians far outside it keep a sane footprint.
    margin_x, margin_y = 0.15 * width / fx, 0.15 * height / fy
    tx = x_over_z.clamp(-cx / fx - margin_x, (width - cx) / fx + margin_x)
    ty = y_over_z.clamp(-cy / fy - margin_y, (height - cy) / fy + margin_y)
    # Rows of J @ rotated_axes with J = [[fx/z, 0, -fx tx/z], [0, fy/z, -fy ty/z]].
    row_x = (fx / z)[..., None] * (rotated_axes[..., 0, :] - tx[..., None] * rotated_axes[..., 2, :])
    row_y = (fy / z)[..., None] * (rotated_axes[..., 1, :] - ty[..., None] * rotated_axes[..., 2, :])
    sxx = (row_x * row_x).sum(-1) + config.eps2d
    syy = (row_y * row_y).sum(-1) + config.eps2d
    sxy = (row_x * row_y).sum(-1)
    inv_det = 1.0 / (sxx * syy - sxy * sxy)  # >= eps2d^2 > 0
    conics = torch.stack([syy * inv_det, -sxy * inv_det, sxx * inv_det], dim=-1)
    means2d = torch.stack([fx * x_over_z + cx, fy * y_over_z + cy], dim=-1)
    return means2d, conics, depth, in_front


def _footprint_meets_image(
    means2d: Tensor,  # [..., N, 2]
    conics: Tensor,  # [..., N, 3]
    width: int,
    height: int,
    num_sigma: float,
) -> Tensor:  # [..., N] bool
    """Whether the disc of radius num_sigma * (largest standard deviation) around
    each projected centre overlaps the image."""
    a, b, c = conics.detach().unbind(-1)
    smallest_precision = 0.5 * (a + c) - torch.sqrt((0.5 * (a - c)) ** 2 + b * b)
    radius = num_sigma * torch.rsqrt(smallest_precision.clamp(min=1e-12))
    x, y = means2d.detach().unbind(-1)
    return (x + radius > 0) & (x - radius < width) & (y + radius > 0) & (y - radius < height)


def _quadratic_coefficients(
    means2d: Tensor,  # [..., N, 2] relative to the image centre
    conics: Tensor,  # [..., N, 3]
    log_opacity: Tensor,  # [..., N]
) -> Tensor:  # [..., 6, N]
    """Coefficients c with log(alpha) = [u^2, uv, v^2, u, v, 1] . c for pixel (u, v).

    log(alpha) = log(o) - 0.5 d^T Conic d with d = (u - mx, v - my), expanded.
    """
    a, b, c = conics.unbind(-1)
    mx, my = means2d.unbind(-1)
    coeffs = torch.stack(
        [
            -0.5 * a,
            -b,
            -0.5 * c,
            a * mx + b * my,
            b * mx + c * my,
            log_opacity - 0.5 * (a * mx * mx + 2 * b * mx * my + c * my * my),
        ],
        dim=-2,
    )
    return coeffs


def _drawn(
    means2d: Tensor,  # [B, V, N, 2]
    conics: Tensor,  # [B, V, N, 3]
    in_front: Tensor,  # [B, V, N]
    mask: Tensor | None,  # [B, N]
    width: int,
    height: int,
    config: RenderConfig,
) -> Tensor:  # [B, V, N] bool
    """What each view draws: real Gaussians in front of it whose culled footprint meets it."""
    visible = in_front if mask is None else in_front & mask[:, None]
    if config.cull_sigma > 0:
        visible = visible & _footprint_meets_image(means2d, conics, width, height, config.cull_sigma)
    return visible


def _log_peak(opacities: Tensor, config: RenderConfig) -> Tensor:  # [B, N] -> [B, N]
    """log of each footprint's peak, opacity times alpha_max."""
    return torch.log(opacities.clamp(min=1e-12) * config.alpha_max)


def _sorted_splats(
    means2d: Tensor,  # [B, V, N, 2]
    conics: Tensor,  # [B, V, N, 3]
    depth: Tensor,  # [B, V, N]
    in_front: Tensor,  # [B, V, N]
    opacities: Tensor,  # [B, N]
    features: Tensor,  # [B, N, C]
    mask: Tensor | None,  # [B, N]
    width: int,
    height: int,
    config: RenderConfig,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The reference compositor's inputs, every projected Gaussian sorted front to back in
    every view: quadratic coefficients [B, V, 6, N], features [B, V, N, C], depths
    [B, V, N] and visibility [B, V, N], invisible Gaussians last."""
    visible = _drawn(means2d, conics, in_front, mask, width, height, config)
    # The sort is stable: equal depths are common (quantised depth buffers, level
    # cameras over a floor) and must composite in the same order whatever else is present.
    order = torch.where(visible, depth, torch.inf).argsort(dim=-1, stable=True)  # [B, V, N]
    means2d = means2d.gather(-2, order[..., None].expand(*order.shape, 2))
    conics = conics.gather(-2, order[..., None].expand(*order.shape, 3))
    depth = depth.gather(-1, order)
    visible = visible.gather(-1, order)
    log_opacity = _log_peak(opacities, config)[:, None].expand_as(depth).gather(-1, order)
    sorted_features = features[:, None].expand(-1, depth.shape[1], -1, -1)
    sorted_features = sorted_features.gather(-2, order[..., None].expand(*order.shape, features.shape[-1]))

    # Invisible Gaussians also get a harmless footprint (~0 on every pixel), whatever
    # their (possibly huge or inf) projected coordinates.
    centre = means2d.new_tensor([0.5 * width, 0.5 * height])
    means2d = torch.where(visible[..., None], means2d - centre, torch.zeros_like(means2d))
    conics = torch.where(visible[..., None], conics, conics.new_tensor([1.0, 0.0, 1.0]))
    log_opacity = torch.where(visible, log_opacity, torch.full_like(log_opacity, _INVISIBLE_LOG_ALPHA))
    return _quadratic_coefficients(means2d, conics, log_opacity), sorted_features, depth, visible


@functools.cache
def _compiled_sorted_splats():
    return torch.compile(_sorted_splats, dynamic=False)


@functools.cache
def _compiled_projection():
    return torch.compile(project_gaussians, dynamic=False)


def _project_reference(
    means, quats, scales, viewmats, intrinsics, width, height, config, compile
) -> tuple[Tensor, Tensor, Tensor, Tensor]:  # means2d, conics, depth, in front
    project = _compiled_projection() if compile else project_gaussians
    return project(means, quats, scales, viewmats, intrinsics, width, height, config)


def _project_cpu(
    means, quats, scales, viewmats, intrinsics, width, height, config
) -> tuple[Tensor, Tensor, Tensor, Tensor]:  # means2d, conics, depth, in front
    """The CPU kernel's projection; cameras that need gradients (the kernel treats them
    as constants, as the fit's are) are projected by ``project_gaussians``, which
    computes the same values."""
    if viewmats.requires_grad or intrinsics.requires_grad:
        return project_gaussians(means, quats, scales, viewmats, intrinsics, width, height, config)
    means2d, conics, depth = project_gaussians_cpu(
        means, quats, scales, viewmats, intrinsics, width, height, config.near_plane, config.eps2d
    )
    return means2d, conics, depth, depth.detach() > config.near_plane


def resolve_backend(backend: str, device: torch.device | str) -> str:
    """The backend that renders tensors on ``device``: "reference", "cpu" or "gsplat".

    "auto" is "cpu" on the CPU and "reference" elsewhere; the names of earlier
    releases map to their successors. A backend that cannot run on ``device``
    is refused here, before any work.
    """
    check_backend_name(backend)  # a config changed after it was checked
    device_type = torch.device(device).type
    resolved = BACKEND_ALIASES.get(backend, backend)
    if resolved == "auto":
        resolved = "cpu" if device_type == "cpu" else "reference"
    if resolved == "cpu" and device_type != "cpu":
        raise ValueError(
            f"render.backend={backend!r} runs on the CPU, the tensors are on {device_type}: "
            "use render.backend=reference or gsplat there"
        )
    if resolved == "gsplat":
        _import_gsplat()
        if device_type != "cuda":
            raise ValueError(
                f"render.backend='gsplat' runs on CUDA, the tensors are on {device_type}: "
                "use render.backend=cpu or reference there"
            )
    return resolved


@functools.cache
def _pixel_basis(height: int, width: int, dtype: torch.dtype, device: torch.device) -> Tensor:  # [P, 6]
    """(u^2, uv, v^2, u, v, 1) of every pixel centre, relative to the image centre."""
    uv = pixel_centers(height, width, device=device, dtype=dtype).reshape(-1, 2)
    u, v = (uv - uv.new_tensor([0.5 * width, 0.5 * height])).unbind(-1)
    return torch.stack([u * u, u * v, v * v, u, v, torch.ones_like(u)], dim=-1)


def render_gaussians(
    means: Tensor,  # [B, N, 3] world
    quats: Tensor,  # [B, N, 4] (w, x, y, z)
    scales: Tensor,  # [B, N, 3]
    opacities: Tensor,  # [B, N]
    features: Tensor,  # [B, N, C]
    viewmats: Tensor,  # [B, V, 3, 4] or [B, V, 4, 4] camera-from-world (OpenCV)
    intrinsics: Tensor,  # [B, V, 3, 3] pixel-space K (gsplat's Ks), pixel centres at +0.5
    width: int,
    height: int,
    mask: Tensor | None = None,  # [B, N] bool; False entries are not rendered
    config: RenderConfig | None = None,
    compile: bool = False,  # reference backend: torch.compile the projection and sorting (same results)
) -> RenderOutput:
    """Render features, expected depth and coverage of every view of every sample.

    Per pixel p and view, Gaussians sorted front to back by their centre's
    z-depth contribute weights ``w_i = alpha_i(p) prod_{j<i} (1 - alpha_j(p))``
    with ``alpha_i(p) = alpha_max o_i exp(-0.5 d^T Sigma2d^-1 d)``.
    Coverage is ``A = sum_i w_i``; features and depth are ``sum_i w_i f_i / A``
    (0 where nothing covers the pixel). ``config.backend`` (``resolve_backend``)
    picks the kernels: "cpu" skips pairs with ``log alpha_i(p) <= config.sparse_log_alpha_cut``,
    "reference" evaluates them all, "gsplat" hands the Gaussians to gsplat's CUDA
    rasterizer (which skips ``alpha_i(p) < 1/255``).
    """
    config = config or RenderConfig()
    _check_inputs(means, quats, scales, opacities, features, viewmats, intrinsics, mask)
    backend = resolve_backend(config.backend, means.device)
    compositor = {"cpu": _composite_cpu, "reference": _composite_reference, "gsplat": _composite_gsplat}[backend]
    rendered_features, rendered_depth, coverage = compositor(
        means,
        quats,
        scales,
        opacities,
        features,
        viewmats[..., :3, :],
        intrinsics,
        mask,
        width,
        height,
        config,
        compile,
    )
    grid = (means.shape[0], viewmats.shape[1], height, width)
    return RenderOutput(
        features=rendered_features.reshape(*grid, -1), depth=rendered_depth.reshape(grid), alpha=coverage.reshape(grid)
    )


def _composite_reference(
    means, quats, scales, opacities, features, viewmats, intrinsics, mask, width, height, config, compile
) -> tuple[Tensor, Tensor, Tensor]:  # features [B, V, P, C], depth [B, V, P], coverage [B, V, P]
    """Every Gaussian-pixel pair, as dense matmuls (compositing.composite), normalised."""
    projected = _project_reference(means, quats, scales, viewmats, intrinsics, width, height, config, compile)
    splat = _compiled_sorted_splats() if compile else _sorted_splats
    coeffs, sorted_features, depth, visible = splat(*projected, opacities, features, mask, width, height, config)
    # Invisible Gaussians are last in every view: cut the tail no view of any sample needs.
    keep = max(int(visible.sum(-1).max()), 1)
    coeffs, sorted_features, depth, visible = (
        coeffs[..., :keep],
        sorted_features[..., :keep, :],
        depth[..., :keep],
        visible[..., :keep],
    )
    basis = _pixel_basis(height, width, means.dtype, means.device)
    return _normalised(*composite(basis, coeffs, sorted_features, depth, visible))


def _normalised(
    accumulated_features: Tensor,  # [B, V, P, C] sum w f
    accumulated_depth: Tensor,  # [B, V, P] sum w z
    coverage: Tensor,  # [B, V, P] sum w
) -> tuple[Tensor, Tensor, Tensor]:  # features [B, V, P, C], depth [B, V, P], coverage [B, V, P]
    """Features and depth divided by the coverage (0 where nothing covers the pixel)."""
    inverse_coverage = 1.0 / coverage.clamp(min=1e-12)
    return accumulated_features * inverse_coverage[..., None], accumulated_depth * inverse_coverage, coverage


def _composite_cpu(
    means, quats, scales, opacities, features, viewmats, intrinsics, mask, width, height, config, compile
) -> tuple[Tensor, Tensor, Tensor]:  # features [B, V, P, C], depth [B, V, P], coverage [B, V, P]
    """Only the pairs whose footprint reaches the pixel, projected, composited and normalised
    by the CPU kernels (cpu_splatting) in each view's front-to-back order."""
    means2d, conics, depth, in_front = _project_cpu(means, quats, scales, viewmats, intrinsics, width, height, config)
    visible = _drawn(means2d, conics, in_front, mask, width, height, config)
    log_opacity = _log_peak(opacities, config)
    # The kernel sorts each view as the reference does: by depth, equal depths by index.
    return composite_sparse(
        means2d,
        conics,
        log_opacity,
        depth,
        features,
        visible,
        width,
        height,
        config.sparse_log_alpha_cut,
        normalise=True,
    )


def gsplat_arguments(
    means: Tensor,  # [B, N, 3] world
    quats: Tensor,  # [B, N, 4] (w, x, y, z)
    scales: Tensor,  # [B, N, 3]
    opacities: Tensor,  # [B, N]
    features: Tensor,  # [B, N, C]
    viewmats: Tensor,  # [B, V, 3, 4] or [B, V, 4, 4] camera-from-world
    intrinsics: Tensor,  # [B, V, 3, 3]
    mask: Tensor | None,  # [B, N] bool
    config: RenderConfig,
) -> dict:
    """Keyword arguments of ``gsplat.rasterization`` (all but width and height) that
    render these Gaussians as this renderer does.

    The conventions are already gsplat's; what maps: footprint peaks are
    ``opacity * alpha_max`` (at most 0.999, so gsplat's clamp of alpha at 0.999 never
    binds), Gaussians outside ``mask`` get peak 0 (gsplat culls peaks below 1/255),
    view matrices are completed to 4 x 4, and the z-depth rides as a last channel
    ("RGB+D": accumulated, normalised by the coverage afterwards as features are).
    gsplat culls by its own footprint radius (3.33 sigma or the 1/255 level), not
    ``cull_sigma``.
    """
    peaks = opacities * config.alpha_max
    if mask is not None:
        peaks = torch.where(mask, peaks, torch.zeros_like(peaks))
    last_row = viewmats.new_tensor([0.0, 0.0, 0.0, 1.0]).expand(*viewmats.shape[:2], 1, 4)
    return {
        "means": means,
        "quats": quats,
        "scales": scales,
        "opacities": peaks,
        "colors": features,
        "viewmats": torch.cat([viewmats[..., :3, :], last_row], dim=-2),
        "Ks": intrinsics,
        "near_plane": config.near_plane,
        "eps2d": config.eps2d,
        "render_mode": "RGB+D",
        "rasterize_mode": "classic",
        "packed": False,
        # All channels (features and depth) in one rasterization instead of chunks of 32.
        "channel_chunk": features.shape[-1] + 1,
    }


def _import_gsplat():
    try:
        import gsplat
    except ImportError as error:
        raise MissingPackage(
            "render.backend='gsplat' needs the gsplat package (pip install 'lerobot_policy_gaussianwam[gsplat]'), "
            f"which could not be imported: {error}"
        ) from error
    return gsplat


def _composite_gsplat(
    means, quats, scales, opacities, features, viewmats, intrinsics, mask, width, height, config, compile
) -> tuple[Tensor, Tensor, Tensor]:  # features [B, V, P, C], depth [B, V, P], coverage [B, V, P]
    """gsplat's CUDA projection and tile rasterizer, normalised by the coverage."""
    gsplat = _import_gsplat()
    if means.dtype != torch.float32:
        raise ValueError(f"the gsplat renderer renders float32 Gaussians, got {means.dtype}")
    arguments = gsplat_arguments(means, quats, scales, opacities, features, viewmats, intrinsics, mask, config)
    rendered, coverage, _ = gsplat.rasterization(
        width=width, height=height, **arguments
    )  # [B, V, H, W, C + 1], [.., 1]
    rendered = rendered.flatten(2, 3)
    return _normalised(rendered[..., :-1], rendered[..., -1], coverage.flatten(2, 4))
