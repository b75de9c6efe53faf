"""The preprocessing pass, its cache, and training from the cache."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from lerobot_gaussianwam.cache import CacheError, GaussianCache
from lerobot_gaussianwam.dataset_identity import dataset_identity
from lerobot_gaussianwam.policies.gaussianwam_fastwam.configuration_gaussianwam_fastwam import (
    GaussianWamFastWamConfig,
    fastwam_layout,
)
from passes import precompute_config

from lerobot_gaussianwam.precompute import PrecomputeConfig, run_precompute
from lerobot_gaussianwam.gaussian_field.config import FitOptimConfig, FitConfig
from lerobot_gaussianwam.gaussian_field.layout import TokenLayout
from lerobot_gaussianwam.gaussian_field.pipeline import GaussianTeacher
from lerobot_gaussianwam.gaussian_field.targets import targets_from_teacher_maps
from lerobot_gaussianwam.config_errors import ConfigError
from lerobot_gaussianwam.sim_channels import SimChannels
from lerobot_gaussianwam.teachers.sim import sim_teacher_batch

BIN = Path(sys.executable).parent
CAMERAS = ["observation.images.front", "observation.images.side"]


@pytest.fixture(scope="module")
def dataset_root(tabletop_root) -> Path:
    return tabletop_root


@pytest.fixture(scope="module")
def cache_dir(dataset_root, tmp_path_factory) -> Path:
    output = tmp_path_factory.mktemp("cache") / "gaussian_cache"
    summary = run_precompute(precompute_config(dataset_root, output))
    assert summary["shards_written"] == 3 and summary["frames"] == 10
    return output


def test_cached_targets_are_the_teachers_on_the_token_grid(dataset_root, cache_dir):
    channels = SimChannels(dataset_root).batch([4, 5], CAMERAS)  # one batch of the pass (shard 1)
    assert channels["depth"].shape == (2, 2, 224, 224) and channels["extrinsics"].shape == (2, 2, 3, 4)
    teacher = GaussianTeacher(FitConfig(optim=FitOptimConfig(steps=5)))
    expected = fastwam_layout(CAMERAS).compose(teacher(**sim_teacher_batch(channels)).targets)
    cached = GaussianCache(cache_dir).lookup(torch.tensor([4, 5]))
    assert torch.equal(cached["valid"], expected.valid)
    # float16 storage loses nothing that matters: directions, depth and coverage agree closely.
    cosine = torch.nn.functional.cosine_similarity(cached["semantic"], expected.semantic, dim=-1)
    assert cosine[expected.valid].min() > 0.9999
    torch.testing.assert_close(cached["depth"], expected.depth)
    torch.testing.assert_close(cached["alpha"], expected.alpha, atol=5e-4, rtol=0)
    assert GaussianCache(cache_dir).manifest.layout["cameras"] == CAMERAS


def test_summary_size_and_report(cache_dir, dataset_root):
    summary = run_precompute(precompute_config(dataset_root, cache_dir))
    assert summary["shards_written"] == 0 and summary["shards_skipped"] == 3  # a rerun skips finished shards
    assert summary["bytes_per_frame_gaussian"] <= 16 * 1024
    # the default cache holds the Gaussian targets only: index, semantic, depth, alpha, valid and headers
    assert summary["bytes_per_frame_on_disk"] <= 16 * 1024
    # the first frame of each of the first 3 batches: the fit, and the cached targets over the dataset's images
    assert sorted(p.name for p in (cache_dir / "report").glob("*.png")) == [
        f"frame_{i:06d}{kind}.png" for i in (0, 2, 4) for kind in ("", "_targets")
    ]
    assert (cache_dir / "report" / "quality.json").is_file()


def test_the_direct_2d_maps_are_stored_only_when_asked_for(dataset_root, cache_dir, tmp_path):
    with pytest.raises(
        CacheError,
        match="has no direct 2D maps, which distill_mode=direct_2d trains on: rerun "
        "lerobot-gaussianwam-precompute with --direct_2d=true",
    ):
        GaussianCache(cache_dir).lookup(torch.tensor([4]), direct=True)
    summary = run_precompute(precompute_config(dataset_root, tmp_path / "direct", direct_2d=True))
    assert summary["bytes_per_frame_on_disk"] > 1.8 * summary["bytes_per_frame_gaussian"]
    cache = GaussianCache(tmp_path / "direct")
    assert cache.manifest.direct_2d
    direct = cache.lookup(torch.tensor([4, 5]), direct=True)
    obs = GaussianTeacher(FitConfig()).prepare(**sim_teacher_batch(SimChannels(dataset_root).batch([4, 5], CAMERAS)))
    expected = fastwam_layout(CAMERAS).compose(targets_from_teacher_maps(obs.features, obs.depth, obs.geo_valid))
    assert set(direct) == {"semantic", "depth", "valid"}
    assert torch.equal(direct["valid"], expected.valid)
    torch.testing.assert_close(direct["depth"], expected.depth)
    # the Gaussian targets are the same with or without the direct maps beside them
    assert torch.equal(
        cache.lookup(torch.arange(10))["semantic"], GaussianCache(cache_dir).lookup(torch.arange(10))["semantic"]
    )


def test_a_cache_from_another_dataset_or_layout_is_refused(cache_dir, dataset_root):
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    cache = GaussianCache(cache_dir)
    identity = dataset_identity(LeRobotDatasetMetadata("local/tabletop", root=dataset_root))
    cache.check_dataset_identity(identity)
    with pytest.raises(CacheError, match="does not match the dataset .*num_frames: cache 10 vs dataset 11"):
        cache.check_dataset_identity(identity | {"num_frames": 11})
    with pytest.raises(CacheError, match="token layout"):
        cache.check_layout(TokenLayout("per_view", ((0,), (1,)), (14, 14), tuple(CAMERAS)))
    with pytest.raises(
        CacheError,
        match=r"composed its views in the camera order \['observation.images.front', "
        r"'observation.images.side'\], the policy tiles its cameras as "
        r"\['observation.images.side', 'observation.images.front'\]",
    ):
        cache.check_layout(TokenLayout("fastwam", ((0, 1),), (7, 7), tuple(reversed(CAMERAS))))
    cache.check_layout(fastwam_layout(CAMERAS))


def test_the_cache_records_the_backend_the_fit_ran_under(cache_dir, dataset_root):
    """A cache made under "auto" on the CPU resumes under the names of what that computed
    ("cpu", and "sparse" of earlier releases), and is refused under the reference backend."""
    assert GaussianCache(cache_dir).manifest.fingerprint["teacher_config"]["render"]["backend"] == "cpu"
    for name in ("cpu", "sparse"):
        config = precompute_config(dataset_root, cache_dir)
        config.fit.render.backend = name
        summary = run_precompute(config)
        assert (summary["shards_written"], summary["shards_skipped"]) == (0, 3)
    config = precompute_config(dataset_root, cache_dir)
    config.fit.render.backend = "reference"
    with pytest.raises(CacheError, match="holds a cache made differently"):
        run_precompute(config)


def test_missing_frames_and_corrupt_shards_are_refused(cache_dir, tmp_path):
    with pytest.raises(CacheError, match="frame index 10 has no target"):
        GaussianCache(cache_dir).lookup(torch.tensor([3, 10]))
    broken = tmp_path / "broken"
    broken.mkdir()
    for path in cache_dir.glob("*.*"):
        (broken / path.name).write_bytes(path.read_bytes())
    (broken / "shard-00001.safetensors").write_bytes((cache_dir / "shard-00001.safetensors").read_bytes()[:200])
    (broken / "shard-00002.safetensors").unlink()
    with pytest.raises(CacheError, match="shard-00001.safetensors is corrupt"):
        GaussianCache(broken).lookup(torch.tensor([5]))
    with pytest.raises(CacheError, match="has no shard-00002.safetensors"):
        GaussianCache(broken).lookup(torch.tensor([9]))
    (broken / "shard-00001.safetensors").write_bytes((cache_dir / "shard-00000.safetensors").read_bytes())
    with pytest.raises(CacheError, match=r"shard-00001.safetensors is not shard 1 of this cache \(4 frames\)"):
        GaussianCache(broken).lookup(torch.tensor([5]))
    manifest = json.loads((broken / "manifest.json").read_text())
    (broken / "manifest.json").write_text(json.dumps(manifest | {"version": 99}))
    with pytest.raises(CacheError, match="is a version 99 cache; this package reads version 3"):
        GaussianCache(broken)


def test_bad_pass_options_are_refused(dataset_root, tmp_path):
    from lerobot.policies.act.configuration_act import ACTConfig

    with pytest.raises(ValueError, match="the pass composes its targets for a policy: pass --policy.type="):
        run_precompute(precompute_config(dataset_root, tmp_path / "c", policy=None))
    with pytest.raises(ValueError, match="policy type 'act' has no Gaussian token layout"):
        run_precompute(precompute_config(dataset_root, tmp_path / "c", policy=ACTConfig(device="cpu")))
    wide = GaussianWamFastWamConfig(preset="tiny", device="cpu", image_size=(224, 480))
    with pytest.raises(ConfigError, match="image size 224x480 does not split into 2 views of 32-px tokens"):
        run_precompute(precompute_config(dataset_root, tmp_path / "c", policy=wide))
    assert not (tmp_path / "c").exists()
    config = precompute_config(dataset_root, tmp_path / "c")
    config.teacher.geometry = "dust3r"
    with pytest.raises(ValueError, match="geometry teacher 'dust3r' is not available"):
        run_precompute(config)
    config.teacher.geometry = "vggt"  # with the default absolute confidence threshold of 0.5
    with pytest.raises(ValueError, match="keeps every VGGT cell"):
        run_precompute(config)
    run_precompute(precompute_config(dataset_root, tmp_path / "c"))
    with pytest.raises(CacheError, match="holds a cache made differently"):
        run_precompute(precompute_config(dataset_root, tmp_path / "c", steps=6))


def _cache_bytes(root: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in root.iterdir() if p.is_file()}


def _precompute_command(dataset_root: Path, output: Path) -> list[str]:
    return [
        str(BIN / "lerobot-gaussianwam-precompute"),
        "--dataset.repo_id=local/tabletop",
        f"--dataset.root={dataset_root}",
        "--policy.type=gaussianwam_fastwam",
        "--policy.preset=tiny",
        f"--output_dir={output}",
        "--batch_size=2",
        "--shard_size=4",
        "--fit.optim.steps=5",
    ]


def test_a_pass_killed_at_any_moment_resumes_to_the_same_bytes(dataset_root, cache_dir, tmp_path):
    output = tmp_path / "killed"
    for kill_when in ("shard-00000.safetensors", "shard-00001.safetensors", None):
        process = subprocess.Popen(
            _precompute_command(dataset_root, output), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        if kill_when is not None:
            deadline = time.monotonic() + 300
            while not (output / kill_when).exists() and process.poll() is None and time.monotonic() < deadline:
                time.sleep(0.01)
            os.kill(process.pid, signal.SIGKILL)
        process.wait(timeout=300)
    assert _cache_bytes(output) == _cache_bytes(cache_dir)
    assert not list(output.glob(".*.tmp"))


def test_shared_passes_split_the_shards_and_give_the_same_cache(dataset_root, cache_dir, tmp_path):
    output = tmp_path / "shared"
    written = [
        run_precompute(precompute_config(dataset_root, output, num_shards=2, shard_index=i))["shards_written"]
        for i in (0, 1)
    ]
    assert written == [2, 1]
    assert _cache_bytes(output) == _cache_bytes(cache_dir)


def test_two_processes_under_torchrun_split_the_shards_and_give_the_same_cache(dataset_root, cache_dir, tmp_path):
    from cli import run_cli

    output = tmp_path / "torchrun"
    run = run_cli(
        [
            str(BIN / "torchrun"),
            "--standalone",
            "--nproc_per_node=2",
            "--no-python",
            *_precompute_command(dataset_root, output),
        ],
        cwd=tmp_path,
    )
    assert "process 2 of 2: shards 1 (1 written); rank 0 reports on the whole pass" in run.stdout
    assert "10 in 3 shards (3 written, 0 already done, by 2 processes)" in run.stdout
    assert _cache_bytes(output) == _cache_bytes(cache_dir)
    quality = json.loads((output / "report" / "quality.json").read_text())
    assert quality["processes"] == 2 and quality["quality"]["frames"] == 10  # rank 0 reports every frame


def test_hand_split_shards_are_refused_under_a_launcher(dataset_root, tmp_path, monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "2")
    with pytest.raises(
        ConfigError,
        match=r"--num_shards/--shard_index split the pass by hand, but a launcher "
        r"started 2 processes, which split it already: pass neither",
    ):
        run_precompute(precompute_config(dataset_root, tmp_path / "cache", num_shards=2, shard_index=1))


def test_lerobot_train_reads_the_targets_from_the_cache(dataset_root, cache_dir, tmp_path):
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    result = subprocess.run(
        [
            str(BIN / "lerobot-train"),
            "--policy.type=gaussianwam_fastwam",
            "--policy.preset=tiny",
            "--dataset.repo_id=local/tabletop",
            f"--dataset.root={dataset_root}",
            f"--policy.gaussian_cache={cache_dir}",
            "--steps=2",
            "--batch_size=2",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            f"--output_dir={tmp_path / 'run'}",
            "--log_freq=1",
            "--save_checkpoint=false",
            "--num_workers=0",
            "--wandb.enable=false",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        cwd=tmp_path,
    )
    log = result.stdout + result.stderr
    assert result.returncode == 0, log[-3000:]
    assert "loss_sem:" in log and "loss_alpha:" in log and "step:2 " in log


def test_the_sim_teacher_needs_simulator_channels(tmp_path, dataset_root):
    with pytest.raises(ValueError, match="has no simulator channels"):
        SimChannels(tmp_path)
    with pytest.raises(ValueError, match=r"not \['observation.images.top'\]"):
        SimChannels(dataset_root).batch([0], ["observation.images.top"])


@pytest.fixture(scope="module")
def tiny_clip(tmp_path_factory) -> Path:
    """A real CLIPVisionModel at small size (random weights), saved like a Hub checkpoint."""
    from transformers import CLIPVisionConfig, CLIPVisionModel

    torch.manual_seed(0)
    config = CLIPVisionConfig(
        image_size=224, patch_size=16, hidden_size=96, intermediate_size=128, num_hidden_layers=1, num_attention_heads=2
    )
    path = tmp_path_factory.mktemp("clip") / "tiny-clip"
    CLIPVisionModel(config).save_pretrained(path)
    return path


def test_clip_teacher_gives_projected_patch_features(tiny_clip):
    from lerobot_gaussianwam.teachers.clip import ClipSemanticTeacher, orthogonal_projection

    teacher = ClipSemanticTeacher(str(tiny_clip))
    images = torch.rand(1, 2, 3, 224, 224)
    features = teacher.encode(images)
    assert features.shape == (1, 2, 64, 14, 14) and teacher.grid_size == 14
    assert torch.equal(features, teacher.encode(images))
    projection = orthogonal_projection(96, 64)
    torch.testing.assert_close(projection.T @ projection, torch.eye(64), atol=1e-5, rtol=0)
    assert ClipSemanticTeacher(str(tiny_clip)).projection_hash == teacher.projection_hash
    with pytest.raises(ValueError, match=r"images must be \[B, V, 3, H, W\]"):
        teacher.encode(images[0])


def first_frame_images(dataset_root: Path) -> torch.Tensor:  # [1, V, 3, H, W]
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    frame = LeRobotDataset("local/tabletop", root=dataset_root)[0]
    return torch.stack([frame[camera] for camera in CAMERAS])[None]


def teachers_own_targets(dataset_root: Path, config: PrecomputeConfig, **teacher_maps) -> dict[str, torch.Tensor]:
    """Frame 0's teacher maps (the simulator's, replaced by ``teacher_maps``) on the token
    layout: what the pass's direct-2D targets of that frame must be."""
    inputs = sim_teacher_batch(SimChannels(dataset_root).batch([0], CAMERAS), 64, grid_size=14) | teacher_maps
    obs = GaussianTeacher(config.fit).prepare(
        **{key: inputs[key] for key in ("depth", "confidence", "intrinsics", "extrinsics", "features")}
    )
    maps = fastwam_layout(CAMERAS).compose(targets_from_teacher_maps(obs.features, obs.depth, obs.geo_valid))
    return {"semantic": maps.semantic.float(), "depth": maps.depth.float(), "valid": maps.valid}


