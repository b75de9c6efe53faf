"""Footprint-sparse compositing on the CPU: only the Gaussian-pixel pairs that matter.

The same front-to-back blending as ``compositing.composite``, but each view
first lists, for every pixel, the Gaussians whose footprint reaches it
(``log alpha > log_alpha_cut``; the box of that ellipse, then the exact test)
and composites only those, forward and backward, in a C++ kernel
(``sparse_compositing.cpp``, built with torch's extension builder at first use,
~15 s, then cached by torch under ``$TORCH_EXTENSIONS_DIR``). Lists are rebuilt
on every call, so they follow the Gaussians as the fit moves them.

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

_SOURCE = Path(__file__).with_name("sparse_compositing.cpp")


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


# Vector instructions for the kernel, by what torch's own kernels use on this CPU
# (each set is a separate build, so a shared extension cache serves mixed machines).
_VECTOR_FLAGS = {
    "AVX512": ["-mavx512f", "-mavx512vl", "-mavx512dq", "-mavx512bw", "-mavx2", "-mfma"],
    "AVX2": ["-mavx2", "-mfma"],
}


@functools.cache
def _kernels():
    """The compiled ops (torch.ops.gaussianwam_sparse), built once per source version and CPU capability."""
    from torch.utils import cpp_extension

    capability = torch.backends.cpu.get_cpu_capability()
    try:
        with _ninja_on_path():
            cpp_extension.load(
                name=f"gaussianwam_sparse_compositing_{capability.lower()}",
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
            f"the sparse renderer's C++ kernel ({_SOURCE.name}) did not build: {error}. It needs a C++ compiler "
            "and ninja; without them render with the dense backend (--teacher.render.backend=dense)"
        ) from error
    return torch.ops.gaussianwam_sparse


class _SparseComposite(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, log_opacity, depth, features, order, width, height, log_alpha_cut):
        out, *lists = _kernels().composite_forward(
            means2d, conics, log_opacity, depth, features, order, width, height, log_alpha_cut
        )
        ctx.save_for_backward(out, *lists, means2d, conics, log_opacity, depth, features, order)
        ctx.settings = (width, height, log_alpha_cut)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        features_grad = ctx.needs_input_grad[4]
        grads = _kernels().composite_backward(grad_out, *ctx.saved_tensors, *ctx.settings, features_grad)
        grad_means2d, grad_conics, grad_log_opacity, grad_depth, grad_features = grads
        return (grad_means2d, grad_conics, grad_log_opacity, grad_depth,
                grad_features if features_grad else None, None, None, None, None)


def composite_sparse(
    means2d: Tensor,  # [B, V, N, 2] pixel coordinates relative to the image centre, front to back per view
    conics: Tensor,  # [B, V, N, 3] (a, b, c) of the inverse 2D covariance
    log_opacity: Tensor,  # [B, V, N] log of each footprint's peak; <= log_alpha_cut renders nothing
    depth: Tensor,  # [B, V, N]
    features: Tensor,  # [B, M, C] in the samples' own (unsorted) order, M >= N
    order: Tensor,  # [B, V, N] int64: index into features of each sorted entry
    width: int,
    height: int,
    log_alpha_cut: float = -20.0,
) -> tuple[Tensor, Tensor, Tensor]:  # sum w f [B, V, P, C], sum w z [B, V, P], coverage [B, V, P]
    """Composite each view's Gaussians, already sorted front to back, on its
    ``height x width`` pixels (row-major P), evaluating only the pairs with
    ``log alpha > log_alpha_cut``. Differentiable in means2d, conics,
    log_opacity, depth and features; float32 or float64, CPU."""
    batch, views, num = means2d.shape[:3]
    if means2d.shape != (batch, views, num, 2):
        raise ValueError(f"means2d must be [B, V, N, 2], got {list(means2d.shape)}")
    if features.ndim != 3 or features.shape[0] != batch:
        raise ValueError(f"features must be [{batch}, M, C], got {list(features.shape)}")
    if order.shape != (batch, views, num):
        raise ValueError(f"order must be [{batch}, {views}, {num}], got {list(order.shape)}")
    if means2d.device.type != "cpu":
        raise ValueError(f"the sparse compositor runs on the CPU, got tensors on {means2d.device}")
    out = _SparseComposite.apply(means2d, conics, log_opacity, depth, features, order, width, height, float(log_alpha_cut))
    channels = features.shape[-1]
    return out[..., :channels], out[..., channels], out[..., channels + 1]
