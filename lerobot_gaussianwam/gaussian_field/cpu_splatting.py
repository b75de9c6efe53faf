"""Gaussian splatting on the CPU: the EWA projection and footprint-sparse compositing.

Both are C++ kernels with hand-derived backwards (``cpu_splatting.cpp``, built
with torch's extension builder at first use, ~20 s, then cached by torch under
``$TORCH_EXTENSIONS_DIR``), wrapped here as autograd Functions. They compute
what ``renderer.project_gaussians`` and ``compositing.composite`` compute, in a
few passes over memory instead of a hundred small tensor ops, and the
compositor evaluates only the Gaussian-pixel pairs that matter: each view lists,
for every pixel, the Gaussians whose footprint reaches it
(``log alpha > log_alpha_cut``), front to back. Lists are rebuilt on every
call, so they follow the Gaussians as the fit moves them.

Dropped pairs each weigh below ``exp(log_alpha_cut)``; at the default -20
(2e-9) a pixel under 500 Gaussians loses < 1e-6 of coverage.
"""

from __future__ import annotations

import contextlib
import functools
import os
import shutil
import sys
import sysconfig
from pathlib import Path

import torch
from torch import Tensor

_SOURCE = Path(__file__).with_name("cpu_splatting.cpp")

# Vector instructions for the kernels, by what torch's own kernels use on this CPU
# (each set is a separate build, so a shared extension cache serves mixed machines).
_VECTOR_FLAGS = {
    "AVX512": ["-mavx512f", "-mavx512vl", "-mavx512dq", "-mavx512bw", "-mavx2", "-mfma"],
    "AVX2": ["-mavx2", "-mfma"],
}


@contextlib.contextmanager
def _ninja_on_path():
    """torch's builder runs ``ninja`` from PATH; a venv that is not activated has
    its own ninja (a dependency) only in its scripts directory."""
    saved = os.environ.get("PATH", "")
    if shutil.which("ninja") is None:
        os.environ["PATH"] = os.pathsep.join([sysconfig.get_path("scripts"), str(Path(sys.executable).parent), saved])
    try:
        yield
    finally:
        os.environ["PATH"] = saved


@functools.cache
def _kernels():
    """The compiled ops (torch.ops.gaussianwam_splat), built once per source version and CPU capability."""
    from torch.utils import cpp_extension

    capability = torch.backends.cpu.get_cpu_capability()
    try:
        with _ninja_on_path():
            cpp_extension.load(
                name=f"gaussianwam_cpu_splatting_{capability.lower()}",
                sources=[str(_SOURCE)],
                # -fopenmp: at::parallel_for is inline OpenMP, serial without it; the
                # extension then shares torch's own libgomp (already loaded, same soname).
                extra_cflags=["-O3", "-fopenmp", *_VECTOR_FLAGS.get(capability, [])],
                extra_ldflags=["-fopenmp"],
                is_python_module=False,
                verbose=False,
            )
    except (RuntimeError, OSError) as error:
        raise RuntimeError(
            f"the cpu render backend's C++ kernels ({_SOURCE.name}) did not build: {error}. They need a C++ "
            "compiler and ninja; without them render with the pure-PyTorch backend (render.backend=reference: "
            "--fit.render.backend=reference, in the pass and in the demo)"
        ) from error
    return torch.ops.gaussianwam_splat


class _Project(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, quats, scales, viewmats, intrinsics, width, height, near_plane, eps2d):
        settings = (width, height, near_plane, eps2d)
        means2d, conics, depth = _kernels().project_forward(means, quats, scales, viewmats, intrinsics, *settings)
        ctx.save_for_backward(means, quats, scales, viewmats, intrinsics)
        ctx.settings = settings
        return means2d, conics, depth

    @staticmethod
    def backward(ctx, grad_means2d, grad_conics, grad_depth):
        grad_means, grad_quats, grad_scales = _kernels().project_backward(
            grad_means2d, grad_conics, grad_depth, *ctx.saved_tensors, *ctx.settings
        )
        return grad_means, grad_quats, grad_scales, None, None, None, None, None, None


