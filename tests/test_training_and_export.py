"""lerobot-train on a locally recorded tabletop dataset, resume, export, Hub upload content."""

import json
import os
import re
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from cli import BIN, lerobot_train, on_processes, run_cli
from passes import precompute_config

from lerobot_gaussianwam.distillation.export import export_plain_policy
from lerobot_gaussianwam.files import OUTPUT_MARKER, OutputRefused
from lerobot_gaussianwam.sim.tabletop_dataset import record_tabletop_dataset
from lerobot_gaussianwam.precompute import run_precompute


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory) -> Path:
    """A tabletop dataset with its cache, Gaussian and direct-2D targets, where training looks
    by default (<root>/gaussian_cache)."""
    root = tmp_path_factory.mktemp("data") / "tabletop"
    record_tabletop_dataset(root, num_episodes=2, episode_length=6)
    run_precompute(precompute_config(root, root / "gaussian_cache", steps=10, direct_2d=True, batch_size=6))
    return root


@pytest.fixture(scope="module")
def trained(dataset_root, tmp_path_factory) -> tuple[Path, str]:
    """Trained in bf16 autocast: FastWAM's config has no ``dtype``, so lerobot-train's mixed
    precision follows ``use_amp`` (bf16, torch's autocast type on a CPU)."""
    output = tmp_path_factory.mktemp("train") / "run"
    result = lerobot_train(
        ["--policy.type=gaussianwam_fastwam", "--policy.preset=tiny", "--policy.use_amp=true"],
        "local/tabletop",
        dataset_root,
        output,
        steps=2,
        cwd=dataset_root.parent,
    )
    return output, result.stdout + result.stderr


