"""Gaussian teacher fits per second on this CPU, dense and sparse compositing.

Fits batches of 2-view samples (14 x 14 grid per view, 64-D features, 50 Adam
steps: the paper's setting) rendered from the MuJoCo tabletop with different
object placements, with the dense renderer (every Gaussian-pixel pair) and the
sparse one (only the pairs a footprint reaches), eager and with ``--compile``
also compiled, and prints samples per second of each and the sparse / dense
ratio. The backends alternate batch by batch, so machine noise hits both alike.

    python bench/teacher_throughput.py --batch_size=16 --batches=3 [--compile]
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


def fit_seconds(teacher: GaussianTeacher, obs, batches: int, backends: list[str]) -> dict[str, list[float]]:
    """Seconds per fitted batch of each backend, the backends taking turns."""
    times: dict[str, list[float]] = {backend: [] for backend in backends}
    for _ in range(batches):
        for backend in backends:
            teacher.config.render.backend = backend
            start = time.perf_counter()
            teacher.fit(obs)
            times[backend].append(time.perf_counter() - start)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch_size", type=int, default=16)
    parser.add_argument("--batches", type=int, default=3, help="timed batches a backend (after one warm-up batch each)")
    parser.add_argument("--image_size", type=int, default=224)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--compile", action="store_true", help="also time both with --teacher.compile (the loss; dense: also the projection)")
    args = parser.parse_args()

    config = TeacherConfig()
    config.optim.steps = args.steps
    teacher = GaussianTeacher(config)
    inputs = rendered_batch(args.batch_size, args.image_size)
    obs = teacher.prepare(**inputs)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(f"batch {args.batch_size} samples x {len(CAMERAS)} views, grid {config.grid_size}, "
          f"{config.feature_dim}-D features, {args.steps} steps, "
          f"{obs.geo_valid.sum(dim=(1, 2, 3)).float().mean():.0f} Gaussians per sample on average")
    backends = ["dense", "sparse"]
    for compiled in [False, True] if args.compile else [False]:
        config.compile = compiled
        mode = "compiled" if compiled else "eager"
        for backend in backends:
            teacher.config.render.backend = backend
            start = time.perf_counter()
            teacher.fit(obs)  # warm-up (compilation, the sparse kernel's first build)
            print(f"{mode} {backend} warm-up batch: {time.perf_counter() - start:.1f} s")
        times = fit_seconds(teacher, obs, args.batches, backends)
        rates = {}
        for backend in backends:
            median = sorted(times[backend])[len(times[backend]) // 2]
            rates[backend] = args.batch_size / median
            print(f"{mode} {backend}: median {median:.3f} s a batch, best {min(times[backend]):.3f} over "
                  f"{args.batches} batches, {rates[backend]:.2f} samples/s")
        print(f"{mode} sparse / dense samples/s: {rates['sparse'] / rates['dense']:.2f}")


if __name__ == "__main__":
    main()
