"""The gaussianwam_targets processor step: cached targets joined to training batches of any policy."""

import json
import shutil
from pathlib import Path

import pytest
import torch
from cli import BIN, lerobot_train, run_cli

from lerobot.configs import PreTrainedConfig
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot.processor import DeviceProcessorStep, PolicyProcessorPipeline

from lerobot_gaussianwam.cache import (
    CacheError,
    CacheManifest,
    GaussianCache,
    save_manifest,
    shard_tensors,
    write_shard,
)
from lerobot_gaussianwam.distillation import DIRECT_TARGET_KEYS, TARGET_KEYS
from lerobot_gaussianwam.distillation.export import export_plain_policy
from lerobot_gaussianwam.distillation.processor import GaussianTargetsStep, insert_targets_step
from lerobot_gaussianwam.policies.gaussianwam_fastwam.configuration_gaussianwam_fastwam import GaussianWamFastWamConfig
from lerobot_gaussianwam.precompute import DatasetArgs, PrecomputeConfig, run_precompute
from lerobot_gaussianwam.sim.tabletop_dataset import record_tabletop_dataset
from lerobot_gaussianwam.gaussian_field.config import FitOptimConfig, FitConfig
from lerobot_gaussianwam.gaussian_field.targets import TargetMaps

REPO_ID = "local/tabletop"


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory) -> Path:
    """A tabletop dataset with its cache where the policy looks by default: <root>/gaussian_cache."""
    root = tmp_path_factory.mktemp("data") / "tabletop"
    record_tabletop_dataset(root, num_episodes=2, episode_length=5)
    run_precompute(
        PrecomputeConfig(
            dataset=DatasetArgs(repo_id=REPO_ID, root=root),
            batch_size=5,
            shard_size=4,
            policy=GaussianWamFastWamConfig(preset="tiny", device="cpu"),
            fit=FitConfig(optim=FitOptimConfig(steps=3)),
        )
    )
    return root


def first_batch(root: Path, batch_size: int = 3, action_steps: int | None = None) -> dict:
    delta = {"action": [i / 10 for i in range(action_steps)]} if action_steps else None
    dataset = LeRobotDataset(REPO_ID, root=root, delta_timestamps=delta)
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, shuffle=True, generator=torch.Generator().manual_seed(0)
    )
    return next(iter(loader))


def training_preprocessor(root: Path):
    """As lerobot-train makes it: the policy first (which attaches the dataset), then the processors."""
    meta = LeRobotDataset(REPO_ID, root=root).meta
    config = GaussianWamFastWamConfig(preset="tiny", device="cpu")
    make_policy(config, ds_meta=meta)
    preprocessor, _ = make_pre_post_processors(config, dataset_stats=meta.stats)
    return preprocessor


def test_lookup_returns_exactly_the_written_targets_across_many_shards(tmp_path):
    frames, shard_size, grid = 37, 5, (2, 3, 4)
    g = torch.Generator().manual_seed(0)
    written = TargetMaps(
        semantic=torch.randn(frames, *grid, 8, generator=g).half().float(),
        depth=torch.rand(frames, *grid, generator=g),
        alpha=torch.rand(frames, *grid, generator=g).half().float(),
        valid=torch.rand(frames, *grid, generator=g) > 0.4,
    )
    manifest = CacheManifest(
        fingerprint={"dataset": {}},
        shard_size=shard_size,
        num_frames=frames,
        layout={"name": "toy", "frames": [[0], [1]], "view_tokens": [3, 4], "cameras": ["a", "b"]},
        feature_dim=8,
    )
    save_manifest(tmp_path, manifest)
    for shard in range(manifest.num_shards):
        start, stop = manifest.shard_range(shard)
        part = TargetMaps(*(getattr(written, n)[start:stop] for n in ("semantic", "depth", "alpha", "valid")))
        write_shard(tmp_path, shard, shard_tensors(torch.arange(start, stop), part), manifest.digest)
    cache = GaussianCache(tmp_path)
    batches = (torch.tensor([36, 0, 17, 17, 4, 5]), torch.randint(0, frames, (150,), generator=g), torch.arange(frames))
    for indices in batches:  # repeated, unsorted, more frames than are read at once
        found = cache.lookup(indices)
        for name in ("semantic", "depth", "alpha", "valid"):
            assert torch.equal(found[name], getattr(written, name)[indices]), name
    assert found["valid"].dtype == torch.bool and found["depth"].dtype == torch.float32


