"""Evaluate one checkpoint over LIBERO suites x perturbation dimensions x levels.

Every episode is a pure function of (suite, dimension, level, task, episode number):
the episode number picks the LIBERO init state, the perturbation draw and the seed.
Each result is appended to the episode log as soon as the episode ends, so a run
that crashes loses nothing already run, and a rerun skips every logged episode.
At the end the paper's table is written from the whole log.

The rollouts are lerobot-eval's own (``eval_policy`` on a one-env vector env),
with the policy and processors loaded as lerobot-eval loads them.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ..cache import atomic_write_bytes
from .results import DIMENSIONS, EpisodeResult, ResultLog, success_table, write_tables

SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")
PERTURBED = tuple(d for d in DIMENSIONS if d != "clean")


@dataclass
class BenchmarkConfig:
    policy_path: Path | None = None  # a pretrained_model directory (lerobot-train's or the export's)
    suites: list[str] = field(default_factory=lambda: ["libero_spatial", "libero_object", "libero_goal", "libero_10"])
    dimensions: list[str] = field(default_factory=lambda: list(DIMENSIONS))  # "clean" and/or perturbation names
    levels: list[int] = field(default_factory=lambda: [1, 2, 3, 4, 5])  # for the perturbed dimensions
    task_ids: list[int] | None = None  # default: every task of each suite
    n_episodes: int = 10  # per task, dimension and level
    episode_length: int | None = None  # default: LIBERO's per-suite maximum
    observation_size: int = 256  # both cameras, square
    perturbation_seed: int = 0
    seed: int = 1000  # episode k of a cell runs with seed + k
    device: str = "cpu"
    output_dir: Path = Path("outputs/eval/benchmark")
    method: str = "policy"  # the row name in the table

    def __post_init__(self) -> None:
        unknown = [s for s in self.suites if s not in SUITES]
        if unknown:
            raise ValueError(f"unknown LIBERO suites {unknown}; choose from {list(SUITES)}")
        unknown = [d for d in self.dimensions if d not in DIMENSIONS]
        if unknown:
            raise ValueError(f"unknown dimensions {unknown}; choose from {list(DIMENSIONS)}")
        if any(not 1 <= level <= 5 for level in self.levels):
            raise ValueError(f"perturbation levels are 1..5, got {self.levels} (level 0 is the clean dimension)")

    def cells(self) -> list[tuple[str, str, int]]:
        return [(suite, dimension, level) for suite in self.suites for dimension in self.dimensions
                for level in ([0] if dimension == "clean" else self.levels)]


def env_config(config: BenchmarkConfig, suite: str, dimension: str, level: int):
    from lerobot.envs.configs import LiberoEnv

    from ..envs.configs import LiberoPerturbedEnv

    common = dict(task=suite, task_ids=config.task_ids, episode_length=config.episode_length,
                  observation_height=config.observation_size, observation_width=config.observation_size)
    if dimension == "clean":
        return LiberoEnv(**common)
    return LiberoPerturbedEnv(**common, perturbation=dimension, level=level, perturbation_seed=config.perturbation_seed)


class PolicyRunner:
    """The policy and its processors, loaded once, as lerobot-eval loads them."""

    def __init__(self, path: Path, device: str, env_cfg) -> None:
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies import make_policy, make_pre_post_processors

        self.policy_cfg = PreTrainedConfig.from_pretrained(path)
        self.policy_cfg.pretrained_path = path
        self.policy_cfg.device = device
        self.policy = make_policy(cfg=self.policy_cfg, env_cfg=env_cfg).eval()
        self.preprocessor, self.postprocessor = make_pre_post_processors(
            policy_cfg=self.policy_cfg, pretrained_path=str(path),
            preprocessor_overrides={"device_processor": {"device": device}},
        )

    def episode(self, env, env_cfg, seed: int) -> bool:
        from lerobot.envs.factory import make_env_pre_post_processors
        from lerobot.scripts.lerobot_eval import eval_policy

        env_pre, env_post = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=self.policy_cfg)
        with torch.no_grad():
            info = eval_policy(env, self.policy, env_pre, env_post, self.preprocessor, self.postprocessor,
                               n_episodes=1, start_seed=seed)
        return bool(info["per_episode"][0]["success"])


def task_ids(config: BenchmarkConfig, suite: str) -> list[int]:
    if config.task_ids is not None:
        return list(config.task_ids)
    from lerobot.envs.libero import _get_suite

    return list(range(len(_get_suite(suite).tasks)))


def position_episode(env, episode: int) -> None:
    """Make the next reset start episode ``episode``: its init state and perturbation draw."""
    sub_env = env.envs[0]
    sub_env.unwrapped.init_state_id = episode
    if hasattr(sub_env, "episode"):  # a perturbation wrapper
        sub_env.episode = episode


def run_benchmark(config: BenchmarkConfig, runner: PolicyRunner | None = None) -> dict:
    if config.policy_path is None and runner is None:
        raise ValueError("--policy_path is required")
    log = ResultLog(Path(config.output_dir) / "episodes.jsonl")
    done = log.done()
    ran = 0
    for suite, dimension, level in config.cells():
        wanted = {(suite, dimension, level, task, k) for task in task_ids(config, suite) for k in range(config.n_episodes)}
        if wanted <= done:
            continue  # the whole cell is logged: do not even build its env
        env_cfg = env_config(config, suite, dimension, level)
        envs = None
        try:
            envs = env_cfg.create_envs(n_envs=1, use_async_envs=False)[suite]
            for task, env in envs.items():
                todo = [k for k in range(config.n_episodes) if (suite, dimension, level, task, k) not in done]
                if todo and runner is None:
                    runner = PolicyRunner(Path(config.policy_path), config.device, env_cfg)
                for k in todo:
                    position_episode(env, k)
                    success = runner.episode(env, env_cfg, config.seed + k)
                    log.append(EpisodeResult(suite, dimension, level, task, k, success))
                    ran += 1
                    logging.info("%s %s level %d task %d episode %d: %s", suite, dimension, level, task, k,
                                 "success" if success else "failure")
        finally:
            for env in (envs or {}).values():
                env.close()
    rows = {config.method: success_table(log.read())}
    write_tables(config.output_dir, rows)
    sources = {d: ("LIBERO" if d == "clean" else "procedural wrappers (lerobot_gaussianwam.envs.perturbations)")
               for d in config.dimensions}
    atomic_write_bytes(Path(config.output_dir) / "sources.json", json.dumps(sources, indent=2).encode())
    return {"episodes_run": ran, "episodes_logged": len(log.read()), "table": rows[config.method]}
