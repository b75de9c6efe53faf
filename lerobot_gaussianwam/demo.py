"""End-to-end teacher demo on a MuJoCo tabletop rendered here, no downloads.

    lerobot-gaussianwam-demo --output_dir=outputs/demo --seed=0 --teacher.optim.steps=50

Renders RGB, depth and segmentation from two cameras, builds the simulator
teacher's inputs (exact depth and cameras, segmentation codes as semantic
features), fits the Gaussian field to both views, composes the targets to
FastWAM's token grid and writes ``teacher.png``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import draccus
import torch

from .report.figures import save_teacher_figure
from .sim.mujoco_cameras import CameraRenderer
from .sim.tabletop import CAMERAS, make_tabletop
from .teacher.config import TeacherConfig
from .policies.gaussianwam_fastwam.configuration_gaussianwam_fastwam import fastwam_layout
from .teacher.pipeline import GaussianTeacher, TeacherResult
from .teachers.sim import sim_teacher_inputs


@dataclass
class DemoConfig:
    output_dir: Path = Path("outputs/demo")
    seed: int = 0  # places the objects on the table
    image_size: int = 224
    teacher: TeacherConfig = field(default_factory=TeacherConfig)


def fit_statistics(result: TeacherResult) -> dict[str, float]:
    obs, rendered, targets = result.observation, result.rendered, result.targets
    geo, valid = obs.geo_valid, targets.valid
    depth_error, cosine = result.valid_cell_errors()
    return {
        "L_fit initial": result.history.loss[0].mean().item(),
        "L_fit final": result.history.loss[-1].mean().item(),
        "M_geo fraction": geo.float().mean().item(),
        "T_valid fraction": valid.float().mean().item(),
        "coverage on M_geo": rendered.alpha[geo].mean().item(),
        "coverage off M_geo": rendered.alpha[~geo].mean().item() if (~geo).any() else 0.0,
        "depth rel. error (median)": depth_error.median().item() if depth_error.numel() else float("nan"),
        "semantic cosine (mean)": cosine.mean().item() if cosine.numel() else float("nan"),
    }


def run_demo(config: DemoConfig) -> Path:
    model, data = make_tabletop(config.seed)
    with CameraRenderer(model, config.image_size, config.image_size) as renderer:
        views = renderer.render(data, CAMERAS)
    inputs = sim_teacher_inputs(views, config.teacher.feature_dim, seed=config.seed)
    teacher = GaussianTeacher(config.teacher)
    start = time.perf_counter()
    result = teacher(**inputs)
    seconds = time.perf_counter() - start
    tokens = fastwam_layout([f"observation.images.{name}" for name in CAMERAS]).compose(result.targets)

    obs = result.observation
    path = save_teacher_figure(
        config.output_dir / "teacher.png",
        views.rgb,
        torch.where(obs.geo_valid, obs.depth, torch.nan)[0],
        result.rendered.depth[0],
        result.rendered.alpha[0],
        result.targets.valid[0],
        result.rendered.features[0],
        view_names=CAMERAS,
        title=f"Gaussian teacher, tabletop seed {config.seed}: "
        f"{int(result.field.num_valid[0])} Gaussians, {config.teacher.optim.steps} fitting steps",
    )
    print(f"fitted {int(result.field.num_valid[0])} Gaussians to {len(CAMERAS)} views in {seconds:.2f} s")
    for name, value in fit_statistics(result).items():
        print(f"  {name:<28} {value:.4f}")
    grid = "x".join(map(str, tokens.valid.shape[1:]))
    print(f"  FastWAM token targets        {grid} (frames x h x w), {tokens.valid.float().mean().item():.2f} valid")
    print(f"wrote {path}")
    return path


def main() -> None:
    run_demo(draccus.parse(DemoConfig))


if __name__ == "__main__":
    main()
