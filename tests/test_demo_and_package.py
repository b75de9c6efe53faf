import importlib.metadata
import subprocess
import sys
from pathlib import Path

from lerobot_gaussianwam.demo import DemoConfig, run_demo
from lerobot_gaussianwam.teacher.config import FitOptimConfig, TeacherConfig


def test_demo_writes_the_teacher_figure(tmp_path, capsys):
    config = DemoConfig(output_dir=tmp_path, image_size=112, teacher=TeacherConfig(optim=FitOptimConfig(steps=5)))
    path = run_demo(config)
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


def test_demo_cli_flags_parse():
    import draccus

    config = draccus.parse(DemoConfig, args=["--seed=3", "--teacher.optim.steps=7", "--output_dir=/tmp/x"])
    assert config.seed == 3 and config.teacher.optim.steps == 7 and config.output_dir == Path("/tmp/x")


def test_shipped_demo_config_is_the_defaults():
    import draccus

    root = Path(__file__).resolve().parents[1]
    config = draccus.parse(DemoConfig, config_path=str(root / "configs" / "teacher_demo.yaml"), args=[])
    assert config == DemoConfig()
