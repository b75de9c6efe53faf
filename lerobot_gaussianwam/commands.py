"""The package's command lines: how they are parsed, how they report a user's error, and
running them from Python (the demo, the study).

Every command parses its pipeline config through lerobot's own ``parser.wrap()``, as
lerobot-train does (``parse_command``). A user's error (a bad flag or setting, a
mismatched cache, a path that cannot be written, a full disk) ends a command with one
line on stderr naming the command and the problem, and exit status 2; a traceback means
a bug.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import io
import os
import shlex
import shutil
import subprocess
import sys
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

from .config_errors import ConfigError, MissingPackage, UnavailableSetup
from .files import OutputRefused

Config = TypeVar("Config")

# What a path's fault means for the user, by errno.
_PATH_FAULTS = {
    errno.ENOSPC: "no space is left on its device: free some, or write elsewhere",
    errno.EDQUOT: "the disk quota is exceeded: free some space, or write elsewhere",
    errno.EACCES: "permission denied: pass a path you can write to (or read, for an input)",
    errno.EPERM: "the operation is not permitted there: pass another path",
    errno.EROFS: "it is on a read-only file system: pass a writable path",
    errno.ENOENT: "it does not exist: check the path",
    errno.ENOTDIR: "a part of the path is a file, not a directory: check the path",
    errno.EISDIR: "it is a directory where a file is expected: check the path",
    errno.EEXIST: "it exists already: pass a new path",
}


def user_error_message(error: BaseException) -> str | None:
    """The one line a user's error is reported with; None for anything else (a bug)."""
    import draccus

    if isinstance(error, draccus.utils.ParsingError) and error.__cause__ is not None:
        error = error.__cause__  # draccus wraps the config's own message
    if isinstance(
        error,
        ConfigError
        | OutputRefused
        | ValueError
        | UnavailableSetup
        | CommandFailed
        | MissingPackage
        | draccus.utils.ParsingError,
    ):
        return str(error)
    if isinstance(error, OSError) and error.errno in _PATH_FAULTS:
        where = error.filename if error.filename is not None else "a file it was writing"
        fault = _PATH_FAULTS[error.errno]
        if error.errno == errno.EEXIST and error.filename is not None and Path(error.filename).is_file():
            fault = _PATH_FAULTS[errno.ENOTDIR]  # mkdir of a directory whose path is a file's
        return f"cannot use {where}: {fault} ({error.strerror})"
    return None


@dataclass
class PolicyPath:
    """``--policy.path=CHECKPOINT``: a trained policy's ``pretrained_model`` directory."""

    path: Path


@dataclass
class DatasetArgs:
    """A LeRobotDataset, as lerobot's commands name one: ``--dataset.repo_id`` and ``--dataset.root``
    (its folder; None: the Hub cache's copy of ``repo_id``). A command's defaults are a subclass's
    (draccus builds a nested config from its class's defaults, not from the field's default)."""

    repo_id: str | None = None  # a command that reads one requires it (``check_named``)
    root: Path | None = None

    def check_named(self) -> None:
        """For a command that reads the dataset: it is named."""
        if self.repo_id is None:
            raise ValueError(
                "--dataset.repo_id is required: the LeRobotDataset to read (with --dataset.root=<its folder> "
                "for one on this machine)"
            )

    def check_rooted(self, purpose: str) -> None:
        """For a command that writes the dataset: it has a folder, for ``purpose``."""
        if self.root is None:
            raise ValueError(f"--dataset.root is required: the folder to {purpose}")


class PolicyFromCheckpoint:
    """For a pipeline config whose ``policy`` (a ``PreTrainedConfig``) may come from a checkpoint:
    ``--policy.path=CHECKPOINT`` with any ``--policy.*`` overrides, as lerobot-train reads it."""

    @classmethod
    def __get_path_fields__(cls) -> list[str]:
        return ["policy"]  # lerobot's parser.wrap() keeps these flags out of draccus's parse

    def load_policy_path(self, args: Sequence[str]) -> None:
        from lerobot.configs import PreTrainedConfig, parser

        path = parser.get_path_arg("policy", args)  # also a --config_path file's policy.path
        if path:
            overrides = parser.get_yaml_overrides("policy") + (parser.get_cli_overrides("policy", args) or [])
            self.policy = PreTrainedConfig.from_pretrained(path, cli_overrides=overrides)
            self.policy.pretrained_path = Path(path)