def assert_direct_2d_is_the_teachers_own(cache: GaussianCache, root: Path, config: PrecomputeConfig, **teacher_maps):
    """Frame 0's direct-2D targets in ``cache`` are ``teacher_maps`` on the token grid (the
    simulator's for the rest): the same valid cells, the same depth. Returns them."""
    expected = teachers_own_targets(root, config, **teacher_maps)
    direct = cache.lookup(torch.tensor([0]), direct=True)
    assert torch.equal(direct["valid"], expected["valid"])
    torch.testing.assert_close(direct["depth"], expected["depth"], atol=1e-4, rtol=1e-4)
    return direct


def test_precompute_with_clip_semantics_records_its_projection(dataset_root, tiny_clip, tmp_path):
    from lerobot_gaussianwam.teachers.clip import ClipSemanticTeacher

    config = precompute_config(dataset_root, tmp_path / "clip_cache", direct_2d=True)
    config.teacher.semantic = "clip"
    config.teacher.clip_model = str(tiny_clip)
    run_precompute(config)
    cache = GaussianCache(tmp_path / "clip_cache")
    fingerprint = cache.manifest.fingerprint
    assert fingerprint["teachers"]["semantic"] == "clip" and fingerprint["teachers"]["projection_hash"]
    assert (tmp_path / "clip_cache" / "projection.safetensors").is_file()
    # the semantic targets are CLIP's projected features (and the fitted field renders them)
    clip_features = ClipSemanticTeacher(str(tiny_clip)).encode(first_frame_images(dataset_root))
    expected = teachers_own_targets(dataset_root, config, features=clip_features)
    direct = cache.lookup(torch.tensor([0]), direct=True)
    torch.testing.assert_close(direct["semantic"], expected["semantic"], atol=2e-3, rtol=0)  # stored as float16
    gaussian = cache.lookup(torch.tensor([0]))
    cosine = torch.nn.functional.cosine_similarity(gaussian["semantic"], direct["semantic"], dim=-1)[gaussian["valid"]]
    assert cosine.mean() > 0.9


