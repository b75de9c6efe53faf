"""Which shards of the preprocessing pass a process computes.

The pass splits a dataset's shards round-robin over processes. The split comes from
the distributed world the launcher set up (``torchrun``, or ``accelerate launch`` on
GPUs, which starts its processes through torchrun's machinery): every process joins a
``torch.distributed`` group (gloo, since only small Python objects travel: no tensor
of the pass is communicated), takes the shards of its rank, and at the end the ranks
send their quality statistics to rank 0, which writes the report of the whole pass.
Without a launcher, ``--num_shards=N --shard_index=i`` split it by hand (e.g. a SLURM
array: ``--num_shards=$SLURM_ARRAY_TASK_COUNT --shard_index=$SLURM_ARRAY_TASK_ID``),
each process then reporting only on its own share.

``accelerate launch --cpu`` runs a single process (its CPU path is the single-process
launcher); on CPUs use ``torchrun --standalone --nproc_per_node=N``.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import timedelta

import torch.distributed as dist

from .config_errors import ConfigError

# Ranks meet twice: at the start and when the last shard is written. Shards are
# small (seconds each), so the wait at the end is short; the generous limit only
# bounds how long the others wait for a rank that died.
MEETING_TIMEOUT = timedelta(hours=2)


@dataclass(frozen=True)
class Share:
    count: int  # how many processes split the shards
    index: int  # which of them this one is
    distributed: bool  # joined a torch.distributed group (its rank 0 reports for all)

    def shards(self, num_shards: int) -> list[int]:
        """This process's shards of ``num_shards``: every ``count``-th, from ``index``."""
        return list(range(self.index, num_shards, self.count))

    @property
    def reports(self) -> bool:
        """Whether this process writes the pass's report and prints its summary."""
        return self.index == 0 or not self.distributed


def launched_world_size() -> int:
    """How many processes the launcher started (``WORLD_SIZE``; 1 without a launcher)."""
    return int(os.environ.get("WORLD_SIZE", "1"))


def process_device(device: str) -> str:
    """The device of this process: a bare ``cuda`` under a launcher is the process's own
    GPU (``LOCAL_RANK``), so that N processes on one machine use N GPUs, not one."""
    if device == "cuda" and launched_world_size() > 1:
        return f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"
    return device


@contextmanager
def process_share(num_shards: int = 1, shard_index: int = 0) -> Iterator[Share]:
    """This process's share: from the launcher's distributed world when there is one
    (joining it for the pass if nobody has yet, and leaving it after), else from
    ``--num_shards`` / ``--shard_index``."""
    if not (dist.is_available() and (dist.is_initialized() or launched_world_size() > 1)):
        if num_shards < 1 or not 0 <= shard_index < num_shards:
            raise ConfigError(
                f"--shard_index must be in 0..{num_shards - 1} for --num_shards={num_shards}, got {shard_index}"
            )
        yield Share(num_shards, shard_index, distributed=False)
        return
    if (num_shards, shard_index) != (1, 0):
        raise ConfigError(
            f"--num_shards/--shard_index split the pass by hand, but a launcher started "
            f"{launched_world_size()} processes, which split it already: pass neither"
        )
    joined = not dist.is_initialized()
    if joined:
        dist.init_process_group(backend="gloo", timeout=MEETING_TIMEOUT)
    try:
        yield Share(dist.get_world_size(), dist.get_rank(), distributed=True)
    finally:
        if joined:
            dist.destroy_process_group()


def gather_on_first(share: Share, value) -> list | None:
    """Every process's ``value`` in rank order, on the reporting process once all have
    sent theirs (None on the others); ``[value]`` outside a distributed world."""
    if not share.distributed:
        return [value]
    gathered = [None] * share.count if share.index == 0 else None
    dist.gather_object(value, gathered, dst=0)
    return gathered
