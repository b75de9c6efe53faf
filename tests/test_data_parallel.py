"""Training on several processes (DDP on gloo, the CPU): L_G's masked means are over the
global batch, so one step on two processes at batch b equals one on one process at 2b."""

import sys
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp
from cli import on_processes, run_cli
from torch import distributed

from lerobot_gaussianwam.commands import offline_environment
from lerobot_gaussianwam.distillation.data_parallel import global_masked_means

TESTS = Path(__file__).parent


def masked_means_on(rank: int, folder: Path) -> None:
    distributed.init_process_group("gloo", init_method=f"file://{folder / 'rendezvous'}", rank=rank, world_size=2)
    try:
        # Process 0 holds 3 valid cells of error 1 (of 4 cells), process 1 one cell of error 5 (of 4).
        sums = {"loss_depth": torch.tensor([3.0, 5.0][rank], requires_grad=True)}
        trained, reported = global_masked_means(sums, torch.tensor([3, 1][rank]), 4)
        trained["loss_depth"].backward()
        values = (
            trained["loss_depth"],
            sums["loss_depth"].grad,
            reported["loss_depth"],
            reported["gaussian_valid_fraction"],
        )
        torch.save([value.item() for value in values], folder / f"{rank}.pt")
    finally:
        distributed.destroy_process_group()


def test_the_masked_means_are_over_the_valid_cells_of_both_processes(tmp_path):
    mp.spawn(masked_means_on, args=(tmp_path,), nprocs=2)
    results = [torch.load(tmp_path / f"{rank}.pt") for rank in range(2)]
    # Global mean 8 / 4 = 2 (the mean of the two processes' means would be 3). Each trains on
    # its sum times 2 processes over the 4 cells; DDP's mean of the shares is 2.
    assert results[0] == [1.5, 0.5, 2.0, 0.5]
    assert results[1] == [2.5, 0.5, 2.0, 0.5]


@pytest.fixture(scope="module")
def steps(tmp_path_factory) -> tuple[dict, dict]:
    """tests/data_parallel_step.py alone at batch 4, and under torchrun on 2 processes at 2 each."""
    output = tmp_path_factory.mktemp("data_parallel")
    script = str(TESTS / "data_parallel_step.py")
    environment = offline_environment() | {"OMP_NUM_THREADS": "1"}
    for processes, name in ((1, "one.pt"), (2, "two.pt")):
        run_cli([*on_processes(processes), sys.executable, script, str(output / name)], TESTS, environment=environment)
    return tuple(torch.load(output / name, weights_only=False) for name in ("one.pt", "two.pt"))


BASES = ("fastwam", "cosmos")
ABLATIONS = ("all terms", "no semantic", "no depth", "no alpha")
HEADS = {
    "no semantic": "distill_heads.semantic.",
    "no depth": "distill_heads.depth.",
    "no alpha": "distill_heads.alpha.",
}


@pytest.mark.parametrize("base", BASES)
@pytest.mark.parametrize("ablation", ABLATIONS)
def test_one_step_on_two_processes_at_batch_2_equals_one_on_one_process_at_batch_4(steps, base, ablation):
    one, two = steps
    assert (one["processes"], two["processes"]) == (1, 2)
    alone, split = one[base][ablation], two[base][ablation]
    assert split["loss"] == pytest.approx(alone["loss"], rel=1e-5)
    for name in ("loss_sem", "loss_depth", "loss_alpha", "loss_gaussian", "gaussian_valid_fraction"):
        assert split["metrics"][name] == pytest.approx(alone["metrics"][name], rel=1e-5), name
    assert alone["grads"].keys() == split["grads"].keys()
    for name, expected in alone["grads"].items():
        if ablation in HEADS and name.startswith(HEADS[ablation]):
            # the switched-off head gets no gradient, and DDP did not wait for one
            assert expected is None and split["grads"][name] is None, name
            continue
        assert expected is not None and split["grads"][name] is not None, name
        torch.testing.assert_close(split["grads"][name], expected, rtol=1e-4, atol=1e-4 * expected.abs().max().item())


def test_a_run_still_going_at_its_timeout_shows_where_each_of_its_processes_waits(tmp_path, monkeypatch):
    """What a stuck multi-process run leaves to read: the stacks of the launcher and its worker."""
    import cli

    monkeypatch.setattr(cli, "STACKS_WAIT", 1)
    worker = "import time; time.sleep(60)"
    launcher = f"import subprocess, sys, time; subprocess.Popen([sys.executable, '-c', {worker!r}]); time.sleep(60)"
    with pytest.raises(cli.Hung, match=rf"^{Path(sys.executable).name} still ran after 2 s; its output ends:") as hung:
        cli.run_process([sys.executable, "-c", launcher], tmp_path, offline_environment(), timeout=2)
    assert hung.value.stacks.count('File "<string>", line 1 in <module>') == 2