def test_precompute_with_vggt_geometry(dataset_root, tiny_vggt_dir, tmp_path):
    from lerobot_gaussianwam.gaussian_field.config import GeometryMaskConfig

    from lerobot_gaussianwam.teachers.vggt import VGGTGeometryTeacher

    config = precompute_config(dataset_root, tmp_path / "vggt_cache", direct_2d=True)
    config.teacher.geometry = "vggt"
    config.teacher.vggt_model = str(tiny_vggt_dir)
    config.fit.geometry = GeometryMaskConfig(mode="quantile", quantile=0.25)
    summary = run_precompute(config)
    cache = GaussianCache(tmp_path / "vggt_cache")
    assert cache.manifest.fingerprint["teachers"] == {
        "geometry": "vggt",
        "semantic": "sim",
        "vggt_model": str(tiny_vggt_dir),
        "vggt_preprocess": "crop",
    }
    assert summary["frames"] == 10 and summary["quality"]["frames"] == 10
    targets = cache.lookup(torch.arange(10))
    valid = targets["valid"]
    # the quarter least confident cells of every view are dropped, the rest is covered
    assert 0.6 < valid.float().mean() < 0.8
    # the depth targets are VGGT's depth, rendered back by the field fitted to it
    geometry = VGGTGeometryTeacher(str(tiny_vggt_dir)).predict(first_frame_images(dataset_root))
    direct = assert_direct_2d_is_the_teachers_own(cache, dataset_root, config, **geometry)
    first = valid[0]
    relative = (targets["depth"][0] - direct["depth"][0]).abs() / direct["depth"][0]
    assert relative[first].median() < 0.05