def test_the_training_preprocessor_joins_the_cached_targets_by_index(dataset_root):
    preprocessor = training_preprocessor(dataset_root)
    steps = [type(s) for s in preprocessor.steps]
    assert GaussianTargetsStep in steps
    assert steps.index(GaussianTargetsStep) == steps.index(DeviceProcessorStep) - 1
    step = preprocessor.steps[steps.index(GaussianTargetsStep)]
    assert step.cache_dir == str((dataset_root / "gaussian_cache").resolve())
    assert step.dataset["repo_id"] == REPO_ID and step.layout["cameras"] == [
        "observation.images.front",
        "observation.images.side",
    ]
    batch = first_batch(dataset_root)
    out = preprocessor(batch)
    cached = GaussianCache(dataset_root / "gaussian_cache").lookup(batch["index"])
    for name, key in TARGET_KEYS.items():
        assert torch.equal(out[key], cached[name]), name
    assert out[TARGET_KEYS["semantic"]].shape == (3, 1, 7, 14, 64)
    # an environment observation (no frame index) passes through: inference needs no cache
    observation = {k: v[:1] for k, v in batch.items() if k.startswith("observation.")}
    assert not any(key in preprocessor(observation) for key in TARGET_KEYS.values())


def test_lerobots_factory_argument_dataset_meta_gives_the_step_without_make_policy(dataset_root):
    from lerobot.configs import FeatureType
    from lerobot.utils.feature_utils import dataset_to_policy_features

    meta = LeRobotDataset(REPO_ID, root=dataset_root).meta
    features = dataset_to_policy_features(meta.features)
    steps = {}
    for name, kwargs in (("given", {"dataset_meta": meta}), ("none", {})):
        config = GaussianWamFastWamConfig(  # never through make_policy: the dataset's features set by hand
            preset="tiny",
            device="cpu",
            input_features={k: f for k, f in features.items() if f.type is not FeatureType.ACTION},
            output_features={k: f for k, f in features.items() if f.type is FeatureType.ACTION},
        )
        preprocessor, _ = make_pre_post_processors(config, dataset_stats=meta.stats, **kwargs)
        steps[name] = [s for s in preprocessor.steps if isinstance(s, GaussianTargetsStep)]
    assert [step.cache_dir for step in steps["given"]] == [str((dataset_root / "gaussian_cache").resolve())]
    assert steps["given"][0].dataset["repo_id"] == REPO_ID
    assert steps["none"] == []  # no dataset: the targets come as columns, or the first batch says they are missing


def test_the_step_round_trips_through_a_saved_preprocessor_and_its_cache_path_can_be_overridden(dataset_root, tmp_path):
    preprocessor = training_preprocessor(dataset_root)
    preprocessor.save_pretrained(tmp_path / "saved")
    saved = json.loads((tmp_path / "saved" / "policy_preprocessor.json").read_text())
    assert "gaussianwam_targets" in [s.get("registry_name") for s in saved["steps"]]
    loaded = PolicyProcessorPipeline.from_pretrained(tmp_path / "saved", config_filename="policy_preprocessor.json")
    original_step = next(s for s in preprocessor.steps if isinstance(s, GaussianTargetsStep))
    loaded_step = next(s for s in loaded.steps if isinstance(s, GaussianTargetsStep))
    assert loaded_step.get_config() == original_step.get_config()
    batch = first_batch(dataset_root)
    expected = preprocessor(batch)
    for key in TARGET_KEYS.values():
        assert torch.equal(loaded(batch)[key], expected[key])

    moved = tmp_path / "elsewhere" / "gaussian_cache"
    shutil.copytree(dataset_root / "gaussian_cache", moved)
    overridden = PolicyProcessorPipeline.from_pretrained(
        tmp_path / "saved",
        config_filename="policy_preprocessor.json",
        overrides={"gaussianwam_targets": {"cache_dir": str(moved)}},
    )
    step = next(s for s in overridden.steps if isinstance(s, GaussianTargetsStep))
    assert step.cache_dir == str(moved)
    shutil.rmtree(moved)
    with pytest.raises(CacheError, match=f"Gaussian cache {moved} does not exist: training needs its targets"):
        overridden(batch)