def project_gaussians_cpu(
    means: Tensor,  # [B, N, 3] world
    quats: Tensor,  # [B, N, 4] (w, x, y, z), normalised inside
    scales: Tensor,  # [B, N, 3]
    viewmats: Tensor,  # [B, V, 3, 4] camera-from-world
    intrinsics: Tensor,  # [B, V, 3, 3]
    width: int,
    height: int,
    near_plane: float,
    eps2d: float,
) -> tuple[Tensor, Tensor, Tensor]:  # means2d [B, V, N, 2], conics [B, V, N, 3], z-depth [B, V, N]
    """``renderer.project_gaussians`` as one kernel: differentiable in means, quats and
    scales (the cameras are constants here; renderer.project_gaussians differentiates them)."""
    if viewmats.requires_grad or intrinsics.requires_grad:
        raise ValueError("project_gaussians_cpu treats the cameras as constants; they must not require grad")
    return _Project.apply(means, quats, scales, viewmats, intrinsics, width, height, float(near_plane), float(eps2d))


class _SparseComposite(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, log_opacity, depth, features, visible, width, height, log_alpha_cut, normalise):
        settings = (width, height, log_alpha_cut, normalise)
        out, *lists = _kernels().composite_forward(means2d, conics, log_opacity, depth, features, visible, *settings)
        ctx.save_for_backward(out, *lists, means2d, conics, log_opacity, depth, features)
        ctx.settings = settings
        channels = features.shape[-1]
        # Three outputs rather than one sliced afterwards: autograd would then build the packed
        # gradient from three zero-filled [B, V, P, C + 2] tensors and add them (6% of a fit).
        return out[..., :channels], out[..., channels], out[..., channels + 1]

    @staticmethod
    def backward(ctx, grad_features_out, grad_depth_out, grad_coverage_out):
        features_grad = ctx.needs_input_grad[4]
        grad_out = torch.cat([grad_features_out, grad_depth_out[..., None], grad_coverage_out[..., None]], dim=-1)
        grads = _kernels().composite_backward(grad_out, *ctx.saved_tensors, *ctx.settings, features_grad)
        grad_means2d, grad_conics, grad_log_opacity, grad_depth, grad_features = grads
        return (
            grad_means2d,
            grad_conics,
            grad_log_opacity,
            grad_depth,
            grad_features if features_grad else None,
            None,
            None,
            None,
            None,
            None,
        )


def composite_sparse(
    means2d: Tensor,  # [B, V, N, 2] pixel coordinates (centres at x + 0.5)
    conics: Tensor,  # [B, V, N, 3] (a, b, c) of the inverse 2D covariance
    log_opacity: Tensor,  # [B, N] log of each footprint's peak
    depth: Tensor,  # [B, V, N] z-depth, the compositing order
    features: Tensor,  # [B, N, C]
    visible: Tensor,  # [B, V, N] bool: what each view draws
    width: int,
    height: int,
    log_alpha_cut: float = -20.0,
    normalise: bool = False,
) -> tuple[Tensor, Tensor, Tensor]:  # sum w f [B, V, P, C], sum w z [B, V, P], coverage [B, V, P]
    """Composite each view's visible Gaussians front to back (by depth, ties by index, as
    a stable sort) on its ``height x width`` pixels (row-major P), evaluating only the
    pairs with ``log alpha > log_alpha_cut``. With ``normalise`` the features and depth
    come divided by max(coverage, 1e-12), as the renderer returns them. Differentiable in
    means2d, conics, log_opacity, depth (through the values it deposits; the order is a
    constant) and features; float32 or float64, CPU."""
    batch, views, num = means2d.shape[:3]
    if means2d.shape != (batch, views, num, 2):
        raise ValueError(f"means2d must be [B, V, N, 2], got {list(means2d.shape)}")
    if visible.shape != (batch, views, num) or visible.dtype != torch.bool:
        raise ValueError(f"visible must be bool [{batch}, {views}, {num}], got {visible.dtype} {list(visible.shape)}")
    if means2d.device.type != "cpu":
        raise ValueError(f"the sparse compositor runs on the CPU, got tensors on {means2d.device}")
    return _SparseComposite.apply(
        means2d, conics, log_opacity, depth, features, visible, width, height, float(log_alpha_cut), bool(normalise)
    )
