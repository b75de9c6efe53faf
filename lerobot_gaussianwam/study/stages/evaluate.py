"""Stages 5 and 6: the open-loop action error on held-out recordings, and closed-loop episodes."""

from __future__ import annotations

from ...commands import PolicyPath
from ..loading import load_dataset, load_policy
from ..open_loop import open_loop_errors
from ..records import read_json, write_json
from ..settings import ARM_NAMES, StudyConfig, StudyPaths


def conditions(config: StudyConfig) -> list[tuple[str, int]]:
    return [("clean", 0), *((d, level) for d in config.dimensions for level in config.levels)]


def open_loop(config: StudyConfig, paths: StudyPaths) -> dict:
    results, datasets = {}, {}  # each recording loaded once for every model
    for arm in config.arms:
        for seed in config.seeds:
            path = paths.result("open_loop", f"{arm}_seed{seed}")
            done = read_json(path) if path.is_file() else {}
            todo = [(d, level) for d, level in conditions(config) if f"{d}_{level}" not in done]
            if todo:
                print(f"open loop: {arm} seed {seed}, {len(todo)} recordings", flush=True)
                policy, preprocessor, postprocessor = load_policy(paths.checkpoint(arm, seed))
                for dimension, level in todo:
                    root = paths.heldout if dimension == "clean" else paths.perturbed(dimension, level)
                    if root not in datasets:
                        datasets[root] = load_dataset(root)
                    errors = open_loop_errors(
                        policy, preprocessor, postprocessor, datasets[root], config.open_loop_stride, seed=seed
                    )
                    done[f"{dimension}_{level}"] = [e.error for e in errors]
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