def test_a_plain_lerobot_policy_gets_the_targets_in_its_batch(dataset_root):
    from lerobot.policies.act.configuration_act import ACTConfig

    meta = LeRobotDataset(REPO_ID, root=dataset_root).meta
    config = ACTConfig(
        device="cpu",
        chunk_size=4,
        n_action_steps=4,
        dim_model=32,
        n_heads=2,
        dim_feedforward=64,
        n_encoder_layers=1,
        n_decoder_layers=1,
        use_vae=False,
        pretrained_backbone_weights=None,
    )
    policy = make_policy(config, ds_meta=meta)
    preprocessor, _ = make_pre_post_processors(config, dataset_stats=meta.stats)
    insert_targets_step(preprocessor, GaussianTargetsStep(cache_dir=str(dataset_root / "gaussian_cache")))
    batch = first_batch(dataset_root, batch_size=2, action_steps=4)
    out = preprocessor(batch)
    cached = GaussianCache(dataset_root / "gaussian_cache").lookup(batch["index"])
    for name, key in TARGET_KEYS.items():
        assert torch.equal(out[key], cached[name]), name
    loss, _ = policy.forward(out)  # ACT trains on the same batch, the target keys beside its inputs
    assert torch.isfinite(loss)


def _copy_with_manifest(cache: Path, destination: Path, edit) -> Path:
    """A copy of ``cache`` whose manifest (as JSON data) ``edit`` changed, written as the pass writes one."""
    shutil.copytree(cache, destination)
    data = json.loads((destination / "manifest.json").read_text())
    edit(data)
    save_manifest(destination, CacheManifest(**{key: value for key, value in data.items() if key != "checksum"}))
    return destination


def test_a_cache_that_does_not_fit_the_policy_or_the_dataset_is_refused(dataset_root, tmp_path):
    preprocessor = training_preprocessor(dataset_root)
    step = next(s for s in preprocessor.steps if isinstance(s, GaussianTargetsStep))
    config = step.get_config()
    cache = dataset_root / "gaussian_cache"

    def swap_cameras(data):
        data["layout"]["cameras"] = data["layout"]["cameras"][::-1]

    swapped = _copy_with_manifest(cache, tmp_path / "swapped", swap_cameras)
    with pytest.raises(
        CacheError,
        match=r"composed its views in the camera order \['observation.images.side', "
        r"'observation.images.front'\], the policy tiles its cameras as "
        r"\['observation.images.front', 'observation.images.side'\]",
    ):
        GaussianTargetsStep(**(config | {"cache_dir": str(swapped)})).open()

    def other_dataset(data):
        data["fingerprint"]["dataset"]["num_frames"] = 11

    other = _copy_with_manifest(cache, tmp_path / "other", other_dataset)
    with pytest.raises(CacheError, match="does not match the dataset .num_frames: cache 11 vs dataset 10."):
        GaussianTargetsStep(**(config | {"cache_dir": str(other)})).open()
    with pytest.raises(CacheError, match="has 64-D semantic targets, the policy's target_feature_dim is 32"):
        GaussianTargetsStep(**(config | {"feature_dim": 32})).open()
    with pytest.raises(CacheError, match="has no direct 2D maps, which distill_mode=direct_2d trains on"):
        GaussianTargetsStep(**(config | {"distill_mode": "direct_2d"})).open()
    with pytest.raises(ValueError, match="unknown distill_mode 'both'"):
        GaussianTargetsStep(**(config | {"distill_mode": "both"}))


