"""The benchmark runner: one lerobot-eval rollout per logged episode, crash-safe and resumable."""

import dataclasses
import json
import shutil
from pathlib import Path

import pytest

from lerobot_gaussianwam.commands import PolicyPath
from lerobot_gaussianwam.config_errors import ConfigError

from lerobot_gaussianwam.benchmark.results import ResultLog
from lerobot_gaussianwam.benchmark.runner import (
    BenchmarkConfig,
    PolicyRunner,
    checkpoint_digest,
    claim_output,
    run_benchmark,
    run_record,
)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    """An untrained tiny gaussianwam_fastwam for LIBERO's inputs, saved as lerobot saves a checkpoint."""
    from lerobot.envs.configs import LiberoEnv
    from lerobot.policies import make_policy, make_pre_post_processors

    from lerobot_gaussianwam.policies.gaussianwam_fastwam.configuration_gaussianwam_fastwam import (
        GaussianWamFastWamConfig,
    )

    path = tmp_path_factory.mktemp("policy") / "pretrained_model"
    config = GaussianWamFastWamConfig(preset="tiny", device="cpu")
    policy = make_policy(cfg=config, env_cfg=LiberoEnv(observation_height=64, observation_width=64))
    policy.save_pretrained(path)
    for processor in make_pre_post_processors(policy_cfg=config, dataset_stats=None):
        processor.save_pretrained(path)
    return path


def clean_and_noise(checkpoint: Path, output_dir: Path, **changes) -> BenchmarkConfig:
    """Two episodes of task 0, clean and under noise at level 2."""
    return BenchmarkConfig(
        policy=PolicyPath(checkpoint),
        suites=["libero_object"],
        dimensions=["clean", "noise"],
        levels=[2],
        task_ids=[0],
        n_episodes=2,
        observation_size=64,
        output_dir=output_dir,
        method="tiny",
        **changes,
    )


def test_runner_logs_each_episode_survives_a_crash_and_resumes(checkpoint, tmp_path, monkeypatch):
    config = clean_and_noise(checkpoint, tmp_path / "run", episode_length=3)
    original = PolicyRunner.episode
    seeds = []

    def crash_on_the_third(self, env, env_cfg, seed):
        if len(seeds) == 2:
            raise RuntimeError("simulated crash")
        seeds.append(seed)
        return original(self, env, env_cfg, seed)

    monkeypatch.setattr(PolicyRunner, "episode", crash_on_the_third)
    with pytest.raises(RuntimeError, match="simulated crash"):
        run_benchmark(config)
    log = ResultLog(tmp_path / "run" / "episodes.jsonl")
    assert [r.key for r in log.read()] == [("libero_object", "clean", 0, 0, 0), ("libero_object", "clean", 0, 0, 1)]

    def counting(self, env, env_cfg, seed):
        seeds.append(seed)
        return original(self, env, env_cfg, seed)

    monkeypatch.setattr(PolicyRunner, "episode", counting)
    summary = run_benchmark(config)
    assert summary["episodes_run"] == 2 and summary["episodes_logged"] == 4
    assert seeds == [1000, 1001, 1000, 1001]  # episode k of every cell runs with seed + k
    assert {r.key for r in log.read()} >= {("libero_object", "noise", 2, 0, 0), ("libero_object", "noise", 2, 0, 1)}
    table = json.loads((tmp_path / "run" / "table.json").read_text())["tiny"]
    logged = log.read()
    for column, dimension in (("LIBERO", "clean"), ("Noise", "noise")):  # the table is the logged episodes' rate
        episodes = [r.success for r in logged if r.dimension == dimension]
        assert len(episodes) == 2 and table[column] == 100 * sum(episodes) / 2
    assert table["Camera"] is None  # no camera episode was run
    assert "| tiny |" in (tmp_path / "run" / "table.md").read_text()
    assert (tmp_path / "run" / "bars.png").stat().st_size > 0
    assert json.loads((tmp_path / "run" / "sources.json").read_text()) == {
        "LIBERO": {"LIBERO": 2},
        "Noise": {"procedural wrappers": 2},
    }
    assert run_benchmark(config)["episodes_run"] == 0  # all logged: nothing reruns
    assert (
        f"Checkpoints:\n- tiny: `{checkpoint.resolve()}` (files {checkpoint_digest(checkpoint)[:12]}, seed 1000)\n"
    ) in (tmp_path / "run" / "table.md").read_text()


def test_a_rerun_with_another_seed_or_checkpoint_is_refused_before_any_episode(checkpoint, tmp_path):
    config = BenchmarkConfig(
        policy=PolicyPath(checkpoint),
        suites=["libero_object"],
        dimensions=["clean"],
        task_ids=[0],
        n_episodes=1,
        observation_size=64,
        output_dir=tmp_path / "run",
        method="tiny",
    )
    claim_output(config.output_dir, run_record(config))
    with pytest.raises(
        ValueError,
        match=rf"^--output_dir={tmp_path / 'run'} holds the episodes of another run \(of "
        rf"{checkpoint.resolve()}: seed 1000 there, 7 now\); pass a new --output_dir$",
    ):
        run_benchmark(dataclasses.replace(config, seed=7))
    other = tmp_path / "other"
    shutil.copytree(checkpoint, other)
    (other / "config.json").write_text((other / "config.json").read_text() + "\n")  # another checkpoint's files
    with pytest.raises(
        ValueError,
        match=r"holds the episodes of another run \(of .*: checkpoint_digest '[0-9a-f]+' there, "
        r"'[0-9a-f]+' now\)",
    ):
        run_benchmark(dataclasses.replace(config, policy=PolicyPath(other)))
    moved = tmp_path / "moved"
    shutil.copytree(checkpoint, moved)  # the same checkpoint elsewhere: its episodes are still its own
    claim_output(config.output_dir, run_record(dataclasses.replace(config, policy=PolicyPath(moved))))


