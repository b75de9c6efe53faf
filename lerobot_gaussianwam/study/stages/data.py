"""Stages 1 and 2: the recordings, and the preprocessing pass on them."""

from __future__ import annotations

from pathlib import Path

from ...commands import installed_command, run_offline
from ..settings import REPO_ID, StudyConfig, StudyPaths


def record(config: StudyConfig, paths: StudyPaths) -> dict:
    from ...sim.libero_recorder import LiberoDatasetArgs, LiberoRecordConfig, RecordEnvArgs, record_libero_dataset

    def one(target: Path, episodes: int, first_init_state: int, **kwargs) -> None:
        if target.is_dir():
            return  # recorded by an earlier run: the recorder renames a dataset into place when complete
        print(f"recording {target.name}", flush=True)
        record_libero_dataset(
            LiberoRecordConfig(
                env=RecordEnvArgs(task=config.suite, task_ids=list(config.task_ids)),
                num_episodes=episodes,
                episode_length=config.episode_length,
                dataset=LiberoDatasetArgs(repo_id=REPO_ID, root=target),
                image_size=config.image_size,
                first_init_state=first_init_state,
                **kwargs,
            )
        )

    # held-out scenes are drawn from another seed than the training ones
    scene = [
        {"perturbation": "layout", "level": config.scene_layout_level, "perturbation_seed": seed} for seed in (0, 1)
    ]
    train, heldout = scene if config.scene_layout_level else ({}, {})
    one(paths.train_data, config.train_episodes, 0, **train)
    one(paths.heldout, config.heldout_episodes, config.heldout_first_init_state, **heldout)
    for dimension in config.dimensions:
        for level in config.levels:
            one(
                paths.perturbed(dimension, level),
                config.heldout_episodes,
                config.heldout_first_init_state,
                perturbation=dimension,
                level=level,
                sim_channels=False,
            )
    return {"datasets": 2 + len(config.dimensions) * len(config.levels), "demonstrations": completed(paths.train_data)}


def completed(root: Path) -> dict:
    """How many of a recording's episodes complete their task: a policy trained on demonstrations
    that never do has no success to imitate, whatever it sees."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    from ...policies.cosmos_policy.rollouts import DEMONSTRATION, SUCCESS_ROLLOUT, episode_kinds  # the flags' reader

    # else lerobot would look for it on the Hub; a ValueError is the commands' one-line user error
    if not (root / "meta" / "info.json").is_file():
        raise ValueError(f"{root} holds no recording (no meta/info.json): record it again, or fix --data_dir")
    kinds = episode_kinds(LeRobotDatasetMetadata(REPO_ID, root=root)).tolist()
    return {"episodes": len(kinds), "completed": sum(kind in (DEMONSTRATION, SUCCESS_ROLLOUT) for kind in kinds)}


def precompute(config: StudyConfig, paths: StudyPaths) -> dict:
    for name, root in (("train", paths.train_data), ("heldout", paths.heldout)):
        if (root / "gaussian_cache" / "manifest.json").is_file():
            continue
        run_offline(
            [
                installed_command("lerobot-gaussianwam-precompute"),
                f"--dataset.repo_id={REPO_ID}",
                f"--dataset.root={root}",
                *config.policy_flags(),
                "--direct_2d=true",
                f"--fit.optim.steps={config.fit_steps}",
                "--batch_size=16",
                "--report_frames=2",
            ],
            log=paths.root / "logs" / f"precompute_{name}.log",
        )
    return {}
