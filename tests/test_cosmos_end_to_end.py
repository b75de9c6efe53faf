"""gaussianwam_cosmos end to end: a LIBERO dataset recorded here, the pass for the cosmos
layout, lerobot-train with the distillation losses, resume, export, lerobot-eval on LIBERO
and LIBERO-Plus, the benchmark runner and the Hub card."""

import json
import re
import shutil
import sys
from pathlib import Path

import pytest
import torch
from cli import BIN, LIBERO_EPISODE_LENGTH, lerobot_train, on_processes, run_cli

from lerobot_gaussianwam.distillation.export import export_plain_policy


@pytest.fixture(scope="module")
def dataset_root(libero_object_recording, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("libero") / "libero_object_sim"
    shutil.copytree(libero_object_recording, root)
    run_cli(
        [
            str(BIN / "lerobot-gaussianwam-precompute"),
            "--dataset.repo_id=local/libero",
            f"--dataset.root={root}",
            "--policy.type=gaussianwam_cosmos",
            "--policy.preset=tiny",
            "--fit.optim.steps=5",
            "--batch_size=8",
        ],
        cwd=root.parent,
        in_process=True,
    )
    return root


@pytest.fixture(scope="module")
def trained(dataset_root, tmp_path_factory) -> tuple[Path, str]:
    """Trained in bf16 autocast, as on a GPU by default (lerobot-train reads --policy.dtype), on
    2 CPU processes under torchrun as on a machine's GPUs, each running the targets step on its batch."""
    output = tmp_path_factory.mktemp("train") / "run"
    result = lerobot_train(
        ["--policy.type=gaussianwam_cosmos", "--policy.preset=tiny", "--policy.dtype=bfloat16"],
        "local/libero",
        dataset_root,
        output,
        steps=2,
        cwd=dataset_root.parent,
        processes=2,
    )
    return output, result.stdout + result.stderr


def checkpoint_of(trained) -> Path:
    return trained[0] / "checkpoints" / "last" / "pretrained_model"


def test_the_cache_is_on_the_cosmos_layout(dataset_root):
    from lerobot_gaussianwam.cache import GaussianCache

    cache = GaussianCache(dataset_root / "gaussian_cache")
    assert cache.manifest.layout["name"] == "cosmos"
    assert cache.manifest.layout["cameras"] == ["observation.images.image2", "observation.images.image"]
    targets = cache.lookup(torch.arange(2 * LIBERO_EPISODE_LENGTH))
    assert targets["semantic"].shape == (2 * LIBERO_EPISODE_LENGTH, 2, 14, 14, 64)
    assert 0.3 < targets["valid"].float().mean() <= 1.0


def test_inspect_pictures_the_augmented_views_of_cosmos_g_with_their_targets(dataset_root, tmp_path, capsys):
    from PIL import Image

    from test_training_and_export import inspect_main

    output = tmp_path / "inspect"
    code, out = inspect_main(
        [
            "--policy.type=gaussianwam_cosmos",
            "--policy.preset=tiny",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            "--dataset.repo_id=local/libero",
            f"--dataset.root={dataset_root}",
            f"--output_dir={output}",
            "--samples=1",
        ],
        capsys,
    )
    assert code == 0, out
    summary = json.loads((output / "inspection.json").read_text())
    assert summary["policy"] == "gaussianwam_cosmos" and len(summary["frames"]) == 1
    with Image.open(output / summary["pictures"][0]) as picture:
        width, height = picture.size
    assert width > 1000 and height > 400  # two views (wrist, agentview) of five panels


def test_rollouts_of_the_trained_policy_are_recorded_with_its_actions_and_their_success_flags(
    trained, dataset_root, tmp_path
):
    from lerobot.datasets.dataset_tools import merge_datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies import make_pre_post_processors

    from lerobot_gaussianwam.policies.cosmos_policy.rollouts import FAILURE_ROLLOUT, episode_kinds

    from lerobot_gaussianwam.policies.gaussianwam_cosmos.modeling_gaussianwam_cosmos import GaussianWamCosmosPolicy

    checkpoint, output = checkpoint_of(trained), tmp_path / "rollouts"
    run_cli(
        [
            str(BIN / "lerobot-gaussianwam-record"),
            "--env.task=libero_object",
            "--env.task_ids=[0]",
            "--num_episodes=1",
            "--episode_length=3",
            "--image_size=64",
            "--controller=policy",
            f"--policy.path={checkpoint}",
            "--policy.device=cpu",
            "--sim_channels=false",
            f"--dataset.root={output}",
        ],
        cwd=tmp_path,
    )
    dataset = LeRobotDataset("local/libero", root=output)
    assert dataset.meta.total_frames == 3
    frame = dataset[0]
    assert (frame["episode.rollout"].item(), frame["episode.success"].item()) == (1.0, 0.0)  # 3 steps: a failure
    # the stored action is the policy's own on the stored observation (the first of its chunk)
    policy = GaussianWamCosmosPolicy.from_pretrained(checkpoint).eval()
    preprocessor, postprocessor = make_pre_post_processors(policy.config, pretrained_path=checkpoint)
    observation = {
        key: frame[key][None] for key in ("observation.images.image", "observation.images.image2", "observation.state")
    } | {"task": [frame["task"]]}
    with torch.inference_mode():
        action = postprocessor(policy.select_action(preprocessor(observation)))
    torch.testing.assert_close(action[0], frame["action"], rtol=1e-4, atol=1e-4)
    # the scripted recording and the rollouts merge with lerobot's own tool into the one dataset the recipe reads
    demonstrations = LeRobotDataset("local/libero", root=dataset_root)
    merged = merge_datasets([demonstrations, dataset], "local/mix", output_dir=tmp_path / "mix")
    assert merged.meta.total_frames == demonstrations.meta.total_frames + 3
    kinds = episode_kinds(merged.meta)
    assert kinds.tolist() == [*episode_kinds(demonstrations.meta).tolist(), FAILURE_ROLLOUT]


def test_lerobot_train_logs_the_distillation_losses_and_saves_a_checkpoint(trained):
    _, log = trained
    assert "Effective batch size: 2 x 2 = 4" in log
    for name in ("loss_sem:", "loss_depth:", "loss_alpha:", "loss_action:", "loss_value:", "step:2 smpl:8 "):
        assert name in log, name
    checkpoint = checkpoint_of(trained)
    config = json.loads((checkpoint / "config.json").read_text())
    assert config["type"] == "gaussianwam_cosmos" and config["dtype"] == "bfloat16"
    assert re.search(r"step:2 .* loss:\d+\.\d+ ", log), log[-2000:]  # a finite loss in bf16
    steps = [s["registry_name"] for s in json.loads((checkpoint / "policy_preprocessor.json").read_text())["steps"]]
    assert "gaussianwam_targets" in steps and "cosmos_value" in steps
    from safetensors import safe_open

    with safe_open(checkpoint / "model.safetensors", "pt") as f:
        keys = list(f.keys())
    assert any(k.startswith("distill_heads.") for k in keys) and any(k.startswith("transformer.") for k in keys)
    assert not any(k.startswith(("vae", "_frozen")) for k in keys)  # the frozen VAE and T5 are not saved


def test_resume_continues_from_the_checkpoint(trained, dataset_root):
    config = checkpoint_of(trained) / "train_config.json"
    result = run_cli(
        [*on_processes(2), str(BIN / "lerobot-train"), f"--config_path={config}", "--resume=true", "--steps=3"],
        cwd=dataset_root.parent,
    )
    log = result.stdout + result.stderr
    assert "step:3 smpl:12 " in log and "step:1 " not in log


@pytest.fixture(scope="module")
def exported(trained, tmp_path_factory) -> Path:
    return export_plain_policy(checkpoint_of(trained), tmp_path_factory.mktemp("export") / "cosmos_policy")


def test_the_export_is_a_plain_cosmos_policy_that_acts_bitwise_like_the_checkpoint(trained, exported):
    from lerobot_gaussianwam.policies.cosmos_policy.modeling_cosmos_policy import CosmosPolicy
    from lerobot_gaussianwam.policies.gaussianwam_cosmos.modeling_gaussianwam_cosmos import GaussianWamCosmosPolicy

    assert json.loads((exported / "config.json").read_text())["type"] == "cosmos_policy"
    steps = [s["registry_name"] for s in json.loads((exported / "policy_preprocessor.json").read_text())["steps"]]
    assert "gaussianwam_targets" not in steps
    trained_policy = GaussianWamCosmosPolicy.from_pretrained(checkpoint_of(trained))
    plain = CosmosPolicy.from_pretrained(exported, strict=True)
    assert type(plain) is CosmosPolicy
    g = torch.Generator().manual_seed(0)
    obs = {
        "observation.images.image": torch.rand(1, 3, 64, 64, generator=g),
        "observation.images.image2": torch.rand(1, 3, 64, 64, generator=g),
        "observation.state": torch.rand(1, 8, generator=g) * 2 - 1,
        "task": ["pick up the alphabet soup and place it in the basket"],
    }
    assert torch.equal(plain.predict_action_chunk(obs), trained_policy.predict_action_chunk(obs))
    with torch.autocast("cpu", dtype=torch.bfloat16):  # and under the precision it was trained in
        assert torch.equal(plain.predict_action_chunk(obs), trained_policy.predict_action_chunk(obs))
    heads = sum(p.numel() for p in trained_policy.distill_heads.parameters())
    assert sum(p.numel() for p in plain.parameters()) == sum(p.numel() for p in trained_policy.parameters()) - heads


def eval_args(policy: Path, output: Path, env: list[str]) -> list[str]:
    return [
        str(BIN / "lerobot-eval"),
        f"--policy.path={policy}",
        "--policy.device=cpu",
        *env,
        "--env.task=libero_object",
        "--env.task_ids=[0]",
        f"--env.episode_length={LIBERO_EPISODE_LENGTH}",
        "--env.observation_height=64",
        "--env.observation_width=64",
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        f"--output_dir={output}",
    ]


def test_lerobot_eval_runs_the_trained_checkpoint_on_libero(trained, tmp_path):
    run_cli(eval_args(checkpoint_of(trained), tmp_path / "eval", ["--env.type=libero"]), cwd=tmp_path)
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1


def test_lerobot_eval_runs_the_export_on_a_perturbed_libero(exported, tmp_path):
    env = ["--env.type=libero_perturbed", "--env.perturbation=camera", "--env.level=2"]
    run_cli(eval_args(exported, tmp_path / "eval", env), cwd=tmp_path)
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1


def test_the_benchmark_runner_takes_the_export(exported, tmp_path):
    result = run_cli(
        [
            sys.executable,
            "eval/run_benchmark.py",
            f"--policy.path={exported}",
            "--suites=[libero_object]",
            "--dimensions=[clean,noise]",
            "--levels=[1]",
            "--task_ids=[0]",
            "--n_episodes=1",
            f"--episode_length={LIBERO_EPISODE_LENGTH}",
            "--observation_size=64",
            f"--output_dir={tmp_path / 'bench'}",
            "--method=Cosmos Policy + GaussianWAM",
        ],
        cwd=Path(__file__).parents[1],
    )
    assert "2 episodes run, 2 logged" in result.stdout
    assert "Cosmos Policy + GaussianWAM" in (tmp_path / "bench" / "table.md").read_text()


def test_hub_push_carries_the_card_section(trained, offline_hub):
    from lerobot.configs.train import TrainPipelineConfig

    from lerobot_gaussianwam.policies.gaussianwam_cosmos.modeling_gaussianwam_cosmos import GaussianWamCosmosPolicy

    checkpoint = checkpoint_of(trained)
    policy = GaussianWamCosmosPolicy.from_pretrained(checkpoint)
    policy.config.repo_id = "someone/gaussianwam-cosmos-libero"
    policy.push_model_to_hub(TrainPipelineConfig.from_pretrained(checkpoint))
    assert {"config.json", "model.safetensors", "train_config.json", "README.md"} <= set(offline_hub)
    card = offline_hub["README.md"].decode()
    assert "This Cosmos Policy (`tiny` preset) was trained with GaussianWAM" in card
    assert "DiT block 2 of 2" in card and "2 x 14x14 token grid" in card
    assert "`observation.images.image2`, `observation.images.image`" in card


def test_plain_cosmos_policy_trains_with_lerobot_train_with_its_augmentation(dataset_root, tmp_path):
    result = lerobot_train(
        ["--policy.type=cosmos_policy", "--policy.preset=tiny"],
        "local/libero",
        dataset_root,
        tmp_path / "run",
        steps=1,
        cwd=tmp_path,
    )
    log = result.stdout + result.stderr
    assert "loss_action:" in log and "loss_sem:" not in log
    config = json.loads((tmp_path / "run" / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text())
    assert config["type"] == "cosmos_policy" and config["image_augmentation"] is True


def test_the_datasets_instructions_are_embedded_once_for_the_policy_to_read(dataset_root, tmp_path, capsys):
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from safetensors.torch import load_file

    from lerobot_gaussianwam.policies.cosmos_policy.components import TINY_DIT, tiny_text_encoder

    output = tmp_path / "embeddings.safetensors"
    result = run_cli(
        [
            str(BIN / "lerobot-gaussianwam-cosmos-embed"),
            "--dataset.repo_id=local/libero",
            f"--dataset.root={dataset_root}",
            "--preset=tiny",
            f"--output={output}",
        ],
        cwd=tmp_path,
    )
    assert f"wrote the embeddings of local/libero's instructions to {output}" in result.stdout
    embeddings = load_file(output)
    tasks = list(LeRobotDatasetMetadata("local/libero", root=dataset_root).tasks.index)
    assert sorted(embeddings) == sorted(tasks)
    torch.testing.assert_close(embeddings[tasks[0]], tiny_text_encoder(TINY_DIT["text_embed_dim"])([tasks[0]])[0])
    from lerobot_gaussianwam.policies.cosmos_policy.embed_instructions import main

    with pytest.raises(SystemExit) as exit_info:
        main(
            [
                "--dataset.repo_id=local/libero",
                f"--dataset.root={tmp_path / 'nowhere'}",
                "--preset=tiny",
                f"--output={output}",
            ]
        )
    assert exit_info.value.code == 2
    assert (
        capsys.readouterr().err == f"lerobot-gaussianwam-cosmos-embed: there is no dataset at {tmp_path / 'nowhere'}\n"
    )
