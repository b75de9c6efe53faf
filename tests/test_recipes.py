"""The paper's recipes in configs/: each parses with lerobot's (or the benchmark's) config
machinery, holds the paper's settings, and builds its policy at the tiny preset."""

import dataclasses
from pathlib import Path

import draccus
import pytest
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.configs.train import TrainPipelineConfig
from lerobot.policies.factory import get_policy_class

import lerobot_gaussianwam  # noqa: F401  (registers the plugin's policy types)
from lerobot_gaussianwam.commands import parse_command
from lerobot_gaussianwam.benchmark.runner import BenchmarkConfig
from lerobot_gaussianwam.policies.gaussianwam_fastwam.configuration_gaussianwam_fastwam import offline_preset_fields
from lerobot_gaussianwam.policies.tiny_wan import tiny_wan_components

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
FASTWAM = sorted(p.name for p in (CONFIGS / "train").glob("fastwam*.yaml"))
COSMOS = sorted(p.name for p in (CONFIGS / "train").glob("cosmos*.yaml"))
LIBERO_FEATURES = {
    "input_features": {
        "observation.images.image": PolicyFeature(FeatureType.VISUAL, (3, 224, 224)),
        "observation.images.image2": PolicyFeature(FeatureType.VISUAL, (3, 224, 224)),
        "observation.state": PolicyFeature(FeatureType.STATE, (8,)),
    },
    "output_features": {"action": PolicyFeature(FeatureType.ACTION, (7,))},
}


def parse_train(name: str, *overrides: str) -> TrainPipelineConfig:
    return draccus.parse(TrainPipelineConfig, config_path=str(CONFIGS / "train" / name), args=list(overrides))


def test_every_recipe_is_tested():
    assert len(FASTWAM) == 9 and len(COSMOS) == 2
    assert {p.name for p in (CONFIGS / "train").iterdir()} == set(FASTWAM + COSMOS)


@pytest.mark.parametrize("name", FASTWAM)
def test_the_fastwam_recipes_hold_the_papers_settings(name):
    cfg = parse_train(name)
    assert (cfg.steps, cfg.batch_size, cfg.use_policy_training_preset) == (70_000, 4, False)
    assert (cfg.optimizer.lr, cfg.optimizer.weight_decay) == (1e-4, 1e-2)
    assert cfg.scheduler.type == "cosine_decay_with_warmup" and cfg.scheduler.num_decay_steps == 70_000
    assert cfg.dataset.repo_id == "HuggingFaceVLA/libero"
    policy = cfg.policy
    if name == "fastwam_libero.yaml":
        assert policy.type == "fastwam"
        return
    assert policy.type == "gaussianwam_fastwam"
    assert (policy.lambda_sem, policy.lambda_depth, policy.lambda_alpha) == (0.01, 0.01, 0.005)
    weights = policy.distillation_weights
    expected = {
        "fastwam_g_libero_no_semantic.yaml": (False, True, True),
        "fastwam_g_libero_no_depth.yaml": (True, False, True),
        "fastwam_g_libero_no_alpha.yaml": (True, True, False),
        "fastwam_g_libero_direct_2d.yaml": (True, True, False),
    }.get(name, (True, True, True))
    assert (weights.use_semantic, weights.use_depth, weights.use_alpha) == expected
    layer = {"fastwam_g_libero_layer10.yaml": 10, "fastwam_g_libero_layer20.yaml": 20}.get(name, 30)
    assert policy.distill_layer_index + 1 == layer
    assert policy.distill_mode == ("direct_2d" if "direct_2d" in name else "gaussian")


@pytest.mark.parametrize("name", FASTWAM)
def test_the_fastwam_recipes_build_their_policy_at_the_tiny_size(name):
    policy_config = parse_train(name, "--policy.device=cpu").policy
    small = {**offline_preset_fields(policy_config.action_dim), "pretrained_path": None, **LIBERO_FEATURES}
    if policy_config.type == "gaussianwam_fastwam":
        small |= {"distill_layer": None, "base_weights": None}  # the tiny expert has 2 layers, not 30
    with tiny_wan_components():
        policy = get_policy_class(policy_config.type)(dataclasses.replace(policy_config, **small))
    assert sum(p.numel() for p in policy.parameters()) > 0
    assert hasattr(policy, "distill_heads") == (policy_config.type == "gaussianwam_fastwam")


@pytest.mark.parametrize("name", COSMOS)
def test_the_cosmos_recipes_hold_the_papers_settings_and_build_at_the_tiny_preset(name):
    cfg = parse_train(name, "--policy.device=cpu")
    assert (cfg.steps, cfg.batch_size) == (5000, 240)  # x 8 processes = 1920
    preset = cfg.policy.get_optimizer_preset()
    assert (preset.lr, preset.betas, preset.weight_decay) == (1e-4, (0.9, 0.99), 0.1)
    distilled = cfg.policy.type == "gaussianwam_cosmos"
    assert cfg.policy.image_augmentation  # both train with Cosmos Policy's augmentation
    assert cfg.policy.get_scheduler_preset().second_cycle_ratio == 0.06
    if distilled:
        assert cfg.policy.distill_layer_index == 27 and cfg.policy.lambda_alpha == 0.005
    tiny = parse_train(name, "--policy.device=cpu", "--policy.preset=tiny").policy
    policy = get_policy_class(tiny.type)(dataclasses.replace(tiny, **LIBERO_FEATURES))
    assert hasattr(policy, "distill_heads") == distilled


@pytest.mark.parametrize(
    "name, dimensions",
    [
        ("libero.yaml", ["clean"]),
        ("libero_plus.yaml", ["camera", "robot", "language", "light", "background", "noise", "layout"]),
    ],
)
def test_the_evaluation_recipes_parse_for_the_benchmark_runner(name, dimensions):
    config = parse_command(
        "run_benchmark", BenchmarkConfig, [f"--config_path={CONFIGS / 'eval' / name}", "--policy.path=outputs/x"]
    )
    assert config.policy.path == Path("outputs/x")
    assert config.suites == ["libero_spatial", "libero_object", "libero_goal", "libero_10"]
    assert config.dimensions == dimensions
    assert config.n_episodes == (50 if name == "libero.yaml" else 1)
    # LIBERO-Plus: one cell a suite for each official dimension, five levels for light and background
    assert len(config.cells()) == (4 if name == "libero.yaml" else 4 * (5 + 2 * 5))
