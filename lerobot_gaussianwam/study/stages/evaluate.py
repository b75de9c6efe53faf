"""Stages 5 and 6: the open-loop action error on held-out recordings, and closed-loop episodes."""

from __future__ import annotations

from pathlib import Path

from ...commands import PolicyPath
from ..loading import load_dataset, load_policy
from ..open_loop import IMAGE_SOURCES, episodes_of, open_loop_errors, same_step_errors, state_nearest_errors
from ..records import read_json, write_json
from ..settings import (
    ARM_NAMES,
    BASELINES,
    CURVE_CONDITIONS,
    RELIANCE_PREFIX,
    TRAINING_FIT,
    StudyConfig,
    StudyPaths,
)


def conditions(config: StudyConfig, paths: StudyPaths) -> dict[str, tuple[Path, str, int | None]]:
    """What the open loop measures each policy on: {result key: (recording, images shown, how
    many of its episodes or all)}. The clean held-out episodes with their own images
    (``clean_0``), with another held-out episode's and with black ones (the policy's reliance
    on vision), as many training episodes (how well it fits what it was trained on), then
    every perturbed recording."""
    measured = {"clean_0": (paths.heldout, "recorded", None)}
    measured |= {f"{RELIANCE_PREFIX}{images}": (paths.heldout, images, None) for images in IMAGE_SOURCES[1:]}
    measured[TRAINING_FIT] = (paths.train_data, "recorded", config.heldout_episodes)
    for dimension in config.dimensions:
        for level in config.levels:
            measured[f"{dimension}_{level}"] = (paths.perturbed(dimension, level), "recorded", None)
    return measured


def baselines(config: StudyConfig, paths: StudyPaths, dataset) -> dict[str, list[float]]:
    """The held-out errors of the predictors that need no policy: the one that plays what
    followed the nearest state (``state_nearest_errors``) and the one that plays what followed
    the same step (``same_step_errors``), in chunks as long as the first arm's policy plays;
    ``dataset(root)`` gives a recording."""
    from lerobot.configs.policies import PreTrainedConfig

    horizon = PreTrainedConfig.from_pretrained(paths.checkpoint(config.arms[0], config.seeds[0])).action_horizon
    train, heldout = (episodes_of(dataset(root)) for root in (paths.train_data, paths.heldout))
    # In BASELINES' order, which runner.stage_done checks a result against: strict, so one added there fails here.
    predictors = dict(zip(BASELINES, (state_nearest_errors, same_step_errors), strict=True))
    return {
        name: [e.error for e in predict(train, heldout, horizon, config.open_loop_stride)]
        for name, predict in predictors.items()
    }


def curve_steps(config: StudyConfig) -> list[int]:
    """The steps before the last at which lerobot-train kept a checkpoint (``--save_freq``)."""
    return list(range(config.save_freq, config.steps, config.save_freq)) if config.save_freq else []


def open_loop(config: StudyConfig, paths: StudyPaths) -> dict:
    from lerobot.common.train_utils import get_step_identifier  # lerobot-train's checkpoint folder names

    datasets = {}  # each recording loaded once, for every model and the baseline

    def dataset(root: Path):
        if root not in datasets:
            datasets[root] = load_dataset(root)
        return datasets[root]

    measured = conditions(config, paths)
    curve = {key: measured[key] for key in CURVE_CONDITIONS}
    results, curves = {}, {}
    for arm in config.arms:
        for seed in config.seeds:
            name = f"{arm}_seed{seed}"
            results[name] = measure(
                paths.checkpoint(arm, seed), measured, paths.result("open_loop", name), dataset, config, seed
            )
            if steps := curve_steps(config):
                curves[name] = {
                    str(step): measure(
                        paths.checkpoint(arm, seed, get_step_identifier(step, config.steps)),
                        curve,
                        paths.result("open_loop", f"{name}_step{step}"),
                        dataset,
                        config,
                        seed,
                    )
                    for step in steps
                }
    result = {"models": results, "baselines": baselines(config, paths, dataset)}
    return result | ({"curves": curves} if curves else {})


def measure(checkpoint: Path, measured: dict, path: Path, dataset, config: StudyConfig, seed: int) -> dict:
    """The open-loop errors of the policy at ``checkpoint`` under each of ``measured``'s conditions
    (``conditions``), written to ``path`` after each: a rerun measures only those it lacks."""
    done = read_json(path) if path.is_file() else {}
    todo = {key: condition for key, condition in measured.items() if key not in done}
    if todo:
        print(f"open loop: {checkpoint}, {len(todo)} recordings", flush=True)
        policy, preprocessor, postprocessor = load_policy(checkpoint)
        for key, (root, images, episodes) in todo.items():
            errors = open_loop_errors(
                policy,
                preprocessor,
                postprocessor,
                dataset(root),
                config.open_loop_stride,
                seed=seed,
                images=images,
                episodes=episodes,
            )
            done[key] = [e.error for e in errors]
            write_json(path, done)  # after every recording: an interrupted run keeps them
    return done


def closed_loop(config: StudyConfig, paths: StudyPaths) -> dict:
    from ...benchmark.runner import BenchmarkConfig, run_benchmark

    tables = {}
    for arm in config.arms:
        for seed in config.closed_loop_seeds:
            name = f"{arm}_seed{seed}"
            summary = run_benchmark(
                BenchmarkConfig(
                    policy=PolicyPath(paths.checkpoint(arm, seed)),
                    suites=[config.suite],
                    dimensions=config.closed_loop_dimensions,
                    levels=[config.closed_loop_level],
                    task_ids=config.closed_loop_task_ids,
                    n_episodes=config.closed_loop_episodes,
                    first_init_state=config.closed_loop_first_init_state,
                    episode_length=config.closed_loop_episode_length,
                    observation_size=config.image_size,
                    output_dir=paths.root / "closed_loop" / name,
                    method=ARM_NAMES[arm],
                )
            )
            tables[name] = summary["table"]
    return {"tables": tables}