def parse_command(
    command: str,
    config_class: type[Config],
    argv: Sequence[str] | None = None,
    renamed: Mapping[str, str] | None = None,
) -> Config:
    """``config_class`` from a command line (default: ``sys.argv[1:]``) through lerobot's
    ``parser.wrap()``: plugins (``--<field>.discover_packages_path``), ``--config_path``,
    ``--policy.path`` with ``--policy.*`` overrides (a ``PolicyFromCheckpoint`` config), and
    ``--help`` scoped to the chosen ``--policy.type``. ``renamed`` maps a flag's former name
    to its name now: the former still works, with a note on stderr. A flag that does not
    parse raises ConfigError with the parser's message, reported as every user's error is."""
    from lerobot.configs import parser

    args = renamed_flags(command, list(sys.argv[1:] if argv is None else argv), renamed or {})

    def parsed(config):
        return config

    parsed.__annotations__ = {"config": config_class}  # what parser.wrap() builds, by the first argument's type
    # parser.wrap() reports a flag it cannot parse on stderr before exiting (with 1 for a value,
    # 2 with a usage block for a name): it is caught there so that the package's one-line
    # report (exit 2) is the only one.
    saved_stderr, sys.stderr = sys.stderr, io.StringIO()
    try:
        with command_line(command, args):
            config = parser.wrap()(parsed)()
            if isinstance(config, PolicyFromCheckpoint):
                config.load_policy_path(args)
    except SystemExit as exit:
        if exit.code in (0, None):  # --help
            saved_stderr.write(sys.stderr.getvalue())
            raise
        raise ConfigError(_parse_error(sys.stderr.getvalue(), exit.code)) from None
    except argparse.ArgumentError as error:  # lerobot's parser: both --policy.path and --policy.type
        raise ConfigError(error.message) from None
    finally:
        captured, sys.stderr = sys.stderr.getvalue(), saved_stderr
    sys.stderr.write(captured)
    return config


@contextlib.contextmanager
def command_line(command: str, args: Sequence[str]) -> Iterator[None]:
    """``sys.argv`` as ``command args`` meanwhile: lerobot's parser, and lerobot-train's config
    checks (``TrainPipelineConfig.validate``), read the command line there."""
    saved, sys.argv = sys.argv, [command, *args]
    try:
        yield
    finally:
        sys.argv = saved


def _parse_error(report: str, code) -> str:
    """The message of the parser's error report (a usage block, then ``prog: error: message``)."""
    _, found, message = report.partition("error: ")
    message = " ".join(message.split())
    return message if found and message else f"the command line does not parse (exit {code})"


def renamed_flags(command: str, args: list[str], renamed: Mapping[str, str]) -> list[str]:
    """``args`` with each former flag name of ``renamed`` replaced by its name now, noted on stderr;
    a name ending in a dot renames every flag under it (``{"teacher.fit.": "fit."}``)."""
    out = []
    for arg in args:
        flag, equals, value = arg.partition("=")
        name = flag.removeprefix("--")
        old = next((o for o in renamed if name == o or (o.endswith(".") and name.startswith(o))), None)
        if flag.startswith("--") and old is not None:
            now = renamed[old] + name[len(old) :]
            print(f"{command}: --{name} is now --{now}; the former name will go in a later release", file=sys.stderr)
            arg = f"--{now}{equals}{value}"
        out.append(arg)
    return out


@contextlib.contextmanager
def reported_user_errors(command: str) -> Iterator[None]:
    """Run a command's body: a user's error becomes one line on stderr and exit 2."""
    try:
        yield
    except Exception as error:
        message = user_error_message(error)
        if message is None:
            raise
        print(f"{command}: {message}", file=sys.stderr)
        raise SystemExit(2) from None


def installed_command(name: str) -> str:
    """The path of console script ``name`` of this Python's environment, else the one on PATH
    (packages installed with ``pip install --target`` put their scripts in a folder of their own)."""
    own = Path(sys.executable).parent / name
    return str(own) if own.is_file() else (shutil.which(name) or str(own))


class CommandFailed(RuntimeError):
    """A command that a pipeline (the demo, the study) ran exited with an error."""


def run_offline(command: list[str], cwd: Path | None = None, log: Path | None = None) -> None:
    """Run one command line with the Hub and wandb off, shown first as ``$ command``; its output
    goes to the terminal as it comes, or to ``log``. A failure raises CommandFailed naming the
    command and its exit status (with the log's end when there is one)."""
    print("$ " + shlex.join(command), flush=True)
    if log is None:
        result = subprocess.run(command, cwd=cwd, env=offline_environment())
    else:
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "w") as out:
            result = subprocess.run(command, cwd=cwd, env=offline_environment(), stdout=out, stderr=subprocess.STDOUT)
    if result.returncode != 0:
        where = f"; the end of {log}:\n{log.read_text()[-3000:]}" if log is not None else ""
        raise CommandFailed(f"{Path(command[0]).name} failed (exit {result.returncode}){where}")


def offline_environment() -> dict[str, str]:
    """This process's environment with the Hub and wandb off: the commands need nothing online."""
    return {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
