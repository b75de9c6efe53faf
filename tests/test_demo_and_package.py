import importlib.metadata
import subprocess
import sys
from pathlib import Path

import json
import re

import pytest

from lerobot_gaussianwam.config_errors import ConfigError
from lerobot_gaussianwam.demo import DemoConfig, run_pipeline, run_teacher_figure
from lerobot_gaussianwam.gaussian_field.config import FitOptimConfig, FitConfig


def test_demo_writes_the_teacher_figure(tmp_path, capsys):
    config = DemoConfig(output_dir=tmp_path, image_size=112, fit=FitConfig(optim=FitOptimConfig(steps=5)))
    path = run_teacher_figure(config)
    assert path == tmp_path / "teacher.png"
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(tmp_path.glob("*.tmp*"))
    out = capsys.readouterr().out
    assert "L_fit final" in out and "FastWAM token targets        1x7x14" in out and str(path) in out


def test_lerobot_discovers_the_installed_plugin_distribution():
    names = {d.metadata["Name"] for d in importlib.metadata.distributions()}
    assert "lerobot_policy_gaussianwam" in names
    # lerobot imports the distribution name as a module: it must be importable on its own.
    code = (
        "import logging, sys; from lerobot.utils.import_utils import register_third_party_plugins;"
        "register_third_party_plugins(); assert 'lerobot_gaussianwam' in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).parent)


def test_the_demo_runs_record_precompute_train_export_and_evaluate_at_a_small_size(tmp_path, capsys):
    config = DemoConfig(
        output_dir=tmp_path / "demo",
        image_size=112,
        fit=FitConfig(optim=FitOptimConfig(steps=5)),
        episodes=2,
        episode_length=6,
        camera_size=64,
        fit_steps=5,
        train_steps=2,
        batch_size=2,
        eval_episode_length=3,
    )
    outputs = run_pipeline(config)
    out = capsys.readouterr().out
    for number, stage in enumerate(["teacher", "record", "precompute", "train", "export", "evaluate"], start=1):
        assert f"=== [{number}/6] {stage} ===" in out
    assert "lerobot-train --policy.type=gaussianwam_fastwam --policy.preset=tiny" in out
    assert outputs["teacher figure"].read_bytes()[:4] == b"\x89PNG"
    assert list(outputs["Gaussian cache and its quality pictures"].glob("frame_*.png"))
    assert json.loads((outputs["trained checkpoint"] / "config.json").read_text())["type"] == "gaussianwam_fastwam"
    assert json.loads((outputs["exported plain FastWAM"] / "config.json").read_text())["type"] == "fastwam"
    table = outputs["results table"].read_text()
    assert table.startswith("| Method | LIBERO | Camera | Robot |")
    row = r"\| FastWAM \+ GaussianWAM \(tiny, demo\) \| [01]\.\d\d \| [01]\.\d\d \| (-- \| ){6}[01]\.\d\d \|"
    assert re.search(row, table), table
    for path in outputs.values():
        assert str(path) in out


def test_demo_refuses_unknown_stages(capsys):
    with pytest.raises(ConfigError, match=r"unknown demo stages \['deploy'\]; choose from \['teacher', 'record'"):
        DemoConfig(stages=["deploy"])
    with pytest.raises(ConfigError, match=r"^--train_steps must be an integer >= 1, got 0$"):
        DemoConfig(train_steps=0)
    from lerobot_gaussianwam.demo import main

    with pytest.raises(SystemExit) as exit_info:
        main(["--stages=[deploy]"])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err == (
        "lerobot-gaussianwam-demo: unknown demo stages ['deploy']; choose from "
        "['teacher', 'record', 'precompute', 'train', 'export', 'evaluate']\n"
    )


def test_every_command_line_is_installed_and_runs_its_main():
    scripts = {
        e.name: e
        for e in importlib.metadata.entry_points(group="console_scripts")
        if e.name.startswith("lerobot-gaussianwam")
    }
    assert sorted(scripts) == [
        "lerobot-gaussianwam-cosmos-convert",
        "lerobot-gaussianwam-cosmos-data",
        "lerobot-gaussianwam-cosmos-embed",
        "lerobot-gaussianwam-demo",
        "lerobot-gaussianwam-export",
        "lerobot-gaussianwam-inspect",
        "lerobot-gaussianwam-precompute",
        "lerobot-gaussianwam-record",
        "lerobot-gaussianwam-tabletop",
    ]
    for name, entry in scripts.items():
        main = entry.load()
        assert main.__name__ == "main" and (Path(sys.executable).parent / name).is_file(), name


def test_demo_cli_flags_parse():
    from lerobot_gaussianwam.commands import parse_command

    config = parse_command(
        "lerobot-gaussianwam-demo", DemoConfig, ["--seed=3", "--fit.optim.steps=7", "--output_dir=/tmp/x"]
    )
    assert config.seed == 3 and config.fit.optim.steps == 7 and config.output_dir == Path("/tmp/x")


def test_the_demo_hands_its_teacher_settings_to_its_pass(tmp_path):
    import dataclasses

    from lerobot_gaussianwam.commands import parse_command
    from lerobot_gaussianwam.demo import Paths, stage_commands
    from lerobot_gaussianwam.precompute import COMMAND, PrecomputeConfig

    flags = [
        "--fit.tau_alpha=0.001",
        "--fit.render.backend=reference",
        "--fit.render.eps2d=0.5",
        "--fit.optim.optimize_features=true",
        "--fit.geometry.mode=quantile",
        "--fit_steps=9",
    ]
    config = parse_command("lerobot-gaussianwam-demo", DemoConfig, flags)
    paths = Paths(tmp_path)
    (paths.dataset / "meta").mkdir(parents=True)
    (paths.dataset / "meta" / "info.json").write_text("{}")  # the pass checks its dataset is there
    (command,) = stage_commands(config, paths)["precompute"]
    fit = parse_command(COMMAND, PrecomputeConfig, command[1:]).fit
    assert fit == dataclasses.replace(config.fit, optim=dataclasses.replace(config.fit.optim, steps=9))
    assert (fit.render.backend, fit.render.eps2d, fit.tau_alpha, fit.optim.optimize_features) == (
        "reference",
        0.5,
        0.001,
        True,
    )


def test_shipped_demo_config_is_the_defaults():
    from lerobot_gaussianwam.commands import parse_command

    root = Path(__file__).resolve().parents[1]
    config = parse_command("lerobot-gaussianwam-demo", DemoConfig, [f"--config_path={root / 'configs' / 'demo.yaml'}"])
    assert config == DemoConfig()


def test_lerobots_preferred_video_decoder_loads_with_the_installed_ffmpeg():
    """The set-up installs the FFmpeg libraries torchcodec loads, so lerobot decodes videos
    with it instead of printing its loading traceback and falling back to pyav."""
    from lerobot.utils.import_utils import get_safe_default_video_backend

    assert get_safe_default_video_backend() == "torchcodec"


def test_a_video_dataset_decodes_alike_with_torchcodec_and_pyav_close_to_its_frames(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_gaussianwam.sim.tabletop_dataset import record_tabletop_dataset

    record_tabletop_dataset(tmp_path / "png", num_episodes=1, episode_length=4, image_size=64)
    record_tabletop_dataset(tmp_path / "mp4", num_episodes=1, episode_length=4, image_size=64, videos=True)
    assert sorted(p.name for p in (tmp_path / "mp4" / "videos").iterdir()) == [
        "observation.images.front",
        "observation.images.side",
    ]
    frames = LeRobotDataset("local/tabletop", root=tmp_path / "png")[2]
    decoded = {
        backend: LeRobotDataset("local/tabletop", root=tmp_path / "mp4", video_backend=backend)[2]
        for backend in ("torchcodec", "pyav")
    }
    for camera in ("observation.images.front", "observation.images.side"):
        torchcodec, pyav = decoded["torchcodec"][camera], decoded["pyav"][camera]
        assert torchcodec.shape == pyav.shape == frames[camera].shape == (3, 64, 64)
        assert (torchcodec - pyav).abs().max() <= 2 / 255  # one stream, two decoders
        assert (torchcodec - frames[camera]).abs().mean() < 0.03  # lossy AV1 of the same render


def test_the_teacher_bench_runs_where_lerobot_and_mujoco_are_absent(tmp_path, plane_observation):
    """GPU images hold PyTorch and little else: bench/cuda_check.sh runs the renderer's checks and
    the teacher bench there through bench/core_only.py, on a batch saved with --save_inputs."""
    from safetensors.torch import save_file

    saved = tmp_path / "batch.safetensors"
    save_file({name: getattr(plane_observation, name).contiguous() for name in vars(plane_observation)}, saved)
    without = (
        "import runpy, sys; sys.modules.update(lerobot=None, mujoco=None); sys.argv = sys.argv[1:];"
        "runpy.run_path(sys.argv[0], run_name='__main__')"
    )
    bench = [
        "bench/core_only.py",
        "bench/teacher_throughput.py",
        f"--inputs={saved}",
        "--batch_size=3",
        "--batches=1",
        "--steps=2",
        "--backends=reference",
    ]
    result = subprocess.run(
        [sys.executable, "-c", without, *bench],
        cwd=Path(__file__).parents[1],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr
    assert f"1 distinct samples of {saved} repeated to a batch of 3" in result.stdout
    assert "batch 3 samples x 2 views, grid 14, 64-D features, 2 steps" in result.stdout
    assert re.search(
        r"eager reference: median [\d.]+ s a batch, best [\d.]+ over 1 batches, [\d.]+ samples/s, "
        r"final fit loss \d\.\d{4}",
        result.stdout,
    ), result.stdout
