"""A cache proves its content: damaged, foreign or stale targets are named before they
train, a rerun of the pass repairs them, and bad settings or inputs stop the pass
before any work."""

import json
import os
import shutil
import stat
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from passes import precompute_config
from safetensors import safe_open
from safetensors.torch import load_file, save

from lerobot_gaussianwam.cache import (
    CacheError,
    CacheManifest,
    GaussianCache,
    record_checksums,
    shard_name,
    shard_tensors,
)
from lerobot_gaussianwam.config_errors import ConfigError
from lerobot_gaussianwam.dataset_identity import dataset_identity
from lerobot_gaussianwam.distillation.processor import GaussianTargetsStep, targets_step_for
from lerobot_gaussianwam.files import OutputRefused
from lerobot_gaussianwam.gaussian_field.cameras import TeacherInputError
from lerobot_gaussianwam.gaussian_field.pipeline import GaussianTeacher
from lerobot_gaussianwam.gaussian_field.targets import TargetMaps
from lerobot_gaussianwam.policies.gaussianwam_fastwam.configuration_gaussianwam_fastwam import GaussianWamFastWamConfig
from lerobot_gaussianwam.precompute import run_precompute
from lerobot_gaussianwam.sim_channels import SIM_CHANNELS_DIR


@pytest.fixture(scope="module")
def cache_dir(tabletop_root, tmp_path_factory) -> Path:
    output = tmp_path_factory.mktemp("cache") / "gaussian_cache"
    run_precompute(precompute_config(tabletop_root, output))
    return output


def copy_of(cache_dir: Path, tmp_path: Path) -> Path:
    copy = tmp_path / "gaussian_cache"
    shutil.copytree(cache_dir, copy)
    return copy


def rewrite_shard(path: Path, change) -> None:
    """Apply ``change`` to a shard's records array [n, R] uint8 and write it back, header metadata kept."""
    with safe_open(path, "pt") as f:
        metadata = f.metadata()
    tensors = load_file(path)
    records = tensors["records"].numpy().copy()
    change(records)
    path.write_bytes(save({"index": tensors["index"], "records": torch.from_numpy(records)}, metadata=metadata))


def step_for(cache: Path, tabletop_root: Path) -> GaussianTargetsStep:
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata("local/tabletop", root=tabletop_root)
    return GaussianTargetsStep(cache_dir=str(cache), dataset=dataset_identity(meta))


def test_flipped_bytes_in_a_record_are_named_by_shard_and_frame(cache_dir, tmp_path):
    cache = copy_of(cache_dir, tmp_path)
    field = next(f for f in GaussianCache(cache).manifest.record if f.name == "semantic")

    def flip(records):
        records[2, field.offset + 100 : field.offset + 104] ^= 0xFF  # frame 4 + 2 = 6, inside its semantic targets

    rewrite_shard(cache / shard_name(1), flip)
    found = GaussianCache(cache).lookup(torch.tensor([4, 5, 7]))  # the other frames of the shard still read
    assert found["semantic"].shape == (3, 1, 7, 14, 64)
    with pytest.raises(
        CacheError,
        match=rf"^Gaussian cache shard {cache / shard_name(1)} is corrupt: the record of "
        r"frame 6 fails its checksum; delete the shard and rerun the pass$",
    ):
        GaussianCache(cache).lookup(torch.tensor([0, 6]))


def test_a_record_moved_to_another_frame_fails_its_checksum(cache_dir, tmp_path):
    cache = copy_of(cache_dir, tmp_path)
    rewrite_shard(cache / shard_name(0), lambda records: records.__setitem__(1, records[0].copy()))
    with pytest.raises(CacheError, match="the record of frame 1 fails its checksum"):
        GaussianCache(cache).lookup(torch.tensor([1]))


def nan_depth(records: np.ndarray, record: dict, row: int, recompute_checksums_of: np.ndarray | None = None) -> None:
    """NaN in the depth of ``row``; with ``recompute_checksums_of`` (the rows' frame indices), checksums
    recomputed, as a writer without the pass's check would leave it."""
    offset = record["depth"].offset
    records[row, offset : offset + 4] = np.frombuffer(np.float32(np.nan).tobytes(), np.uint8)
    if recompute_checksums_of is not None:
        end = record["checksum"].offset
        records[:, end : end + 8] = record_checksums(records[:, :end], recompute_checksums_of)[:, None].view(np.uint8)


def test_nan_in_a_shards_depth_is_named_by_shard_and_frame(cache_dir, tmp_path):
    cache = copy_of(cache_dir, tmp_path)
    record = {f.name: f for f in GaussianCache(cache).manifest.record}
    rewrite_shard(cache / shard_name(0), lambda records: nan_depth(records, record, 3))
    assert GaussianCache(cache).lookup(torch.tensor([0, 1, 2]))["depth"].isfinite().all()
    with pytest.raises(
        CacheError,
        match=rf"^Gaussian cache shard {cache / shard_name(0)} is corrupt: the record of "
        r"frame 3 fails its checksum; delete the shard and rerun the pass$",
    ):
        GaussianCache(cache).lookup(torch.tensor([2, 3]))


