"""How sparse the teacher's compositing is, and what a footprint-sparse renderer could save.

Fits a batch of rendered 2-view tabletop samples as bench/teacher_throughput.py does
(14 x 14 grid, 64-D features, 50 steps, eager, the reference backend) and measures, on the
renderer's own inputs at every 10th step:

- the Gaussian-pixel pairs whose footprint alpha exceeds exp(--log_alpha_cut): with the
  default cut (-20) dropping all the others moves any pixel's coverage, depth or feature
  sums by less than N * e^-20 (< 1e-5 for N <= 392), the accuracy a sparse path must keep;
- how many pairs batched tensor code evaluates when every list is padded to the longest
  one: one list per pixel, per 2 x 2-pixel tile and per 7 x 7-pixel tile;
- the share of a fitting step spent compositing (its forward and backward, timed on the
  step's own inputs, against the whole step).

The last lines are Amdahl's bounds on the whole fit's speed-up from a sparse
compositor that evaluated only those pairs (ragged, or padded per pixel or tile)
and cost nothing else.

    python bench/footprint_sparsity.py --batch_size=16
"""

from __future__ import annotations

import argparse
import time

import torch

from teacher_throughput import rendered_batch

from lerobot_gaussianwam.gaussian_field import renderer
from lerobot_gaussianwam.gaussian_field.compositing import composite
from lerobot_gaussianwam.gaussian_field.config import FitConfig
from lerobot_gaussianwam.gaussian_field.pipeline import GaussianTeacher

TILES = {"pixel": 1, "2x2 tile": 2, "7x7 tile": 7}


def padded_fractions(log_alpha: torch.Tensor, cut: float, grid: int) -> dict[str, tuple[float, float]]:
    """(mean, longest) list length over N, per pixel and per tile, of the pairs above ``cut``."""
    batch, views, _, num = log_alpha.shape  # [B, V, P, N]
    kept = (log_alpha > cut).reshape(batch, views, grid, grid, num)
    fractions = {"pairs": (kept.float().mean().item(), kept.float().mean().item())}
    for name, size in TILES.items():
        tiles = grid // size
        touched = kept.reshape(batch, views, tiles, size, tiles, size, num).any(3).any(4)  # [B, V, Ty, Tx, N]
        counts = touched.sum(-1).float()
        fractions[name] = (counts.mean().item() / num, counts.max().item() / num)
    return fractions


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch_size", type=int, default=16)
    parser.add_argument("--log_alpha_cut", type=float, default=-20.0)
    args = parser.parse_args()

    config = FitConfig()
    config.render.backend = "reference"  # the study is of the reference path's pairs and its compositing share
    teacher = GaussianTeacher(config)
    obs = teacher.prepare(**rendered_batch(args.batch_size, 224))
    grid = config.grid_size
    captured: list[tuple] = []
    step_inputs: list[tuple] = []

    def spying_composite(basis, coeffs, features, depth, present=None):
        if len(step_inputs) % 10 == 0:
            captured.append((basis @ coeffs.detach()).detach())
        step_inputs.append((basis, coeffs.detach(), features.detach(), depth.detach(), present, coeffs.requires_grad))
        return composite(basis, coeffs, features, depth, present)

    renderer.composite = spying_composite  # the renderer's module-level name, restored below
    try:
        start = time.perf_counter()
        teacher.fit(obs)
        fit_seconds = time.perf_counter() - start
    finally:
        renderer.composite = composite
    fractions = [padded_fractions(log_alpha, args.log_alpha_cut, grid) for log_alpha in captured]

    # the compositing alone on the inputs of every render of the fit, with its backward where
    # the fit ran one (the renders of the fitted field have none)
    start = time.perf_counter()
    for basis, coeffs, features, depth, present, backward in step_inputs:
        coeffs, depth = coeffs.clone().requires_grad_(backward), depth.clone().requires_grad_(backward)
        with torch.set_grad_enabled(backward):
            out = composite(basis, coeffs, features, depth, present)
        if backward:
            (out[0].sum() + out[1].sum() + out[2].sum()).backward()
    composite_seconds = time.perf_counter() - start
    share = composite_seconds / fit_seconds

    num = captured[0].shape[-1]
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads; batch {args.batch_size} x 2 views, "
        f"{grid} x {grid} pixels a view, up to {num} Gaussians a view, cut log alpha > {args.log_alpha_cut}"
    )
    for step, row in zip(range(0, 10 * len(fractions), 10), fractions):
        cells = ", ".join(
            f"{name} {mean:.2f} (longest {longest:.2f})" for name, (mean, longest) in row.items() if name != "pairs"
        )
        print(f"step {step:2d}: pairs kept {row['pairs'][0]:.3f}; list length / N: {cells}")
    print(
        f"fit of {len(step_inputs)} renders: {fit_seconds:.2f} s; its compositing, forward and backward, "
        f"{composite_seconds:.2f} s: {share:.0%} of the fit"
    )
    kept = max(row["pairs"][0] for row in fractions)
    print(
        f"ragged per-pixel lists (no padding, no gather cost): at most {1.0 / ((1.0 - share) + share * kept):.2f}x "
        "on the whole fit"
    )
    for name in TILES:
        padded = max(row[name][1] for row in fractions)
        bound = 1.0 / ((1.0 - share) + share * padded)
        print(f"padded {name} lists: at most {bound:.2f}x on the whole fit")


if __name__ == "__main__":
    main()