def test_a_checkpoint_trained_from_a_cache_evaluates_and_exports_without_it(dataset_root, tmp_path):
    from lerobot.policies.fastwam.modeling_fastwam import FastWAMPolicy

    from lerobot_gaussianwam.policies.gaussianwam_fastwam.modeling_gaussianwam_fastwam import GaussianWamFastWamPolicy
    from lerobot_gaussianwam.policies.tiny_wan import tiny_wan_components

    data = tmp_path / "data"
    shutil.copytree(dataset_root, data)  # the cache inside is found by default and then taken away
    result = lerobot_train(
        ["--policy.type=gaussianwam_fastwam", "--policy.preset=tiny"],
        REPO_ID,
        data,
        tmp_path / "run",
        steps=2,
        cwd=tmp_path,
    )
    assert "loss_sem:" in result.stdout + result.stderr
    checkpoint = tmp_path / "run" / "checkpoints" / "last" / "pretrained_model"
    shutil.rmtree(data / "gaussian_cache")

    # what lerobot-eval does: the policy and its processors from the checkpoint, then observations
    config = PreTrainedConfig.from_pretrained(checkpoint)
    policy = GaussianWamFastWamPolicy.from_pretrained(checkpoint)
    preprocessor, postprocessor = make_pre_post_processors(config, pretrained_path=str(checkpoint))
    g = torch.Generator().manual_seed(0)
    observation = {
        "observation.images.front": torch.rand(3, 224, 224, generator=g),
        "observation.images.side": torch.rand(3, 224, 224, generator=g),
        "observation.state": torch.randn(8, generator=g),
        "task": "push the red box",
    }
    action = postprocessor(policy.select_action(preprocessor(observation)))
    assert action.shape == (1, 7) and torch.isfinite(action).all()

    exported = export_plain_policy(checkpoint, tmp_path / "plain")
    steps = json.loads((exported / "policy_preprocessor.json").read_text())["steps"]
    assert "gaussianwam_targets" not in [s.get("registry_name") for s in steps]
    assert len(steps) == len(json.loads((checkpoint / "policy_preprocessor.json").read_text())["steps"]) - 1
    with tiny_wan_components():
        plain = FastWAMPolicy.from_pretrained(exported, strict=True)
    plain_pre, _ = make_pre_post_processors(PreTrainedConfig.from_pretrained(exported), pretrained_path=str(exported))
    torch.testing.assert_close(
        plain.predict_action_chunk(plain_pre(observation)),
        policy.predict_action_chunk(preprocessor(observation)),
        rtol=0,
        atol=0,
    )

    resumed = run_cli(
        [str(BIN / "lerobot-train"), f"--config_path={checkpoint / 'train_config.json'}", "--resume=true", "--steps=4"],
        cwd=tmp_path,
        check=False,
        in_process=True,
    )
    assert resumed.returncode != 0
    assert (
        f"Gaussian cache {(data / 'gaussian_cache').resolve()} does not exist: training needs its targets"
        in resumed.stderr
    )


def test_the_direct_2d_baseline_reads_the_teachers_own_maps_through_the_step(dataset_root, tmp_path):
    run_precompute(
        PrecomputeConfig(
            dataset=DatasetArgs(repo_id=REPO_ID, root=dataset_root),
            batch_size=5,
            shard_size=4,
            output_dir=tmp_path / "direct",
            policy=GaussianWamFastWamConfig(preset="tiny", device="cpu"),
            direct_2d=True,
            fit=FitConfig(optim=FitOptimConfig(steps=3)),
        )
    )
    preprocessor = training_preprocessor(dataset_root)
    position = next(i for i, s in enumerate(preprocessor.steps) if isinstance(s, GaussianTargetsStep))
    preprocessor.steps[position] = GaussianTargetsStep(cache_dir=str(tmp_path / "direct"), distill_mode="direct_2d")
    batch = first_batch(dataset_root)
    out = preprocessor(batch)
    direct = GaussianCache(tmp_path / "direct").lookup(batch["index"], direct=True)
    assert set(DIRECT_TARGET_KEYS) == set(direct) and not any(key in out for key in TARGET_KEYS.values())
    for name, key in DIRECT_TARGET_KEYS.items():
        assert torch.equal(out[key], direct[name]), name


def test_training_a_checkpoint_on_another_dataset_than_its_cache_is_refused(dataset_root, tmp_path):
    from types import SimpleNamespace

    from lerobot_gaussianwam.distillation.processor import check_checkpoint_step

    training_preprocessor(dataset_root).save_pretrained(tmp_path / "checkpoint")
    same = LeRobotDataset(REPO_ID, root=dataset_root).meta
    check_checkpoint_step(tmp_path / "checkpoint", same)  # resuming on its own dataset
    other = SimpleNamespace(
        repo_id="lerobot/libero_object_image",
        info={"codebase_version": "v3.0"},
        total_frames=66984,
        total_episodes=454,
        fps=10,
        camera_keys=["observation.images.image", "observation.images.image2"],
        root=tmp_path,
        tasks=None,
        episodes=None,
    )  # a dataset's metadata, without its files
    with pytest.raises(
        CacheError,
        match=r"reads the Gaussian cache .* of dataset 'local/tabletop' \(10 frames\), not of "
        r"'lerobot/libero_object_image' \(66984 frames\): to train on this dataset from "
        r"its weights, export it",
    ):
        check_checkpoint_step(tmp_path / "checkpoint", other)