def test_a_reader_verifies_each_record_once(cache_dir, tmp_path):
    cache = copy_of(cache_dir, tmp_path)
    reader = GaussianCache(cache)
    reader.lookup(torch.tensor([5]))
    rewrite_shard(cache / shard_name(1), lambda records: records.__setitem__((1, 7), records[1, 7] ^ 1))
    reader.lookup(torch.tensor([5]))  # verified at its first read: not read again for its checksum
    with pytest.raises(CacheError, match="the record of frame 5 fails its checksum"):
        GaussianCache(cache).lookup(torch.tensor([5]))  # a new reader (a new run) checks it


def test_non_finite_targets_behind_valid_checksums_are_named_when_read(cache_dir, tmp_path):
    cache = copy_of(cache_dir, tmp_path)
    record = {f.name: f for f in GaussianCache(cache).manifest.record}
    rewrite_shard(cache / shard_name(0), lambda records: nan_depth(records, record, 3, np.arange(4)))
    with pytest.raises(
        CacheError,
        match=rf"^Gaussian cache shard {cache / shard_name(0)} holds non-finite depth "
        r"targets for frame 3; delete the shard and rerun the pass$",
    ):
        GaussianCache(cache).lookup(torch.tensor([1, 3]))


def test_non_finite_targets_behind_valid_checksums_are_recomputed_by_the_pass(
    cache_dir, tabletop_root, tmp_path, capsys
):
    cache = copy_of(cache_dir, tmp_path)
    record = {f.name: f for f in GaussianCache(cache).manifest.record}
    rewrite_shard(cache / shard_name(0), lambda records: nan_depth(records, record, 3, np.arange(4)))
    summary = run_precompute(precompute_config(tabletop_root, cache))
    assert (
        f"{cache / shard_name(0)} is damaged (the depth targets of frame 3 are not finite): computing it again"
        in capsys.readouterr().out
    )
    assert (summary["shards_written"], summary["shards_skipped"]) == (1, 2)
    assert (cache / shard_name(0)).read_bytes() == (cache_dir / shard_name(0)).read_bytes()


def test_the_pass_refuses_non_finite_targets_before_writing_them():
    grid = (1, 2, 2)
    targets = TargetMaps(
        semantic=torch.zeros(2, *grid, 4),
        depth=torch.ones(2, *grid),
        alpha=torch.zeros(2, *grid),
        valid=torch.ones(2, *grid, dtype=torch.bool),
    )
    targets.semantic[1, 0, 0, 0, 0] = float("inf")
    with pytest.raises(
        ValueError, match=r"^the semantic targets of frame 11 are not finite \(as stored\): nothing was written$"
    ):
        shard_tensors(torch.tensor([10, 11]), targets)
    targets.semantic[1, 0, 0, 0, 0] = 7e4  # finite in float32, inf once stored as float16
    with pytest.raises(ValueError, match="the semantic targets of frame 11 are not finite"):
        shard_tensors(torch.tensor([10, 11]), targets)


