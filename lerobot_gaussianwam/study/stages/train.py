"""Stage 3: ``lerobot-train`` of every arm and seed."""

from __future__ import annotations

import re
import shutil

from ...commands import installed_command, run_offline
from ..settings import ARMS, REPO_ID, StudyConfig, StudyPaths


def train(config: StudyConfig, paths: StudyPaths) -> dict:
    losses = {}
    for arm in config.arms:
        for seed in config.seeds:
            name = f"{arm}_seed{seed}"
            log = paths.root / "logs" / f"train_{name}.log"
            if not (paths.checkpoint(arm, seed) / "model.safetensors").is_file():
                shutil.rmtree(paths.run(arm, seed), ignore_errors=True)  # an interrupted run starts again
                run_offline(
                    [
                        installed_command("lerobot-train"),
                        *config.policy_flags(),
                        *ARMS[arm],
                        f"--dataset.repo_id={REPO_ID}",
                        f"--dataset.root={paths.train_data}",
                        f"--steps={config.steps}",
                        f"--batch_size={config.batch_size}",
                        f"--policy.device={config.device}",
                        "--policy.push_to_hub=false",
                        f"--output_dir={paths.run(arm, seed)}",
                        f"--log_freq={max(1, config.steps // 20)}",
                        f"--save_freq={config.save_freq or config.steps}",
                        f"--num_workers={config.num_workers}",
                        "--wandb.enable=false",
                        f"--seed={seed}",
                    ],
                    log=log,
                )
            losses[name] = logged_losses(log.read_text())
    return {"losses": losses}


def logged_losses(text: str) -> list[float]:
    """The training losses lerobot-train logged (``loss:0.123``), in order."""
    return [float(v) for v in re.findall(r"\bloss:([0-9.eE+-]+)", text)]