def test_a_log_of_unknown_origin_is_not_extended(checkpoint, tmp_path):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "episodes.jsonl").write_text('{"suite": "libero_object"}\n')
    config = BenchmarkConfig(policy=PolicyPath(checkpoint), output_dir=tmp_path / "run")
    with pytest.raises(
        ValueError,
        match=r"holds an episode log without run.json, so whose episodes they are is unknown; "
        r"pass a new --output_dir$",
    ):
        run_benchmark(config)


def test_episodes_start_from_the_init_state_first_init_state_plus_k(checkpoint, tmp_path, monkeypatch):
    from lerobot_gaussianwam.lerobot_internals import libero_init_state_id

    config = clean_and_noise(checkpoint, tmp_path / "run", first_init_state=20)
    started = []

    def where_it_starts(self, env, env_cfg, seed):
        started.append((libero_init_state_id(env.envs[0].unwrapped), getattr(env.envs[0], "episode", None), seed))
        return False

    monkeypatch.setattr(PolicyRunner, "episode", where_it_starts)
    assert run_benchmark(config)["episodes_run"] == 4
    # init state and perturbation draw 20 + k, seed 1000 + k; the log keeps episode k
    assert started == [(20, None, 1000), (21, None, 1001), (20, 20, 1000), (21, 21, 1001)]
    assert [r.key[-1] for r in ResultLog(tmp_path / "run" / "episodes.jsonl").read()] == [0, 1, 0, 1]
    with pytest.raises(
        ValueError,
        match=r"^--output_dir=.* holds the episodes of another run \(of .*: first_init_state 20 there, 0 now\); ",
    ):
        run_benchmark(dataclasses.replace(config, first_init_state=0))
    with pytest.raises(
        ValueError,
        match=r"^--first_init_state=49 and --n_episodes=2 need init states 49..50, but libero_object task 0 "
        r"has 50 \(0..49\)$",
    ):
        run_benchmark(dataclasses.replace(config, first_init_state=49, output_dir=tmp_path / "late"))
    assert ResultLog(tmp_path / "late" / "episodes.jsonl").read() == []  # refused before any episode


def test_a_run_record_from_before_first_init_state_reads_as_init_state_0(checkpoint, tmp_path):
    config = BenchmarkConfig(policy=PolicyPath(checkpoint), output_dir=tmp_path / "run")
    record = run_record(config)
    del record["first_init_state"]  # as run.json was written before the setting existed
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "run.json").write_text(json.dumps(record))
    claim_output(config.output_dir, run_record(config))  # its episodes are this run's
    with pytest.raises(ValueError, match=r"first_init_state 0 there, 3 now\); pass a new --output_dir$"):
        claim_output(config.output_dir, run_record(dataclasses.replace(config, first_init_state=3)))


def test_runner_runs_official_liberoplus_tasks_and_says_so(checkpoint, tmp_path):
    from lerobot_gaussianwam.envs.libero_plus import official_task_name

    config = BenchmarkConfig(
        policy=PolicyPath(checkpoint),
        suites=["libero_object"],
        dimensions=["camera", "light"],
        levels=[1],
        task_ids=[0],
        official_tasks=True,
        official_task_ids=[5],
        n_episodes=1,
        episode_length=2,
        observation_size=64,
        output_dir=tmp_path / "run",
        method="tiny",
    )
    assert config.cells() == [("libero_object", "camera", None), ("libero_object", "light", 1)]
    assert run_benchmark(config)["episodes_run"] == 2
    results = {r.dimension: r for r in ResultLog(tmp_path / "run" / "episodes.jsonl").read()}
    assert results["camera"].level is None and results["camera"].task == 5
    assert results["camera"].task_name == official_task_name("libero_object", "camera", 5)
    assert results["light"].level == 1
    sources = json.loads((tmp_path / "run" / "sources.json").read_text())
    assert sources == {"Camera": {"official LIBERO-Plus tasks": 1}, "Light": {"procedural wrappers": 1}}
    table = (tmp_path / "run" / "table.md").read_text()
    assert "- official LIBERO-Plus tasks: Camera" in table and "- procedural wrappers: Light" in table


def test_runner_refuses_unknown_suites_dimensions_and_levels():
    with pytest.raises(ValueError, match="unknown LIBERO suites"):
        BenchmarkConfig(suites=["libero_99"])
    with pytest.raises(ValueError, match="unknown dimensions"):
        BenchmarkConfig(dimensions=["weather"])
    with pytest.raises(ValueError, match="levels are 1..5"):
        BenchmarkConfig(levels=[0])
    with pytest.raises(ValueError, match="add --official_tasks=true"):
        BenchmarkConfig(official_task_ids=[0])
    with pytest.raises(ConfigError, match=r"^--n_episodes must be an integer >= 1, got 0$"):
        BenchmarkConfig(n_episodes=0)
