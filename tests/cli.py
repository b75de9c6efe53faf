"""Running the package's and lerobot's command lines from tests, offline."""

from __future__ import annotations

import contextlib
import importlib.metadata
import io
import os
import shutil
import signal
import subprocess
import sys
import traceback
import warnings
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
        result = run_process(command, cwd, environment or offline_environment(), timeout)
    if check:
        assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result


STACKS_WAIT = 5  # seconds each stuck process gets to write its stacks


class Hung(AssertionError):
    """A command still running at its timeout; ``stacks`` holds the end of what it wrote,
    with the stacks of the Python processes under it."""

    def __init__(self, command: list[str], timeout: int, stacks: str) -> None:
        super().__init__(f"{Path(command[0]).name} still ran after {timeout} s; its output ends:\n{stacks}")
        self.stacks = stacks


def run_process(command: list[str], cwd: Path, environment: dict[str, str], timeout: int):
    """``command`` in a new process, its output captured. At the timeout, every Python process
    under it prints the stacks of its threads (faulthandler's, on SIGABRT) before all are
    killed, and ``Hung`` carries them: where a stuck run waits, not only that it did."""
    process = subprocess.Popen(
        command,
        cwd=cwd,
        env={**environment, "PYTHONFAULTHANDLER": "1"},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        out, err = process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        import psutil

        # The run may end between the timeout and these calls: nothing left to signal then.
        with contextlib.suppress(psutil.NoSuchProcess):
            root = psutil.Process(process.pid)
            # one at a time, each left to finish its dump: they share one stderr, and dumps written
            # at once interleave line by line
            for python in [*root.children(recursive=True), root]:
                with contextlib.suppress(psutil.NoSuchProcess, psutil.TimeoutExpired):
                    python.send_signal(signal.SIGABRT)
                    python.wait(timeout=STACKS_WAIT)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
        out, err = process.communicate()
        raise Hung(command, timeout, out[-2000:] + err[-12000:]) from None
    return subprocess.CompletedProcess(command, process.returncode, out, err)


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


MULTI_PROCESS_TIMEOUT = 420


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
    the last one (or every ``save_freq``); one process runs in this one (``run_here``).

    A run on several processes that has not ended after MULTI_PROCESS_TIMEOUT (one ends in
    1-2 minutes) is run once more, the stacks of the stuck one shown as a warning: on this
    machine's CPU such a run has, rarely, been left waiting, where the stacks will tell."""
    command = [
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
    ]
    if processes == 1:
        return run_cli(command, cwd=cwd, check=check, in_process=True)
    try:
        return run_cli(command, cwd=cwd, check=check, timeout=MULTI_PROCESS_TIMEOUT)
    except Hung as hung:
        warnings.warn(
            f"lerobot-train on {processes} processes hung; run again. Its stacks:\n{hung.stacks}", stacklevel=2
        )
        shutil.rmtree(output, ignore_errors=True)
        return run_cli(command, cwd=cwd, check=check, timeout=MULTI_PROCESS_TIMEOUT)