def test_recorded_dataset_has_cameras_state_actions_and_targets(dataset_root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_gaussianwam.cache import GaussianCache

    dataset = LeRobotDataset("local/tabletop", root=dataset_root)
    assert dataset.num_episodes == 2 and len(dataset) == 12
    frame = dataset[3]
    assert frame["observation.images.front"].shape == (3, 224, 224)
    cache = GaussianCache(dataset_root / "gaussian_cache")
    gaussian, direct = cache.lookup(torch.tensor([3])), cache.lookup(torch.tensor([3]), direct=True)
    assert gaussian["semantic"].shape == direct["semantic"].shape == (1, 1, 7, 14, 64)
    # Both target sets are valid on the same geometry, the Gaussian one only where covered.
    assert (gaussian["valid"] <= direct["valid"]).all()
    assert 0.3 < gaussian["valid"].float().mean() < 1.0
    # The pusher moves the box along the push (the action's x, y) in each episode.
    for first, last in ((0, 5), (6, 11)):
        moved = dataset[last]["observation.state"][:2] - dataset[first]["observation.state"][:2]
        assert moved.norm() > 0.05
        assert torch.nn.functional.cosine_similarity(moved, dataset[first]["action"][:2], dim=0) > 0.7


def inspect_main(args: list[str], capsys) -> tuple[int, str]:
    from lerobot_gaussianwam.inspection import main

    try:
        main(args)
    except SystemExit as exit_info:
        return exit_info.code, capsys.readouterr().err
    return 0, capsys.readouterr().out


def test_inspect_pictures_sampled_frames_with_their_targets_as_training_sees_them(dataset_root, tmp_path, capsys):
    from PIL import Image

    output = tmp_path / "inspect"
    code, out = inspect_main(
        [
            "--policy.type=gaussianwam_fastwam",
            "--policy.preset=tiny",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            "--dataset.repo_id=local/tabletop",
            f"--dataset.root={dataset_root}",
            f"--output_dir={output}",
            "--samples=2",
            "--seed=3",
        ],
        capsys,
    )
    assert code == 0
    summary = json.loads((output / "inspection.json").read_text())
    frames = summary["frames"]
    assert summary["pictures"] == [f"frame_{i:06d}.png" for i in frames]
    assert f"2 pictures of frames {frames} in {output}/" in out
    with Image.open(output / summary["pictures"][0]) as picture:
        width, height = picture.size
    assert width > 1000 and height > 150  # five panels a row, one row a view
    expected = torch.randperm(12, generator=torch.Generator().manual_seed(3))[:2].sort().values.tolist()
    assert frames == expected  # drawn from the whole dataset with --seed, so a rerun pictures the same


def test_the_overlay_draws_the_direct_2d_maps_without_a_coverage_panel(tmp_path):
    from PIL import Image

    from lerobot_gaussianwam.gaussian_field.layout import TokenLayout
    from lerobot_gaussianwam.figures import save_target_overlay, view_targets

    layout = TokenLayout("two", ((0, 1),), (4, 4))
    g = torch.Generator().manual_seed(0)
    targets = {
        "semantic": torch.randn(1, 1, 4, 8, 5, generator=g),
        "depth": torch.rand(1, 1, 4, 8, generator=g),
        "alpha": torch.rand(1, 1, 4, 8, generator=g),
        "valid": torch.rand(1, 1, 4, 8, generator=g) > 0.3,
    }
    maps = view_targets(targets, layout, 0)
    assert torch.equal(maps["depth"][1], targets["depth"][0, 0, :, 4:])  # view 1: the right half of the frame
    images = torch.zeros(2, 32, 32, 3, dtype=torch.uint8).numpy()
    widths = []
    for name, chosen in (("gaussian", maps), ("direct", {k: v for k, v in maps.items() if k != "alpha"})):
        save_target_overlay(tmp_path / f"{name}.png", images, **chosen)
        with Image.open(tmp_path / f"{name}.png") as picture:
            widths.append(picture.size[0])
    assert widths[1] < 0.9 * widths[0]  # four panels instead of five


def test_inspect_refuses_a_policy_without_targets_before_reading_the_dataset(tmp_path, capsys):
    code, err = inspect_main(
        [
            "--policy.type=gaussianwam_fastwam",
            "--policy.preset=tiny",
            "--policy.lambda_g=0",
            "--policy.push_to_hub=false",
            "--dataset.repo_id=local/none",
            f"--dataset.root={tmp_path / 'none'}",
            f"--output_dir={tmp_path / 'inspect'}",
        ],
        capsys,
    )
    assert code == 2
    assert err.strip() == (
        "lerobot-gaussianwam-inspect: distillation is off for this policy (every distillation loss is "
        "switched off or lambda_g is 0): there are no targets to picture"
    )
    assert not (tmp_path / "inspect").exists() and not (tmp_path / "none").exists()
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    code, err = inspect_main(
        [
            "--policy.type=gaussianwam_fastwam",
            "--policy.preset=tiny",
            "--dataset.repo_id=local/none",
            f"--dataset.root={tmp_path / 'none'}",
            f"--output_dir={mine}",
        ],
        capsys,
    )
    assert code == 2 and err.startswith(
        f"lerobot-gaussianwam-inspect: --output_dir={mine} already exists and is not written by this package"
    )
    assert (mine / "notes.txt").read_text() == "keep" and not (tmp_path / "none").exists()  # refused before any work


def test_lerobot_train_logs_the_distillation_losses_and_saves_a_checkpoint(trained):
    output, log = trained
    for name in ("loss_sem:", "loss_depth:", "loss_alpha:", "gaussian_valid_fraction:", "step:2 "):
        assert name in log, name
    checkpoint = output / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((checkpoint / "config.json").read_text())
    assert config["type"] == "gaussianwam_fastwam" and config["use_amp"] is True
    assert re.search(r"step:2 .* loss:\d+\.\d+ ", log), log[-2000:]  # a finite loss in bf16
    from safetensors import safe_open

    with safe_open(checkpoint / "model.safetensors", "pt") as f:
        keys = list(f.keys())
    assert any(k.startswith("distill_heads.") for k in keys) and any(k.startswith("model.mot.") for k in keys)


def test_resume_continues_from_the_checkpoint(trained, dataset_root):
    output, _ = trained
    config = output / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    result = run_cli(
        [str(BIN / "lerobot-train"), f"--config_path={config}", "--resume=true", "--steps=3"],
        cwd=dataset_root.parent,
        in_process=True,
    )
    log = result.stdout + result.stderr
    assert "step:3 " in log and "step:1 " not in log and "step:2 " not in log


@pytest.fixture(scope="module")
def trained_on_two_processes(dataset_root, tmp_path_factory) -> tuple[Path, str, str]:
    """torchrun, 2 CPU processes at batch 2 each, without the alpha term: 3 steps saved at 2
    and 3, then a resume from step 2 to 3 (it writes step 3 again)."""
    output = tmp_path_factory.mktemp("ddp") / "run"
    flags = ["--policy.type=gaussianwam_fastwam", "--policy.preset=tiny", "--policy.use_alpha_loss=false"]
    whole = lerobot_train(
        flags, "local/tabletop", dataset_root, output, steps=3, cwd=dataset_root.parent, processes=2, save_freq=2
    )
    step_2 = output / "checkpoints" / "000002" / "pretrained_model"
    shutil.copytree(output / "checkpoints" / "000003", output.parent / "uninterrupted_000003")
    resumed = run_cli(
        [
            *on_processes(2),
            str(BIN / "lerobot-train"),
            f"--config_path={step_2 / 'train_config.json'}",
            "--resume=true",
        ],
        cwd=dataset_root.parent,
    )
    return output, whole.stdout + whole.stderr, resumed.stdout + resumed.stderr


def logged_step(log: str, step: int) -> dict[str, float]:
    line = next(line for line in log.splitlines() if f"step:{step} " in line and " loss:" in line)
    return {name: float(value) for name, value in re.findall(r"(\w+):(-?\d+\.\d+)(?=\s|$)", line)}


def test_two_processes_train_with_a_switched_off_term_save_and_resume(trained_on_two_processes):
    from safetensors.torch import load_file

    output, whole, resumed = trained_on_two_processes
    assert "Effective batch size: 2 x 2 = 4" in whole
    assert "step:3 smpl:12 " in whole and "step:3 smpl:12 " in resumed and "step:1 " not in resumed
    weights = {
        2: load_file(output / "checkpoints" / "000002" / "pretrained_model" / "model.safetensors"),
        3: load_file(output.parent / "uninterrupted_000003" / "pretrained_model" / "model.safetensors"),
    }
    alpha = [key for key in weights[2] if key.startswith("distill_heads.alpha.")]
    semantic = [key for key in weights[2] if key.startswith("distill_heads.semantic.")]
    assert alpha and semantic
    # The switched-off head had no gradient on either process (DDP did not wait for one): AdamW left it as it was.
    assert all(torch.equal(weights[2][key], weights[3][key]) for key in alpha)
    assert not all(torch.equal(weights[2][key], weights[3][key]) for key in semantic)
    # The resumed step 3 starts from step 2's weights on the same frames as the uninterrupted one: the same L_G terms,
    # reduced over both processes' frames. (The base's noise is drawn again after a resume, so its loss differs.)
    terms = ("loss_sem", "loss_depth", "gaussian_valid_fraction", "loss_gaussian")
    assert {t: logged_step(resumed, 3)[t] for t in terms} == {t: logged_step(whole, 3)[t] for t in terms}


def test_export_gives_a_plain_fastwam_that_acts_identically(trained, tmp_path):
    from lerobot.policies.fastwam.modeling_fastwam import FastWAMPolicy

    from lerobot_gaussianwam.policies.gaussianwam_fastwam.modeling_gaussianwam_fastwam import GaussianWamFastWamPolicy
    from lerobot_gaussianwam.policies.tiny_wan import tiny_wan_components

    checkpoint = trained[0] / "checkpoints" / "last" / "pretrained_model"
    exported = export_plain_policy(checkpoint, tmp_path / "fastwam")
    # The preprocessor without its targets step (before the normalizer): the normalizer's state is step 3's, not 4's.
    assert (checkpoint / "policy_preprocessor_step_4_normalizer_processor.safetensors").is_file()
    assert sorted(p.name for p in exported.iterdir()) == sorted(
        [OUTPUT_MARKER, "README.md", "config.json", "model.safetensors", "policy_preprocessor.json"]
        + ["policy_preprocessor_step_3_normalizer_processor.safetensors"]
        + [p.name for p in checkpoint.glob("policy_postprocessor*")]
    )
    assert not list(tmp_path.glob(".fastwam*")), "no staging folder may be left behind"
    trained_policy = GaussianWamFastWamPolicy.from_pretrained(checkpoint)
    with tiny_wan_components():
        plain = FastWAMPolicy.from_pretrained(exported, strict=True)
    assert type(plain.config).__name__ == "FastWAMConfig"
    g = torch.Generator().manual_seed(0)
    obs = {
        "observation.images.front": torch.rand(1, 3, 224, 224, generator=g),
        "observation.images.side": torch.rand(1, 3, 224, 224, generator=g),
        "observation.state": torch.randn(1, 8, generator=g),
        "task": ["push the red box"],
    }
    assert torch.equal(plain.predict_action_chunk(obs), trained_policy.predict_action_chunk(obs))
    assert plain.config.use_amp is True  # lerobot-eval evaluates the export in the precision it was trained in
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert torch.equal(plain.predict_action_chunk(obs), trained_policy.predict_action_chunk(obs))
    heads = sum(p.numel() for p in trained_policy.distill_heads.parameters())
    assert sum(p.numel() for p in plain.parameters()) == sum(p.numel() for p in trained_policy.parameters()) - heads


def tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_export_replaces_only_an_earlier_export_and_refuses_anything_else_untouched(trained, tmp_path, capsys):
    checkpoint = trained[0] / "checkpoints" / "last" / "pretrained_model"
    run_before = tree(trained[0])
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    (tmp_path / "file").write_text("keep me too")
    from lerobot_gaussianwam.distillation.export import main

    with pytest.raises(SystemExit) as exit_info:  # the training run's own directory, from the command line
        main([f"--policy.path={checkpoint}", f"--output_dir={trained[0]}"])
    assert exit_info.value.code == 2 and capsys.readouterr().err.startswith(
        f"lerobot-gaussianwam-export: --output_dir={trained[0]} already exists and is not written by this package as "
        "a plain policy export ("
    )
    for output, message in (
        (
            mine,
            f"--output_dir={mine} already exists and is not written by this package as a plain policy export "
            "(1 files: notes.txt); pass a new directory, or remove it yourself",
        ),
        (tmp_path / "file", f"--output_dir={tmp_path / 'file'} is a file, not a directory: pass a new directory"),
        (Path("."), "--output_dir=. already exists and is not written by this package as a plain policy export"),
    ):
        with pytest.raises(OutputRefused, match=f"^{re.escape(message)}"):
            export_plain_policy(checkpoint, output)
    assert tree(trained[0]) == run_before  # the training run lost nothing
    assert (mine / "notes.txt").read_text() == "keep me" and (tmp_path / "file").read_text() == "keep me too"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "mine"]  # nothing staged, nothing moved aside
    first = tree(export_plain_policy(checkpoint, tmp_path / "export"))
    (tmp_path / "export" / "model.safetensors").write_bytes(b"stale")
    export_plain_policy(checkpoint, tmp_path / "export")  # an earlier export of its own is replaced whole
    assert tree(tmp_path / "export") == first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["export", "file", "mine"]


