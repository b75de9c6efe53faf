"""Stages 5 and 6: the open-loop action error on held-out recordings, and closed-loop episodes."""

from __future__ import annotations

from pathlib import Path

from ...commands import PolicyPath
from ..loading import load_dataset, load_policy
from ..open_loop import IMAGE_SOURCES, open_loop_errors
from ..records import read_json, write_json
from ..settings import ARM_NAMES, RELIANCE_PREFIX, StudyConfig, StudyPaths


def conditions(config: StudyConfig, paths: StudyPaths) -> dict[str, tuple[Path, str]]:
    """What the open loop measures each policy on: {result key: (recording, images shown)}.
    The clean held-out episodes with their own images (``clean_0``), with another held-out
    episode's and with black ones (the policy's reliance on vision), then every perturbed
    recording with its own."""
    measured = {"clean_0": (paths.heldout, "recorded")}
    measured |= {f"{RELIANCE_PREFIX}{images}": (paths.heldout, images) for images in IMAGE_SOURCES[1:]}
    for dimension in config.dimensions:
        for level in config.levels:
            measured[f"{dimension}_{level}"] = (paths.perturbed(dimension, level), "recorded")
    return measured


def open_loop(config: StudyConfig, paths: StudyPaths) -> dict:
    results, datasets = {}, {}  # each recording loaded once for every model
    for arm in config.arms:
        for seed in config.seeds:
            path = paths.result("open_loop", f"{arm}_seed{seed}")
            done = read_json(path) if path.is_file() else {}
            todo = {key: measured for key, measured in conditions(config, paths).items() if key not in done}
            if todo:
                print(f"open loop: {arm} seed {seed}, {len(todo)} recordings", flush=True)
                policy, preprocessor, postprocessor = load_policy(paths.checkpoint(arm, seed))
                for key, (root, images) in todo.items():
                    if root not in datasets:
                        datasets[root] = load_dataset(root)
                    errors = open_loop_errors(
                        policy,
                        preprocessor,
                        postprocessor,
                        datasets[root],
                        config.open_loop_stride,
                        seed=seed,
                        images=images,
                    )
                    done[key] = [e.error for e in errors]
                    write_json(path, done)  # after every recording: an interrupted run keeps them
            results[f"{arm}_seed{seed}"] = done
    return {"models": results}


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
                    n_episodes=1,
                    episode_length=config.closed_loop_episode_length,
                    observation_size=config.image_size,
                    output_dir=paths.root / "closed_loop" / name,
                    method=ARM_NAMES[arm],
                )
            )
            tables[name] = summary["table"]
    return {"tables": tables}
