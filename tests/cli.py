"""Running the package's and lerobot's command lines from tests, offline."""

from __future__ import annotations

import contextlib
import importlib.metadata
import io
import os
import subprocess
import sys
import traceback
from pathlib import Path
from unittest import mock

from lerobot_gaussianwam.commands import offline_environment

BIN = Path(sys.executable).parent

# The session's LIBERO recording (conftest's libero_object_recording): episodes longer than one
# Cosmos action chunk (16), so frames have a future and a discounted value.
LIBERO_EPISODE_LENGTH = 20


def run_cli(
    command: list[str],
    cwd: Path,
    check: bool = True,
    timeout: int = 900,
    environment: dict[str, str] | None = None,
    in_process: bool = False,
) -> subprocess.CompletedProcess:
    """``command`` with the Hub and wandb offline (or in ``environment``); with ``check``, a
    failure shows the end of its output. ``in_process`` runs a console script's main in this
    process (``run_here``) instead of a new one."""
    if in_process:
        result = run_here(command, cwd)
    else:
        result = subprocess.run(
            command, cwd=cwd, env=environment or offline_environment(), capture_output=True, text=True, timeout=timeout
        )
    if check:
        assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result


def run_here(command: list[str], cwd: Path) -> subprocess.CompletedProcess:
    """A console script's main (``command[0]``, e.g. lerobot-train) run in this process with
    ``command[1:]`` as its command line, offline, in ``cwd``, its output captured: a new process
    pays 10 s and more of imports that a test worker has paid already. Its exit status is
    SystemExit's code, or 1 with the traceback on stderr as a process would end."""
    name = Path(command[0]).name
    (entry,) = [e for e in importlib.metadata.entry_points(group="console_scripts") if e.name == name]
    main = entry.load()
    out, err = io.StringIO(), io.StringIO()
    code = 0
    with (
        contextlib.chdir(cwd),
        fresh_parser_state(),
        mock.patch.object(sys, "argv", [name, *command[1:]]),
        mock.patch.dict(os.environ, offline_environment()),
        fresh_accelerate_state(),
        contextlib.redirect_stdout(out),
        contextlib.redirect_stderr(err),
    ):
        try:
            main()
        except SystemExit as exit_info:
            code = exit_info.code if isinstance(exit_info.code, int) else int(exit_info.code is not None)
        except Exception:
            traceback.print_exc()
            code = 1
    return subprocess.CompletedProcess(command, code, out.getvalue(), err.getvalue())


@contextlib.contextmanager
def fresh_parser_state():
    """lerobot's parser keeps a config file's policy.path (and its settings) in module globals
    past the parse: fresh ones meanwhile, so that no later parse in this process reads them."""
    from lerobot.configs import parser

    with mock.patch.object(parser, "_config_path_args", {}), mock.patch.object(parser, "_config_yaml_overrides", {}):
        yield


@contextlib.contextmanager
def fresh_accelerate_state():
    """accelerate keeps one process-wide state (mixed precision, device) that a second
    ``Accelerator`` with other settings refuses to change: cleared before and after a
    command that builds one here (``_reset_state``, accelerate's own test helper)."""
    from accelerate.state import AcceleratorState, GradientState

    AcceleratorState._reset_state(reset_partial_state=True)
    GradientState._reset_state()
    try:
        yield
    finally:
        AcceleratorState._reset_state(reset_partial_state=True)
        GradientState._reset_state()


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
    the last one (or every ``save_freq``); one process runs in this one (``run_here``)."""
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
        in_process=processes == 1,
    )
