"""The whole per-sample teacher: grid resampling, M_geo, initialisation, fitting, targets."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..image_frame import CAMERA, ImageFrame
from .cameras import check_cameras, geometry_valid_mask, refuse_unless, resize_features_to_grid, resize_to_grid
from .config import FitConfig
from .fitting import FitHistory, GridObservation, fit_gaussian_field, render_field
from .gaussians import GaussianField, init_gaussian_field
from .renderer import RenderOutput
from .layout import TokenLayout
from .targets import TargetMaps, targets_from_render, targets_from_teacher_maps


@dataclass
class TeacherResult:
    observation: GridObservation  # the fitted inputs on the teacher grid
    field: GaussianField  # the fitted field
    history: FitHistory
    rendered: RenderOutput  # the fitted field rendered into every view
    targets: TargetMaps  # per view, on the teacher grid

    def valid_cell_errors(self) -> tuple[Tensor, Tensor]:  # each [number of T_valid cells]
        """Relative depth error of the rendering against the teacher, and cosine of the
        rendered features with the teacher's, on the cells of T_valid."""
        obs, rendered, valid = self.observation, self.rendered, self.targets.valid
        depth_error = (rendered.depth - obs.depth).abs() / obs.depth
        cosine = torch.nn.functional.cosine_similarity(rendered.features, obs.features, dim=-1)
        return depth_error[valid], cosine[valid]

    def token_targets(
        self, layout: TokenLayout, fit_frame: ImageFrame = CAMERA, image_frame: ImageFrame = CAMERA
    ) -> tuple[TargetMaps, TargetMaps]:
        """On the layout's token grid, in the frame of the images the policy sees: the
        Gaussian targets, and the teachers' own maps (the direct 2D baseline's targets).
        The fit ran on maps in ``fit_frame``; each view goes to ``image_frame`` first."""
        obs = self.observation
        direct = targets_from_teacher_maps(obs.features, obs.depth, obs.geo_valid)
        return (
            layout.compose(self.targets.converted(fit_frame, image_frame)),
            layout.compose(direct.converted(fit_frame, image_frame)),
        )


class GaussianTeacher:
    """Builds, fits and renders one Gaussian field per sample, a batch at a time."""

    def __init__(self, config: FitConfig | None = None) -> None:
        self.config = config or FitConfig()

    def prepare(
        self,
        depth: Tensor,  # [B, V, H, W] z-depth; NaN, inf, 0 mark missing geometry (negative is refused)
        confidence: Tensor,  # [B, V, H, W]
        intrinsics: Tensor,  # [B, V, 3, 3] of the H x W depth map
        extrinsics: Tensor,  # [B, V, 3, 4] OpenCV camera-from-world
        features: Tensor,  # [B, V, C, Hf, Wf] semantic feature maps, C = config.feature_dim
    ) -> GridObservation:
        """Check the inputs and resample them onto the teacher grid."""
        config = self.config
        if depth.ndim != 4:
            raise ValueError(f"depth must be [B, V, H, W], got {list(depth.shape)}")
        if intrinsics.shape[:2] != depth.shape[:2] or extrinsics.shape[:2] != depth.shape[:2]:
            raise ValueError(
                f"cameras {list(intrinsics.shape)} / {list(extrinsics.shape)} do not match depth {list(depth.shape)}"
            )
        check_cameras(intrinsics, extrinsics)
        finite = torch.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=-1.0)
        refuse_unless((finite >= 0).flatten(2).all(-1), "depth has negative values (missing geometry is NaN, inf or 0)")
        if features.ndim != 5 or features.shape[:2] != depth.shape[:2]:
            raise ValueError(
                f"features must be [B, V, C, H, W] with B, V of depth {list(depth.shape[:2])}, got {list(features.shape)}"
            )
        if features.shape[2] != config.feature_dim:
            raise ValueError(
                f"features have {features.shape[2]} channels, the teacher expects feature_dim={config.feature_dim}"
            )
        refuse_unless(torch.isfinite(features).flatten(2).all(-1), "semantic features contain NaN or inf")
        depth, confidence, intrinsics = depth.float(), confidence.float(), intrinsics.float()
        depth_grid, conf_grid, intrinsics_grid = resize_to_grid(depth, confidence, intrinsics, config.grid_size)
        return GridObservation(
            depth=depth_grid,
            geo_valid=geometry_valid_mask(depth_grid, conf_grid, config.geometry),
            intrinsics=intrinsics_grid,
            extrinsics=extrinsics[..., :3, :].float(),
            features=resize_features_to_grid(features.float(), config.grid_size),
        )

    def fit(self, obs: GridObservation) -> TeacherResult:
        field, footprint = init_gaussian_field(
            obs.depth, obs.geo_valid, obs.intrinsics, obs.extrinsics, obs.features, self.config
        )
        fitted, history = fit_gaussian_field(field, footprint, obs, self.config)
        with torch.no_grad():
            rendered = render_field(fitted, obs, self.config)
        targets = targets_from_render(rendered, obs.geo_valid, self.config.tau_alpha)
        return TeacherResult(obs, fitted, history, rendered, targets)

    def __call__(self, depth, confidence, intrinsics, extrinsics, features) -> TeacherResult:
        return self.fit(self.prepare(depth, confidence, intrinsics, extrinsics, features))
