"""What the overhead benchmarks share: a training step as lerobot-train takes it, and
runs timed in turn so that the machine's noise hits them alike."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

from synthetic_cache import join_targets

from lerobot_gaussianwam.distillation.processor import GaussianTargetsStep


def train_step(policy, optimizer, batch: dict, targets: GaussianTargetsStep | None = None) -> None:
    """One step as lerobot-train takes it; with a targets step, the batch's targets are joined first."""
    if targets is not None:
        batch = join_targets(targets, batch)
    loss, _ = policy.forward(batch)
    loss.backward()
    optimizer.step()
    optimizer.zero_grad(set_to_none=True)


def interleaved_medians(runs: dict[str, Callable[[], object]], repeats: int, warm_up: bool = True) -> dict[str, float]:
    """The median seconds of each run over ``repeats`` turns; with ``warm_up`` each is called
    once first, untimed (a run's first step builds what the later ones reuse)."""
    if warm_up:
        for run in runs.values():
            run()
    seconds: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(repeats):
        for name, run in runs.items():
            start = time.perf_counter()
            run()
            seconds[name].append(time.perf_counter() - start)
    return {name: statistics.median(values) for name, values in seconds.items()}