def test_exports_are_readable_by_others_as_the_umask_says(trained, tmp_path):
    old = os.umask(0o022)
    try:
        exported = export_plain_policy(trained[0] / "checkpoints" / "last" / "pretrained_model", tmp_path / "fastwam")
    finally:
        os.umask(old)
    assert stat.S_IMODE(exported.stat().st_mode) == 0o755
    assert {stat.S_IMODE(p.stat().st_mode) for p in exported.iterdir()} == {0o644}


def test_exported_config_decodes_without_the_plugin(trained, tmp_path):
    exported = export_plain_policy(trained[0] / "checkpoints" / "last" / "pretrained_model", tmp_path / "fastwam")
    code = (
        "import sys; import lerobot.policies; from lerobot.configs import PreTrainedConfig;"
        f"c = PreTrainedConfig.from_pretrained({str(exported)!r});"
        "assert type(c).__name__ == 'FastWAMConfig', type(c);"
        "assert not any(m.startswith('lerobot_gaussianwam') for m in sys.modules), 'plugin imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=tmp_path)


def test_export_refuses_a_checkpoint_that_is_not_gaussianwam(trained, tmp_path, capsys):
    from lerobot_gaussianwam.distillation.export import main

    exported = export_plain_policy(trained[0] / "checkpoints" / "last" / "pretrained_model", tmp_path / "fastwam")
    with pytest.raises(SystemExit) as exit_info:
        main([f"--policy.path={exported}", f"--output_dir={tmp_path / 'again'}"])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err == (
        f"lerobot-gaussianwam-export: {exported} is a 'fastwam' checkpoint, not a gaussianwam_cosmos or "
        "gaussianwam_fastwam one: nothing to export\n"
    )
    assert not (tmp_path / "again").exists()


def test_hub_push_uploads_weights_configs_and_a_card_that_says_how_it_was_trained(trained, offline_hub):
    from lerobot.configs.train import TrainPipelineConfig

    from lerobot_gaussianwam.policies.gaussianwam_fastwam.modeling_gaussianwam_fastwam import GaussianWamFastWamPolicy

    checkpoint = trained[0] / "checkpoints" / "last" / "pretrained_model"
    policy = GaussianWamFastWamPolicy.from_pretrained(checkpoint)
    policy.config.repo_id = "someone/gaussianwam-tabletop"
    cfg = TrainPipelineConfig.from_pretrained(checkpoint)
    policy.push_model_to_hub(cfg)
    assert {"config.json", "model.safetensors", "train_config.json", "README.md"} <= set(offline_hub)
    card = offline_hub["README.md"].decode()
    assert "## GaussianWAM distillation" in card
    assert "lambda_sem=0.01, lambda_depth=0.01, lambda_alpha=0.005" in card
    assert "video-expert layer 2 of 2" in card and "lerobot-gaussianwam-export" in card