def test_an_edited_manifest_is_named_rather_than_its_good_shards(cache_dir, tmp_path):
    cache = copy_of(cache_dir, tmp_path)
    manifest = json.loads((cache / "manifest.json").read_text())
    manifest["fingerprint"]["teacher_config"]["tau_alpha"] = 0.5
    (cache / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(
        CacheError,
        match=rf"^{cache / 'manifest.json'} was changed after the pass wrote it \(its checksum "
        r"no longer matches its content\), so its shards cannot be trusted to match it: "
        r"rerun lerobot-gaussianwam-precompute into a new --output_dir$",
    ):
        GaussianCache(cache)


def test_a_truncated_shard_is_named_before_training_and_a_rerun_of_the_pass_repairs_it(
    cache_dir, tabletop_root, tmp_path
):
    cache = copy_of(cache_dir, tmp_path)
    good = (cache / shard_name(2)).read_bytes()
    (cache / shard_name(2)).write_bytes(good[:-100])
    with pytest.raises(
        CacheError,
        match=rf"^Gaussian cache shard {cache / shard_name(2)} is corrupt \(truncated\); "
        r"delete it and rerun the pass$",
    ):
        step_for(cache, tabletop_root).open()  # when the preprocessor is made: before the first step
    rewrite_shard(cache / shard_name(0), lambda records: records.__setitem__((0, 5), records[0, 5] ^ 1))
    summary = run_precompute(precompute_config(tabletop_root, cache))
    assert (summary["shards_written"], summary["shards_skipped"]) == (2, 1)
    assert all((cache / shard_name(k)).read_bytes() == (cache_dir / shard_name(k)).read_bytes() for k in range(3))
    step_for(cache, tabletop_root).open()


def re_recorded(tabletop_root: Path, tmp_path: Path, change_tasks: bool) -> Path:
    """A copy of the dataset as if re-recorded with as many episodes and frames: another task
    string, or other values in its first frame."""
    copy = tmp_path / "re_recorded"
    shutil.copytree(tabletop_root, copy)
    if change_tasks:
        tasks = pq.read_table(copy / "meta" / "tasks.parquet")
        renamed = tasks.set_column(tasks.schema.get_field_index("task"), "task", pa.array(["push the blue box"]))
        pq.write_table(renamed, copy / "meta" / "tasks.parquet")
    else:
        path = copy / "data" / "chunk-000" / "file-000.parquet"
        table = pq.read_table(path)
        states = table.column("observation.state").to_pylist()
        states[0] = [value + 0.1 for value in states[0]]
        column = pa.array(states, type=table.schema.field("observation.state").type)
        pq.write_table(
            table.set_column(table.schema.get_field_index("observation.state"), "observation.state", column), path
        )
    return copy


@pytest.mark.parametrize("change_tasks", [True, False])
def test_a_re_recorded_dataset_with_the_same_counts_is_refused(cache_dir, tabletop_root, tmp_path, change_tasks):
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    other = LeRobotDatasetMetadata("local/tabletop", root=re_recorded(tabletop_root, tmp_path, change_tasks))
    original = LeRobotDatasetMetadata("local/tabletop", root=tabletop_root)
    assert (other.total_episodes, other.total_frames) == (original.total_episodes, original.total_frames)
    assert dataset_identity(LeRobotDatasetMetadata("local/tabletop", root=tabletop_root)) == dataset_identity(original)
    with pytest.raises(
        CacheError,
        match=r"does not match the dataset \(content: cache '[0-9a-f]{16}' vs dataset "
        r"'[0-9a-f]{16}'\); the dataset's content differs from what the targets were "
        r"made from \(re-recorded or edited since\): rerun lerobot-gaussianwam-precompute",
    ):
        GaussianCache(cache_dir).check_dataset(other)


def test_a_pass_stopped_by_bad_cameras_names_them_and_does_not_block_a_corrected_rerun(tabletop_root, tmp_path):
    broken = tmp_path / "broken_dataset"
    shutil.copytree(tabletop_root, broken)
    channels = broken / SIM_CHANNELS_DIR / "episode_000000.safetensors"
    with safe_open(channels, "pt") as f:
        metadata = f.metadata()
    tensors = load_file(channels)
    tensors["extrinsics"][2, 1, 0, 3] = float("nan")
    channels.write_bytes(save(tensors, metadata=metadata))
    output = tmp_path / "cache"
    with pytest.raises(
        ValueError,
        match=r"^frame 2, camera observation.images.side: extrinsics contain NaN or inf; "
        r"no target was written for shard 0$",
    ):
        run_precompute(precompute_config(broken, output))
    assert (output / "manifest.json").is_file() and not list(output.glob("shard-*"))
    summary = run_precompute(precompute_config(tabletop_root, output, steps=4))  # another setting, the right data
    assert summary["shards_written"] == 3
    assert CacheManifest.read(output).fingerprint["teacher_config"]["optim"]["steps"] == 4


def test_zero_focal_lengths_and_negative_depth_are_refused_naming_the_view(plane_two_views):
    depth, intrinsics, extrinsics = plane_two_views
    features = torch.zeros(1, 2, 64, 14, 14)
    teacher = GaussianTeacher()
    flat = intrinsics.clone()
    flat[0, 1, 1, 1] = 0.0
    with pytest.raises(
        TeacherInputError, match=r"^intrinsics have focal lengths that are not positive \(fx, fy must be > 0\)$"
    ) as error:
        teacher.prepare(depth, torch.ones_like(depth), flat, extrinsics, features)
    assert error.value.where == (0, 1)
    negative = depth.clone()
    negative[0, 0, 3, 3] = -0.5
    with pytest.raises(
        TeacherInputError, match=r"^depth has negative values \(missing geometry is NaN, inf or 0\)$"
    ) as error:
        teacher.prepare(negative, torch.ones_like(depth), intrinsics, extrinsics, features)
    assert error.value.where == (0, 0)


def test_the_pass_output_must_be_new_empty_or_a_cache(tabletop_root, tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    with pytest.raises(
        OutputRefused,
        match=rf"^--output_dir={mine} holds files and is not a Gaussian cache \(it has no "
        r"manifest.json\): pass a new or empty directory, or the cache to resume$",
    ):
        precompute_config(tabletop_root, mine)
    starting = tmp_path / "starting"
    starting.mkdir()
    (starting / ".manifest.json.k2b9x.tmp").write_text("{")  # another process of the pass writing it
    assert precompute_config(tabletop_root, starting).output_dir == starting
    (tmp_path / "file").write_text("")
    with pytest.raises(OutputRefused, match=r"is a file, not a directory: pass a new directory for the cache"):
        precompute_config(tabletop_root, tmp_path / "file")
    assert (mine / "notes.txt").read_text() == "keep me" and sorted(p.name for p in tmp_path.iterdir()) == [
        "file",
        "mine",
        "starting",
    ]


@pytest.mark.parametrize(
    "setting, message",
    [
        ({"shard_size": -4}, r"--shard_size must be an integer >= 1, got -4"),
        ({"batch_size": 0}, r"--batch_size must be an integer >= 1, got 0"),
        ({"report_frames": -1}, r"--report_frames must be an integer >= 0, got -1"),
        ({"num_shards": 2, "shard_index": 2}, r"--shard_index must be an integer >= 0 and <= 1, got 2"),
        ({"device": "cuda"}, r"--device=cuda, but this machine has no CUDA GPU that torch can use: pass --device=cpu"),
        ({"device": "tpu"}, r"--device='tpu' is not a torch device"),
    ],
)
def test_pass_settings_are_refused_where_they_are_parsed(tabletop_root, tmp_path, setting, message):
    if "cuda" in setting.values() and torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    with pytest.raises(ConfigError, match=message):
        precompute_config(tabletop_root, tmp_path / "cache", **setting)
    assert not (tmp_path / "cache").exists()


def test_a_policy_image_without_a_token_is_refused(tabletop_root, tmp_path):
    with pytest.raises(
        ConfigError, match=r"image size 0x0 gives no token: 1 views of 32-px tokens need at least 32x32"
    ):
        GaussianWamFastWamConfig(preset="tiny", device="cpu", image_size=(0, 0))


@pytest.mark.parametrize("name", ["lambda_g", "lambda_sem", "lambda_depth", "lambda_alpha"])
def test_non_finite_distillation_weights_are_refused(name):
    with pytest.raises(ConfigError, match=rf"^{name} must be a finite number >= 0, got nan$"):
        GaussianWamFastWamConfig(preset="tiny", device="cpu", **{name: float("nan")})


def test_a_file_given_as_the_cache_is_named_as_a_file(tmp_path):
    file = tmp_path / "gaussian_cache"
    file.write_text("")
    config = GaussianWamFastWamConfig(preset="tiny", device="cpu", gaussian_cache=str(file))
    with pytest.raises(
        CacheError,
        match=rf"^--policy.gaussian_cache={file} is a file; a Gaussian cache is the directory "
        r"lerobot-gaussianwam-precompute writes \(with manifest.json and its shards\)$",
    ):
        targets_step_for(config)


def test_cache_files_are_written_with_the_users_umask(cache_dir):
    mode = 0o666 & ~_umask()
    for path in [
        cache_dir / "manifest.json",
        cache_dir / shard_name(0),
        cache_dir / "report" / "quality.json",
        *cache_dir.glob("report/*.png"),
    ]:
        assert stat.S_IMODE(path.stat().st_mode) == mode, path


def test_sim_channels_are_written_with_the_users_umask(tabletop_root):
    mode = 0o666 & ~_umask()
    for path in (tabletop_root / SIM_CHANNELS_DIR).iterdir():
        assert stat.S_IMODE(path.stat().st_mode) == mode, path
    assert stat.S_IMODE(tabletop_root.stat().st_mode) == 0o777 & ~_umask()


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def test_the_pass_without_arguments_says_what_it_needs_in_one_line(tmp_path, monkeypatch, capsys):
    import huggingface_hub.constants

    from lerobot_gaussianwam.precompute import main

    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)  # HF_HUB_OFFLINE=1, read at import
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exit_info:
        main([])
    assert exit_info.value.code == 2
    assert capsys.readouterr() == (
        "",
        "lerobot-gaussianwam-precompute: --dataset.repo_id is required: the LeRobotDataset to read "
        "(with --dataset.root=<its folder> for one on this machine)\n",
    )
    with pytest.raises(SystemExit) as exit_info:
        main(["--dataset.repo_id=local/tabletop"])
    assert exit_info.value.code == 2
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert (
        out == ""
        and len(lines) == 1
        and lines[0].startswith(
            "lerobot-gaussianwam-precompute: dataset 'local/tabletop' is not on this machine and could not be fetched from the Hub"
        )
    )
    assert lines[0].endswith("pass --dataset.root=<the dataset's directory>, or go online")
