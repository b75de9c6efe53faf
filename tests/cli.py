"""Running the package's and lerobot's command lines from tests, offline."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from lerobot_gaussianwam.commands import offline_environment

BIN = Path(sys.executable).parent

# The session's LIBERO recording (conftest's libero_object_recording): episodes longer than one
# Cosmos action chunk (16), so frames have a future and a discounted value.
LIBERO_EPISODE_LENGTH = 20


def run_cli(
    command: list[str], cwd: Path, check: bool = True, timeout: int = 900, environment: dict[str, str] | None = None
) -> subprocess.CompletedProcess:
    """``command`` with the Hub and wandb offline (or in ``environment``); with ``check``, a
    failure shows the end of its output."""
    result = subprocess.run(
        command, cwd=cwd, env=environment or offline_environment(), capture_output=True, text=True, timeout=timeout
    )
    if check:
        assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result


def on_processes(processes: int) -> list[str]:
    """The launcher of a lerobot command on ``processes`` CPU processes (DDP on gloo), as a
    user starts one on a machine's GPUs; none for one process."""
    if processes == 1:
        return []
    return [str(BIN / "torchrun"), "--standalone", f"--nproc_per_node={processes}", "--no-python"]


def lerobot_train(
    policy_flags: list[str],
    repo_id: str,
    root: Path,
    output: Path,
    steps: int,
    cwd: Path,
    check: bool = True,
    processes: int = 1,
    save_freq: int | None = None,
):
    """lerobot-train on the CPU at batch size 2 a process, logging every step and saving at
    the last one (or every ``save_freq``)."""
    return run_cli(
        [
            *on_processes(processes),
            str(BIN / "lerobot-train"),
            *policy_flags,
            f"--dataset.repo_id={repo_id}",
            f"--dataset.root={root}",
            f"--steps={steps}",
            "--batch_size=2",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            f"--output_dir={output}",
            "--log_freq=1",
            f"--save_freq={save_freq or steps}",
            "--num_workers=0",
            "--wandb.enable=false",
        ],
        cwd=cwd,
        check=check,
    )
