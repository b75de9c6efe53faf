"""L_G under data parallelism (``accelerate launch`` / ``torchrun lerobot-train``).

DDP averages the processes' gradients. The base's loss is a mean over samples, so that
average is the gradient of the global batch's loss. L_G's terms are means over the
*valid cells* of the batch, and processes hold different numbers of them. A mean over
each process's own cells, averaged, would weight a cell on a sparse process more than
one on a dense process. So each process divides its sum by the global count instead
and multiplies by the number of processes. DDP's average of those shares is then the
gradient of the masked mean over the whole global batch, the value one process at the
global batch size computes. The global count costs one small all-reduce per step.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch import distributed


def data_parallel_size() -> int:
    """The processes of the default process group; 1 outside a distributed run."""
    if not (distributed.is_available() and distributed.is_initialized()):
        return 1
    return distributed.get_world_size()


def summed_over_processes(values: Tensor) -> Tensor:  # [N] -> [N], detached
    """``values`` summed over every process of the default group (each process must call
    this, as it does in a training step); the values themselves outside a distributed run."""
    values = values.detach()
    if data_parallel_size() == 1:
        return values
    summed = values.clone()
    distributed.all_reduce(summed, op=distributed.ReduceOp.SUM)
    return summed


def global_masked_means(
    sums: dict[str, Tensor], count: Tensor, cells: int
) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
    """Masked means over the global batch from this process's ``sums`` over its valid cells,
    its valid ``count`` and its number of ``cells``.

    Returns the terms to train on (this process's sums over the global count, times the
    number of processes: differentiable, and what DDP's gradient average needs) and the
    global batch's values to report (the same on every process), with
    ``gaussian_valid_fraction``."""
    names = list(sums)
    local = torch.stack([count.float(), count.new_tensor(float(cells)), *(sums[name].float() for name in names)])
    totals = summed_over_processes(local)
    global_count = totals[0].clamp(min=1.0)
    processes = data_parallel_size()
    trained = {name: sums[name] * processes / global_count for name in names}
    reported = {name: totals[2 + i] / global_count for i, name in enumerate(names)}
    reported["gaussian_valid_fraction"] = totals[0] / totals[1].clamp(min=1.0)
    return trained, reported
