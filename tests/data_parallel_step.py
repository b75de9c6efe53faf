"""One training step of each tiny G policy, with every distillation term and with each one
switched off, on the global batch of ``GLOBAL_BATCH`` samples: alone (``python
data_parallel_step.py OUT``) or split over the processes of ``torchrun`` (gloo on the
CPU). The policy is wrapped by an ``Accelerator`` built as lerobot-train builds it
(``cpu=True``, DDP with ``find_unused_parameters=True``), so the gradients written to OUT
(by the first process) are the ones DDP reduced.

The bases draw their noise, timesteps and augmentation per call, not per sample, so one
seed gives a sample different draws on two processes than in one batch. ``global_draws``
makes every process draw for the whole global batch (they share the seed, so the same
numbers) and keep its own rows: a sample then gets the same draws wherever it is trained.
"""

from __future__ import annotations

import contextlib
import sys
from unittest import mock

import torch
from accelerate import Accelerator
from accelerate.utils import DistributedDataParallelKwargs

GLOBAL_BATCH = 4
ABLATIONS = {
    "all terms": {},
    "no semantic": {"use_semantic_loss": False},
    "no depth": {"use_depth_loss": False},
    "no alpha": {"use_alpha_loss": False},
}


def rows(batch: dict, start: int, stop: int) -> dict:
    return {key: value[start:stop] for key, value in batch.items()}


def joined(*batches: dict) -> dict:
    return {
        key: torch.cat([b[key] for b in batches])
        if torch.is_tensor(batches[0][key])
        else sum((list(b[key]) for b in batches), [])
        for key in batches[0]
    }


def fastwam():
    from test_gaussianwam_fastwam import tiny_config, training_batch

    from lerobot_gaussianwam.policies.gaussianwam_fastwam.modeling_gaussianwam_fastwam import GaussianWamFastWamPolicy

    # The halves differ in how many cells are valid: their masked means must not be averaged.
    return GaussianWamFastWamPolicy(tiny_config()), joined(training_batch(0.9, seed=0), training_batch(0.2, seed=1))


def cosmos():
    from test_gaussianwam_cosmos import batch_with_targets, tiny_config

    from lerobot_gaussianwam.policies.gaussianwam_cosmos.modeling_gaussianwam_cosmos import GaussianWamCosmosPolicy

    return GaussianWamCosmosPolicy(tiny_config()), joined(
        batch_with_targets(0.9, seed=0), batch_with_targets(0.2, seed=1)
    )


@contextlib.contextmanager
def global_draws(rank: int, processes: int, local_batch: int):
    """torch.rand / randn / randn_like / randint calls whose first dimension is the local
    batch draw for the global batch and return this process's rows (a harness for
    comparing runs, not something training needs)."""
    rand, randn, randint = torch.rand, torch.randn, torch.randint

    def widened(draw, size, *args, **kwargs):
        size = tuple(size)
        if not size or size[0] != local_batch:
            return draw(size, *args, **kwargs)
        whole = draw((local_batch * processes, *size[1:]), *args, **kwargs)
        return whole[rank * local_batch : (rank + 1) * local_batch].clone()

    def sizes(args):  # rand(2, 3) or rand((2, 3))
        return args[0] if len(args) == 1 and not isinstance(args[0], int) else args

    def patched_randint(*args, **kwargs):
        *bounds, size = args
        return widened(lambda s, **kw: randint(*bounds, s, **kw), size, **kwargs)

    def patched_randn_like(like, dtype=None, device=None, **_):
        return widened(randn, like.shape, dtype=dtype or like.dtype, device=device or like.device)

    with (
        mock.patch.object(torch, "rand", lambda *a, **kw: widened(rand, sizes(a), **kw)),
        mock.patch.object(torch, "randn", lambda *a, **kw: widened(randn, sizes(a), **kw)),
        mock.patch.object(torch, "randint", patched_randint),
        mock.patch.object(torch, "randn_like", patched_randn_like),
    ):
        yield


def one_step(accelerator: Accelerator, make) -> dict[str, dict]:
    rank, processes = accelerator.process_index, accelerator.num_processes
    local_batch = GLOBAL_BATCH // processes
    torch.manual_seed(0)
    policy, batch = make()
    policy.train()
    wrapped = accelerator.prepare(policy)
    batch = rows(batch, rank * local_batch, (rank + 1) * local_batch)
    results = {}
    for name, switches in ABLATIONS.items():
        for field, value in {
            "use_semantic_loss": True,
            "use_depth_loss": True,
            "use_alpha_loss": True,
            **switches,
        }.items():
            setattr(policy.config, field, value)
        torch.manual_seed(1)
        with global_draws(rank, processes, local_batch), accelerator.autocast():
            loss, metrics = wrapped(batch)
        accelerator.backward(loss)
        results[name] = {
            "loss": accelerator.reduce(loss.detach(), reduction="mean").item(),  # as lerobot-train logs it
            "metrics": metrics,
            "grads": {
                key: None if p.grad is None else p.grad.clone()
                for key, p in policy.named_parameters()
                if p.requires_grad
            },
        }
        policy.zero_grad(set_to_none=True)
    return results


def main(output: str) -> None:
    torch.set_num_threads(1)
    accelerator = Accelerator(cpu=True, kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=True)])
    results = {
        "processes": accelerator.num_processes,
        "fastwam": one_step(accelerator, fastwam),
        "cosmos": one_step(accelerator, cosmos),
    }
    if accelerator.is_main_process:
        torch.save(results, output)
    accelerator.end_training()


if __name__ == "__main__":
    main(sys.argv[1])
