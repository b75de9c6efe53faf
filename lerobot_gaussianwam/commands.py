"""Running the package's and lerobot's command lines from Python (the demo, the study)."""

from __future__ import annotations

import os
import sys
from pathlib import Path


def installed_command(name: str) -> str:
    """The path of console script ``name`` of this Python's environment."""
    return str(Path(sys.executable).parent / name)


def offline_environment() -> dict[str, str]:
    """This process's environment with the Hub and wandb off: the commands need nothing online."""
    return {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