def precompute_main(argv: list[str], capsys) -> tuple[int, str]:
    """The pass's command line in this process: its exit status and what it printed on stderr."""
    from lerobot_gaussianwam.precompute import main

    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    return exit_info.value.code, capsys.readouterr().err


def test_the_pass_says_there_is_no_dataset_at_a_wrong_root_and_creates_nothing(tmp_path, capsys):
    code, err = precompute_main(
        [
            "--dataset.repo_id=local/none",
            f"--dataset.root={tmp_path / 'none'}",
            "--policy.type=gaussianwam_fastwam",
            "--policy.preset=tiny",
        ],
        capsys,
    )
    assert code == 2
    assert err.strip().splitlines()[-1] == (
        f"lerobot-gaussianwam-precompute: there is no dataset at --dataset.root={tmp_path / 'none'} (no meta/info.json): "
        "record one, or fix the path"
    )
    assert not (tmp_path / "none").exists()


def test_a_bad_policy_flag_of_the_pass_names_its_reason(tmp_path, capsys):
    code, err = precompute_main(
        [
            "--dataset.repo_id=local/none",
            f"--dataset.root={tmp_path}",
            "--policy.type=gaussianwam_fastwam",
            "--policy.preset=tiny",
            "--policy.distill_layer=99",
        ],
        capsys,
    )
    assert code == 2
    assert "distill_layer must be in 1..2 (the video-expert layers), got 99" in err


