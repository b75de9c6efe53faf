"""Hyper-parameters of the per-sample Gaussian teacher.

Values marked "paper" come from the GaussianWAM paper; every other default is
this project's choice (the paper gives none) and is marked as such.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from ..config_errors import check_number, reported_config_errors


@dataclass
class GeometryMaskConfig:
    """How the geometry-valid mask M_geo is formed on the teacher grid.

    A cell is valid when its depth is finite and strictly positive and its
    confidence passes the threshold. With ``mode="absolute"`` the threshold is
    ``threshold`` itself; with ``mode="quantile"`` it is the ``quantile`` of the
    view's finite confidences (so that e.g. the 20% least confident cells of
    every view are dropped, whatever the teacher's confidence scale).
    """

    mode: Literal["absolute", "quantile"] = "absolute"
    # Project's choice: the simulator teacher gives confidence 1 on geometry and
    # 0 on background, so any positive threshold below 1 keeps exactly the geometry.
    threshold: float = 0.5
    quantile: float = 0.2
    min_depth: float = 1e-3

    def __post_init__(self) -> None:
        with reported_config_errors():
            if self.mode not in ("absolute", "quantile"):
                raise ValueError(f"geometry.mode must be 'absolute' or 'quantile', got {self.mode!r}")
            check_number("geometry.threshold", self.threshold)
            check_number("geometry.quantile", self.quantile, low=0, high=1)
            check_number("geometry.min_depth", self.min_depth, low=0)


# What render.backend may name: "auto" and the three resolved backends.
RENDER_BACKENDS = ("auto", "reference", "cpu", "gsplat")
BACKEND_ALIASES = {"dense": "reference", "sparse": "cpu"}


def check_backend_name(backend: str) -> None:
    """Refuse a render.backend that is neither a backend, "auto", nor an earlier release's name."""
    if backend not in (*RENDER_BACKENDS, *BACKEND_ALIASES):
        choices = ", ".join(repr(name) for name in RENDER_BACKENDS)
        raise ValueError(f"render.backend must be one of {choices}, got {backend!r}")


@dataclass
class RenderConfig:
    """Settings of the differentiable splatting renderer."""

    # Project's choice, following gsplat: a low-pass filter added to every 2D
    # covariance (pixel^2), so that Gaussians smaller than a cell still cover it.
    eps2d: float = 0.3
    near_plane: float = 0.01
    # Footprints are o * alpha_max * exp(-maha / 2) <= alpha_max < 1, which keeps
    # every 1 - alpha invertible; 0.999 is gsplat's cap (gsplat clamps, this scales).
    alpha_max: float = 0.999
    # A Gaussian whose footprint, cut at this many standard deviations, misses a
    # view entirely is left out of that view (it would add < 4e-6 to any pixel
    # at 5 sigma). 0 renders every Gaussian everywhere.
    cull_sigma: float = 5.0
    # Which kernels project and composite, resolved once by ``renderer.resolve_backend``:
    # "reference" is pure PyTorch on any device (every Gaussian-pixel pair as matmuls);
    # "cpu" is the C++ CPU kernels built at first use (the projection, and compositing of
    # only the pairs whose footprint reaches the pixel); "gsplat" is gsplat's CUDA
    # kernels (CUDA tensors, the optional gsplat package), which skip footprints below
    # 1/255 and stop a pixel once its transmittance falls below 1e-4: close to the
    # reference, not equal. "auto" (project's choice) is "cpu" on the CPU, where it is the
    # faster (bench/teacher_throughput.py), and "reference" elsewhere. "dense" and
    # "sparse", the names of earlier releases, stand for "reference" and "cpu".
    backend: Literal["auto", "reference", "cpu", "gsplat", "dense", "sparse"] = "auto"
    # The cpu backend skips pairs with log(alpha) at or below this: each weighs
    # < 2e-9 at -20, so a pixel under 500 Gaussians loses < 1e-6 of coverage.
    sparse_log_alpha_cut: float = -20.0

    def __post_init__(self) -> None:
        with reported_config_errors():
            check_backend_name(self.backend)
            # Below -80 exp() leaves float32's normal range (the dense path's floor too).
            check_number("render.sparse_log_alpha_cut", self.sparse_log_alpha_cut, low=-80, high=0, high_open=True)
            check_number("render.eps2d", self.eps2d, low=0)
            check_number("render.near_plane", self.near_plane, low=0, low_open=True)
            check_number("render.alpha_max", self.alpha_max, low=0, high=1, low_open=True, high_open=True)
            check_number("render.cull_sigma", self.cull_sigma, low=0)


