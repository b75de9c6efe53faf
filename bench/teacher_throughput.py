"""Gaussian teacher fits per second, each render backend in turn, on the CPU or a GPU.

Fits batches of 2-view samples (14 x 14 grid per view, 64-D features, 50 Adam
steps: the paper's setting) rendered from the MuJoCo tabletop with different
object placements, with each backend (on the CPU: the dense renderer, every
Gaussian-pixel pair, and the sparse one, only the pairs a footprint reaches; on
CUDA: dense and gsplat's rasterizer), eager and with ``--compile`` also
compiled, and prints samples per second of each, its ratio to the first backend
and the mean final fit loss. The backends alternate batch by batch, so machine
noise hits them alike.

    python bench/teacher_throughput.py --batch_size=16 --batches=3 [--compile]
    python bench/teacher_throughput.py --batches=0 --save_inputs=batch.safetensors   # render once
    python bench/teacher_throughput.py --inputs=batch.safetensors --device=cuda --batch_size=256
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from lerobot_gaussianwam.gaussian_field.config import FitConfig
from lerobot_gaussianwam.gaussian_field.fitting import GridObservation
from lerobot_gaussianwam.gaussian_field.pipeline import GaussianTeacher

DEFAULT_BACKENDS = {"cpu": ["reference", "cpu"], "cuda": ["reference", "gsplat"]}


def rendered_batch(batch_size: int, image_size: int) -> dict[str, torch.Tensor]:
    """Teacher inputs of ``batch_size`` tabletop scenes (MuJoCo, imported only here)."""
    from lerobot_gaussianwam.sim.mujoco_cameras import CameraRenderer
    from lerobot_gaussianwam.sim.tabletop import CAMERAS, make_tabletop
    from lerobot_gaussianwam.teachers.sim import sim_teacher_inputs

    samples = []
    for seed in range(batch_size):
        model, data = make_tabletop(seed)
        with CameraRenderer(model, image_size, image_size) as renderer:
            samples.append(sim_teacher_inputs(renderer.render(data, CAMERAS), seed=0))
    return {key: torch.cat([s[key] for s in samples]) for key in samples[0]}


def saved_batch(path: Path, batch_size: int) -> GridObservation:
    """A batch written by --save_inputs, its samples repeated in turn up to ``batch_size``."""
    saved = load_file(path)
    count = saved["depth"].shape[0]
    if batch_size > count:
        print(f"{count} distinct samples of {path} repeated to a batch of {batch_size}")
    picks = torch.arange(batch_size) % count
    return GridObservation(**{field.name: saved[field.name][picks] for field in dataclasses.fields(GridObservation)})


def on_device(obs: GridObservation, device: torch.device) -> GridObservation:
    return GridObservation(**{name: getattr(obs, name).to(device) for name in vars(obs)})


def fit_seconds(teacher: GaussianTeacher, obs, batches: int, backends: list[str]) -> tuple[dict, dict]:
    """Seconds per fitted batch of each backend, the backends taking turns, and the mean final losses."""
    times: dict[str, list[float]] = {backend: [] for backend in backends}
    losses: dict[str, list[float]] = {backend: [] for backend in backends}
    for _ in range(batches):
        for backend in backends:
            teacher.config.render.backend = backend
            start = time.perf_counter()
            result = teacher.fit(obs)
            final_loss = result.history.loss[-1].mean().item()  # waits for the device
            times[backend].append(time.perf_counter() - start)
            losses[backend].append(final_loss)
    return times, losses


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch_size", type=int, default=16)
    parser.add_argument(
        "--batches",
        type=int,
        default=3,
        help="timed batches a backend (after one warm-up batch each; 0: none, with --save_inputs)",
    )
    parser.add_argument("--image_size", type=int, default=224)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument(
        "--compile",
        action="store_true",
        help="also time each with --fit.compile (the loss; dense: also the projection)",
    )
    parser.add_argument("--device", default="cpu", help="where the fit runs: cpu or cuda")
    parser.add_argument(
        "--backends",
        help="comma-separated render backends, the first the reference of the ratios "
        "(default: dense,sparse on the CPU, dense,gsplat on CUDA)",
    )
    parser.add_argument(
        "--inputs", type=Path, help="fit this batch (written by --save_inputs) instead of rendering the tabletop"
    )
    parser.add_argument(
        "--save_inputs", type=Path, help="write the batch, on the teacher grid, here (safetensors) before timing"
    )
    args = parser.parse_args()

    device = torch.device(args.device)
    backends = args.backends.split(",") if args.backends else DEFAULT_BACKENDS[device.type]
    config = FitConfig()
    config.optim.steps = args.steps
    teacher = GaussianTeacher(config)
    if args.inputs:
        obs = saved_batch(args.inputs, args.batch_size)
    else:
        obs = teacher.prepare(**rendered_batch(args.batch_size, args.image_size))
    if args.save_inputs:
        save_file({name: getattr(obs, name).contiguous() for name in vars(obs)}, args.save_inputs)
    obs = on_device(obs, device)
    card = torch.cuda.get_device_name(device) if device.type == "cuda" else f"{torch.get_num_threads()} CPU threads"
    print(f"torch {torch.__version__}, {card}")
    print(
        f"batch {args.batch_size} samples x {obs.depth.shape[1]} views, grid {config.grid_size}, "
        f"{config.feature_dim}-D features, {args.steps} steps, "
        f"{obs.geo_valid.sum(dim=(1, 2, 3)).float().mean():.0f} Gaussians per sample on average"
    )
    if args.batches == 0:
        return
    for compiled in [False, True] if args.compile else [False]:
        config.compile = compiled
        mode = "compiled" if compiled else "eager"
        for backend in backends:
            teacher.config.render.backend = backend
            start = time.perf_counter()
            teacher.fit(obs).history.loss.sum().item()  # warm-up (compilation, kernel builds)
            print(f"{mode} {backend} warm-up batch: {time.perf_counter() - start:.1f} s")
        times, losses = fit_seconds(teacher, obs, args.batches, backends)
        rates = {}
        for backend in backends:
            median = sorted(times[backend])[len(times[backend]) // 2]
            rates[backend] = args.batch_size / median
            print(
                f"{mode} {backend}: median {median:.3f} s a batch, best {min(times[backend]):.3f} over "
                f"{args.batches} batches, {rates[backend]:.2f} samples/s, final fit loss {losses[backend][-1]:.4f}"
            )
        for backend in backends[1:]:
            print(f"{mode} {backend} / {backends[0]} samples/s: {rates[backend] / rates[backends[0]]:.2f}")


if __name__ == "__main__":
    main()