@pytest.mark.parametrize(
    ("geometry", "semantic", "mirror_features", "mirror_targets"),
    [
        ("sim", "sim", False, True),  # both in the cameras' frame: only the targets go to the images'
        ("sim", "clip", True, True),  # CLIP saw the stored images: its features come into the cameras' frame
        ("vggt", "sim", True, False),  # the fit is in the images' frame: the sim codes come into it
        ("vggt", "clip", False, False),
    ],
)
def test_on_a_mirrored_dataset_each_map_is_mirrored_once(geometry, semantic, mirror_features, mirror_targets):
    from types import SimpleNamespace

    from lerobot_gaussianwam.image_frame import CAMERA, MIRROR
    from lerobot_gaussianwam.precompute import pass_frames
    from lerobot_gaussianwam.teachers.choice import GEOMETRY_TEACHERS, SEMANTIC_TEACHERS

    teachers = GEOMETRY_TEACHERS[geometry], SEMANTIC_TEACHERS[semantic]
    frames = pass_frames(*teachers, SimpleNamespace(image_frame=MIRROR))  # channels declaring mirrored images
    assert frames.semantic.change_to(frames.fit) == (MIRROR if mirror_features else CAMERA)
    assert frames.fit.change_to(frames.images) == (MIRROR if mirror_targets else CAMERA)
    unmirrored = pass_frames(*teachers, SimpleNamespace(image_frame=CAMERA))
    assert unmirrored.semantic.change_to(unmirrored.fit) == CAMERA == unmirrored.fit.change_to(unmirrored.images)


