"""How well the Gaussian fields fit their teachers: the statistics the pass reports
(``quality.json``) and the demo prints, accumulated batch by batch."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from .pipeline import TeacherResult


def _mean_where(values: torch.Tensor, mask: torch.Tensor) -> float:  # one sample's maps -> mean over mask (0 if empty)
    return values[mask].mean().item() if mask.any() else 0.0


@dataclass
class QualityStats:
    """Sums over the frames seen so far (per-frame means, summed), and the per-cell errors."""

    frames: int = 0
    valid: float = 0.0  # T_valid fraction
    geometry: float = 0.0  # M_geo fraction
    coverage: float = 0.0  # rendered coverage on M_geo
    coverage_off: float = 0.0  # ... and off it
    fit_loss_initial: float = 0.0
    fit_loss_final: float = 0.0
    depth_error: list = field(default_factory=list)
    cosine: list = field(default_factory=list)

    def add(self, result: TeacherResult) -> None:
        obs, rendered, targets = result.observation, result.rendered, result.targets
        n = obs.depth.shape[0]
        self.frames += n
        self.valid += targets.valid.float().mean((1, 2, 3)).sum().item()
        geo = obs.geo_valid
        self.geometry += geo.float().mean((1, 2, 3)).sum().item()
        self.coverage += sum(_mean_where(rendered.alpha[i], geo[i]) for i in range(n))
        self.coverage_off += sum(_mean_where(rendered.alpha[i], ~geo[i]) for i in range(n))
        self.fit_loss_initial += result.history.loss[0].sum().item()
        self.fit_loss_final += result.history.loss[-1].sum().item()
        depth_error, cosine = result.valid_cell_errors()
        self.depth_error.append(depth_error)
        self.cosine.append(cosine)

    @classmethod
    def merged(cls, parts: list[QualityStats]) -> QualityStats:
        """The statistics of all ``parts`` (one per process) as if one process had computed them."""
        sums = {
            name: sum(getattr(p, name) for p in parts)
            for name in (
                "frames",
                "valid",
                "geometry",
                "coverage",
                "coverage_off",
                "fit_loss_initial",
                "fit_loss_final",
            )
        }
        return cls(
            **sums, depth_error=[e for p in parts for e in p.depth_error], cosine=[c for p in parts for c in p.cosine]
        )

    def summary(self) -> dict:
        errors = torch.cat(self.depth_error) if self.depth_error else torch.zeros(0)
        cosine = torch.cat(self.cosine) if self.cosine else torch.zeros(0)
        frames = max(self.frames, 1)
        return {
            "frames": self.frames,
            "fit_loss_initial": self.fit_loss_initial / frames,
            "fit_loss_final": self.fit_loss_final / frames,
            "geometry_fraction": self.geometry / frames,
            "valid_fraction": self.valid / frames,
            "coverage_on_geometry": self.coverage / frames,
            "coverage_off_geometry": self.coverage_off / frames,
            "depth_rel_error_median": errors.median().item() if errors.numel() else None,
            "depth_rel_error_mean": errors.mean().item() if errors.numel() else None,
            "semantic_cosine_mean": cosine.mean().item() if cosine.numel() else None,
            "semantic_cosine_std": cosine.std().item() if cosine.numel() > 1 else None,
        }
