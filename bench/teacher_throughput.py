"""Gaussian teacher fits per second on this CPU.

Fits batches of 2-view samples (14 x 14 grid per view, 64-D features, 50 Adam
steps: the paper's setting) rendered from the MuJoCo tabletop with different
object placements, and prints samples per second as its last line.

    python bench/teacher_throughput.py --batch_size=16 --batches=3
"""

from __future__ import annotations

import argparse
import time

import torch

from lerobot_gaussianwam.sim.mujoco_cameras import CameraRenderer
from lerobot_gaussianwam.sim.tabletop import CAMERAS, make_tabletop
from lerobot_gaussianwam.gaussian_field.config import TeacherConfig
from lerobot_gaussianwam.gaussian_field.pipeline import GaussianTeacher
from lerobot_gaussianwam.teachers.sim import sim_teacher_inputs


def rendered_batch(batch_size: int, image_size: int) -> dict[str, torch.Tensor]:
    samples = []
    for seed in range(batch_size):
        model, data = make_tabletop(seed)
        with CameraRenderer(model, image_size, image_size) as renderer:
            samples.append(sim_teacher_inputs(renderer.render(data, CAMERAS), seed=0))
    return {key: torch.cat([s[key] for s in samples]) for key in samples[0]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch_size", type=int, default=16)
    parser.add_argument("--batches", type=int, default=3, help="timed batches (after one warm-up batch)")
    parser.add_argument("--image_size", type=int, default=224)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--compile", action="store_true", help="torch.compile the projection and the fitting loss")
    args = parser.parse_args()

    config = TeacherConfig()
    config.optim.steps = args.steps
    config.compile = args.compile
    teacher = GaussianTeacher(config)
    inputs = rendered_batch(args.batch_size, args.image_size)
    obs = teacher.prepare(**inputs)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(f"batch {args.batch_size} samples x {len(CAMERAS)} views, grid {config.grid_size}, "
          f"{config.feature_dim}-D features, {args.steps} steps, "
          f"{obs.geo_valid.sum(dim=(1, 2, 3)).float().mean():.0f} Gaussians per sample on average, "
          f"{'compiled' if args.compile else 'eager'}")
    start = time.perf_counter()
    teacher.fit(obs)  # warm-up (and compilation)
    print(f"warm-up batch: {time.perf_counter() - start:.1f} s")
    times = []
    for _ in range(args.batches):
        start = time.perf_counter()
        teacher.fit(obs)
        times.append(time.perf_counter() - start)
    best, median = min(times), sorted(times)[len(times) // 2]
    print(f"seconds per batch: median {median:.3f}, best {best:.3f} over {args.batches} batches")
    print(f"samples/s: {args.batch_size / median:.2f}")


if __name__ == "__main__":
    main()