def declare_image_flip(dataset_root: Path, image_flip: str) -> None:
    """Rewrite the simulator channels' declaration of how the stored images relate to their cameras."""
    from safetensors import safe_open
    from safetensors.torch import save_file

    for path in sorted((dataset_root / "sim_channels").glob("episode_*.safetensors")):
        with safe_open(path, "pt") as f:
            tensors, metadata = {k: f.get_tensor(k) for k in f.keys()}, f.metadata()
        info = json.loads(metadata["channels"]) | {"image_flip": image_flip}
        save_file(tensors, path, metadata={"channels": json.dumps(info)})


def test_a_cache_of_mirrored_channels_is_the_cache_of_unmirrored_ones_mirrored_view_by_view(
    dataset_root, cache_dir, tmp_path
):
    import shutil

    mirrored_root = tmp_path / "mirrored"
    shutil.copytree(dataset_root, mirrored_root)
    declare_image_flip(mirrored_root, "horizontal")
    run_precompute(precompute_config(mirrored_root, tmp_path / "cache"))
    frames = torch.arange(10)
    straight, mirrored = GaussianCache(cache_dir).lookup(frames), GaussianCache(tmp_path / "cache").lookup(frames)

    def each_view_mirrored(tokens: torch.Tensor, width_dim: int) -> torch.Tensor:  # the two views side by side
        return torch.cat([view.flip(width_dim) for view in tokens.chunk(2, dim=width_dim)], dim=width_dim)

    assert torch.equal(mirrored["valid"], each_view_mirrored(straight["valid"], -1))
    assert straight["valid"].any() and (mirrored["depth"] - straight["depth"]).abs().max() > 0.05  # a real mirror
    for name, width_dim in (("semantic", -2), ("depth", -1), ("alpha", -1)):
        torch.testing.assert_close(mirrored[name], each_view_mirrored(straight[name], width_dim), rtol=1e-3, atol=1e-3)


@pytest.mark.parametrize(
    ("device", "world", "local_rank", "expected"),
    [
        ("cuda", "2", "1", "cuda:1"),
        ("cuda", "1", None, "cuda"),
        ("cuda:0", "2", "1", "cuda:0"),
        ("cpu", "2", "1", "cpu"),
    ],
)
def test_under_a_launcher_each_process_takes_its_own_gpu(monkeypatch, device, world, local_rank, expected):
    from lerobot_gaussianwam.sharding import process_device

    monkeypatch.setenv("WORLD_SIZE", world)
    if local_rank is None:
        monkeypatch.delenv("LOCAL_RANK", raising=False)
    else:
        monkeypatch.setenv("LOCAL_RANK", local_rank)
    assert process_device(device) == expected