@dataclass
class FitLossConfig:
    """Weights of L_fit = lambda_s L_sem + lambda_d L_depth + lambda_c L_cov + L_reg.

    The paper gives the form of the objective but not the weights: all of
    these are the project's choice.
    """

    lambda_sem: float = 1.0
    # L_depth is the L1 on depth divided by the sample's mean valid depth, so the
    # weight is independent of the scene's metric scale (VGGT depth is up to scale).
    lambda_depth: float = 1.0
    lambda_cov: float = 0.5
    # L_reg terms: squared log-scale change, squared centre drift in units of the
    # initial footprint, squared feature change (only when features are optimised).
    weight_scale: float = 0.01
    weight_drift: float = 0.01
    weight_feature: float = 0.1

    def __post_init__(self) -> None:
        with reported_config_errors():
            for name in ("lambda_sem", "lambda_depth", "lambda_cov", "weight_scale", "weight_drift", "weight_feature"):
                check_number(f"loss.{name}", getattr(self, name), low=0)


@dataclass
class FitOptimConfig:
    """Adam settings of the per-sample fit (project's choice, except steps)."""

    steps: int = 50  # N_fit (paper)
    lr_center: float = 0.05  # in units of the Gaussian's initial footprint
    lr_rotation: float = 0.02
    lr_scale: float = 0.03  # on log-scales
    lr_opacity: float = 0.05  # on opacity logits
    lr_feature: float = 0.01
    optimize_features: bool = False  # paper: features "optionally refined"

    def __post_init__(self) -> None:
        with reported_config_errors():
            check_number("optim.steps", self.steps, low=0, integer=True)
            for name in ("lr_center", "lr_rotation", "lr_scale", "lr_opacity", "lr_feature"):
                check_number(f"optim.{name}", getattr(self, name), low=0)


@dataclass
class FitConfig:
    """Everything the Gaussian teacher needs, with the paper's values as defaults."""

    grid_size: int = 14  # teacher grid per view (paper)
    feature_dim: int = 64  # projected semantic feature size (paper)
    tau_alpha: float = 1e-4  # T_valid = M_geo and (T_alpha > tau_alpha) (paper)
    # Initial Gaussians (project's choice): sigma = init_scale * cell footprint,
    # flattened along the viewing ray by init_thickness (a disc facing its camera).
    init_scale: float = 0.5
    init_thickness: float = 0.5
    init_opacity: float = 0.9
    geometry: GeometryMaskConfig = field(default_factory=GeometryMaskConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    loss: FitLossConfig = field(default_factory=FitLossConfig)
    optim: FitOptimConfig = field(default_factory=FitOptimConfig)
    # torch.compile the fitting loss and, on the reference backend, the projection
    # and sorting: the same results. It paid (~1.3x) when everything was tensor ops; on
    # the 2-core CPU with the CPU kernels it is no faster than eager
    # (bench/teacher_throughput.py --compile).
    compile: bool = False

    def __post_init__(self) -> None:
        with reported_config_errors():
            check_number("grid_size", self.grid_size, low=1, integer=True)
            check_number("feature_dim", self.feature_dim, low=1, integer=True)
            check_number("init_opacity", self.init_opacity, low=0, high=1, low_open=True, high_open=True)
            check_number("tau_alpha", self.tau_alpha, low=0, high=1, high_open=True)
            check_number("init_scale", self.init_scale, low=0, low_open=True)
            check_number("init_thickness", self.init_thickness, low=0, low_open=True)
