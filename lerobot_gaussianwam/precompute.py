"""The preprocessing pass: Gaussian targets for every frame of a LeRobotDataset.

    lerobot-gaussianwam-precompute --dataset.repo_id=local/tabletop --dataset.root=outputs/tabletop \\
        --policy.type=gaussianwam_fastwam --teacher.geometry=sim --teacher.semantic=sim --batch_size=16

The targets are composed on the token layout of the policy they are for, in
the order that policy tiles its cameras: ``--policy.type=...`` with the same
``--policy.*`` flags as training, or ``--policy.path=`` a checkpoint. Frames
are processed shard by shard; each shard is fitted in the same batches on every
run and written atomically, so a rerun skips finished shards and an
interrupted pass, rerun, gives the same cache as an uninterrupted one. With
``torchrun --nproc_per_node=N`` (or ``accelerate launch`` on GPUs) each of the N
processes takes every N-th shard and rank 0 reports on the whole pass; without a
launcher, ``--num_shards=N --shard_index=i`` split it by hand (see sharding.py).
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import torch
from lerobot.configs import PreTrainedConfig
from tqdm import tqdm

from . import __version__
from .cache import (
    MANIFEST,
    CacheError,
    CacheManifest,
    save_manifest,
    shard_name,
    shard_problem,
    shard_tensors,
    write_shard,
)
from .commands import DatasetArgs, PolicyFromCheckpoint, parse_command, reported_user_errors
from .config_errors import check_device, check_number, reported_config_errors
from .dataset_identity import dataset_identity
from .distillation.config import DistillationConfig, configured_for_dataset
from .files import OutputRefused, atomic_write_bytes, temporary_glob
from .figures import save_target_overlay, save_teacher_figure, uint8_pictures, view_targets
from .sharding import gather_on_first, process_device, process_share
from .gaussian_field.cameras import TeacherInputError
from .gaussian_field.config import FitConfig
from .gaussian_field.layout import TokenLayout, layout_dict
from .gaussian_field.pipeline import GaussianTeacher, TeacherResult
from .gaussian_field.quality import QualityStats
from .gaussian_field.renderer import resolve_backend
from .gaussian_field.targets import TargetMaps
from .image_frame import CAMERA, ImageFrame, convert, teacher_frame
from .sim_channels import SimChannels
from .teachers.choice import TeacherArgs, make_teachers
from .teachers.interface import GEOMETRY_KEYS, SEMANTIC_KEYS, Teacher, TeacherBatch, checked_inputs
from .teachers.sim import camera_name


COMMAND = "lerobot-gaussianwam-precompute"
RENAMED_FLAGS = {"teacher.fit.": "fit."}  # former names, still taken


@dataclass
class PrecomputeConfig(PolicyFromCheckpoint):
    """The preprocessing pass: the Gaussian targets of every frame of ``--dataset``, composed on
    the token layout of ``--policy`` (``--policy.type`` with its flags, or ``--policy.path``)."""

    dataset: DatasetArgs = field(default_factory=DatasetArgs)
    # The GaussianWAM policy the targets are for: its token layout and camera order.
    policy: PreTrainedConfig | None = None
    teacher: TeacherArgs = field(default_factory=TeacherArgs)  # the frozen models: --teacher.geometry, ...
    fit: FitConfig = field(default_factory=FitConfig)  # the Gaussian field's fit to their maps
    # Also store the teachers' own maps on the token grid (what distill_mode=direct_2d trains on).
    direct_2d: bool = False
    output_dir: Path | None = None  # default: <dataset root>/gaussian_cache
    batch_size: int = 16
    shard_size: int = 256
    device: str = "cpu"
    num_shards: int = 1
    shard_index: int = 0
    report_frames: int = 3  # frames pictured in the quality report

    def __post_init__(self) -> None:
        with reported_config_errors():
            self.check()

    def check(self) -> None:
        """Every setting the pass takes, checked before any work (also when the config is built in Python)."""
        self.teacher.check(self.fit)
        check_number("--batch_size", self.batch_size, low=1, integer=True)
        check_number("--shard_size", self.shard_size, low=1, integer=True)
        check_number("--report_frames", self.report_frames, low=0, integer=True)
        check_number("--num_shards", self.num_shards, low=1, integer=True)
        check_number("--shard_index", self.shard_index, low=0, high=self.num_shards - 1, integer=True)
        check_device("--device", self.device)
        self.dataset.check_named()
        if self.dataset.root is not None:
            root = Path(self.dataset.root)
            if not (root / "meta" / "info.json").is_file():
                # Checked here: LeRobotDataset would try the Hub for it, and leave an empty directory behind.
                raise ValueError(
                    f"there is no dataset at --dataset.root={root} (no meta/info.json): record one, or fix the path"
                )
        if self.output_dir is not None:
            check_cache_directory(Path(self.output_dir))


def check_cache_directory(output: Path) -> None:
    """The pass writes into a new or empty directory, or resumes a cache; anything else is refused."""
    if output.exists() and not output.is_dir():
        raise OutputRefused(f"--output_dir={output} is a file, not a directory: pass a new directory for the cache")
    if output.is_dir() and not (output / MANIFEST).is_file() and any(_not_in_flight(output.iterdir())):
        raise OutputRefused(
            f"--output_dir={output} holds files and is not a Gaussian cache (it has no {MANIFEST}): "
            "pass a new or empty directory, or the cache to resume"
        )


def _not_in_flight(paths: Iterable[Path]) -> Iterator[Path]:
    """``paths`` less the pass's own temporary files: another process of the same pass
    (torchrun's other ranks, a SLURM array's other tasks) may be writing the manifest."""
    return (path for path in paths if not path.match(temporary_glob(MANIFEST)))


def policy_layout(policy: PreTrainedConfig | None, meta) -> TokenLayout:
    """The token layout (camera order included) of the policy the targets are for,
    with the dataset's cameras, exactly as the policy will see them in training."""
    if policy is None:
        raise ValueError(
            "the pass composes its targets for a policy: pass --policy.type=gaussianwam_fastwam (with the "
            "--policy.* flags you will train with) or --policy.path=CHECKPOINT"
        )
    if not isinstance(policy, DistillationConfig):
        raise ValueError(f"policy type {policy.type!r} has no Gaussian token layout; use a GaussianWAM policy type")
    return configured_for_dataset(policy, meta).token_layout


def _fingerprint(config: PrecomputeConfig, meta, layout: TokenLayout, geometry: Teacher, semantic: Teacher) -> dict:
    fit = dataclasses.asdict(config.fit)
    fit.pop("compile")  # how it ran, not what it computes
    teachers = {"geometry": config.teacher.geometry, "semantic": config.teacher.semantic}
    return {
        "dataset": dataset_identity(meta),
        "teachers": teachers | geometry.fingerprint() | semantic.fingerprint(),
        "teacher_config": fit,
        "layout": layout_dict(layout),
        "direct_2d": config.direct_2d,
        "package_version": __version__,
    }


def open_dataset(args: DatasetArgs):
    """The pass's dataset; one error naming it when it is neither at ``root`` nor on the Hub."""
    from huggingface_hub.errors import HfHubHTTPError, LocalEntryNotFoundError, OfflineModeIsEnabled
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    try:
        return LeRobotDataset(args.repo_id, root=args.root)
    except (HfHubHTTPError, LocalEntryNotFoundError, OfflineModeIsEnabled) as error:
        reason = str(error).splitlines()[0]
        raise ValueError(
            f"dataset {args.repo_id!r} is not on this machine and could not be fetched from the Hub "
            f"({reason}): pass --dataset.root=<the dataset's directory>, or go online"
        ) from None


def with_resolved_backend(config: PrecomputeConfig) -> PrecomputeConfig:
    """``config`` with its renderer's backend resolved for its device: the name the fit
    runs under and the cache's fingerprint records ("auto" and the names of earlier
    releases computed what their resolved backend computes)."""
    fit = config.fit
    render = dataclasses.replace(fit.render, backend=resolve_backend(fit.render.backend, config.device))
    return dataclasses.replace(config, fit=dataclasses.replace(fit, render=render))


def run_precompute(config: PrecomputeConfig) -> dict:
    config.check()
    config = with_resolved_backend(dataclasses.replace(config, device=process_device(config.device)))
    dataset = open_dataset(config.dataset)
    meta = dataset.meta
    layout = policy_layout(config.policy, meta)
    output = Path(config.output_dir) if config.output_dir else Path(meta.root) / "gaussian_cache"
    check_cache_directory(output)
    geometry, semantic = make_teachers(config.teacher, config.fit, config.device)
    manifest = CacheManifest(
        fingerprint=_fingerprint(config, meta, layout, geometry, semantic),
        shard_size=config.shard_size,
        num_frames=meta.total_frames,
        layout=layout_dict(layout),
        feature_dim=config.fit.feature_dim,
        direct_2d=config.direct_2d,
    )
    _claim_cache(output, manifest)
    for name, data in (geometry.files() | semantic.files()).items():
        atomic_write_bytes(output / name, data)

    with process_share(config.num_shards, config.shard_index) as share:
        mine = share.shards(manifest.num_shards)
        for k in mine:  # leftovers of an interrupted write of one of this process's shards
            for stale in output.glob(temporary_glob(shard_name(k))):
                stale.unlink()
        todo = _shards_to_compute(output, manifest, mine)
        start_time = time.perf_counter()
        teachers = PassTeachers(geometry, semantic)
        channels = SimChannels(meta.root) if "sim_channels" in teachers.reads and todo else None
        image_frames = pass_frames(geometry, semantic, channels)
        stats, pictures = _compute_shards(
            config, dataset, manifest, layout, output, todo, teachers, channels, image_frames
        )
        # the reporting process waits here for the others: the time is the whole pass's
        gathered = gather_on_first(share, (stats, len(todo), len(mine)))
        seconds = time.perf_counter() - start_time
    if not share.reports:
        return {
            "cache": str(output),
            "process": f"{share.index + 1} of {share.count}",
            "shards": mine,
            "shards_written": len(todo),
        }
    stats = QualityStats.merged([part[0] for part in gathered])
    written, taken = sum(part[1] for part in gathered), sum(part[2] for part in gathered)
    summary = {
        "cache": str(output),
        "frames": meta.total_frames,
        "shards_total": manifest.num_shards,
        "shards_written": written,
        "shards_skipped": taken - written,
        "processes": share.count,
        "seconds": seconds,
        "frames_per_second": stats.frames / seconds if stats.frames and seconds > 0 else None,
        "direct_2d": config.direct_2d,
        **_sizes(output, manifest),
        "quality": stats.summary(),
    }
    if written:
        _write_report(output, summary, pictures, layout, image_frames)
    return summary


def _claim_cache(output: Path, manifest: CacheManifest) -> None:
    """Write ``manifest`` unless ``output`` is a cache made the same way already. A cache
    made differently is refused when it holds shards; without any (a pass that failed
    before its first shard) its manifest is simply replaced."""
    if (output / MANIFEST).is_file():
        try:
            same = CacheManifest.read(output).to_json() == manifest.to_json()
        except CacheError:
            same = False
        if same:
            return
        if any(output.glob("shard-*.safetensors")):
            raise CacheError(
                f"{output} holds a cache made differently (another dataset, teacher or setting); "
                "pass another --output_dir or delete it"
            )
    save_manifest(output, manifest)


def _shards_to_compute(output: Path, manifest: CacheManifest, shards: list[int]) -> list[int]:
    """The ``shards`` that are missing, or there but not whole and right (verified in full:
    a damaged shard is computed again rather than trusted)."""
    todo = []
    for k in shards:
        if not (output / shard_name(k)).is_file():
            todo.append(k)
            continue
        problem = shard_problem(output, manifest, k)
        if problem is not None:
            print(f"{output / shard_name(k)} is damaged ({problem}): computing it again", flush=True)
            todo.append(k)
    return todo


@dataclass(frozen=True)
class PassFrames:
    """The frames the pass converts between: the dataset's stored images (which the cache's
    targets are in, as the policy sees them), the semantic teacher's maps, and the fit's,
    which are the geometry teacher's."""

    images: ImageFrame
    semantic: ImageFrame
    fit: ImageFrame


def pass_frames(geometry: Teacher, semantic: Teacher, channels: SimChannels | None) -> PassFrames:
    """Without simulator channels nothing relates the images to a physical camera: the
    images are taken as the cameras' own views (only the simulator teacher needs more)."""
    images = channels.image_frame if channels is not None else CAMERA
    return PassFrames(images, teacher_frame(semantic.map_frame, images), teacher_frame(geometry.map_frame, images))


@dataclass(frozen=True)
class PassTeachers:
    geometry: Teacher
    semantic: Teacher

    @property
    def reads(self) -> set[str]:
        return {self.geometry.reads, self.semantic.reads}

    def inputs(self, batch: TeacherBatch, frames: PassFrames) -> dict[str, torch.Tensor]:
        """The fit's inputs of ``batch``, the semantic features brought into the fit's frame."""
        inputs = checked_inputs(self.geometry, batch, GEOMETRY_KEYS) | checked_inputs(
            self.semantic, batch, SEMANTIC_KEYS
        )
        inputs["features"] = convert(inputs["features"], frames.semantic, frames.fit)  # [B, V, C, G, G]
        return inputs


def _compute_shards(
    config: PrecomputeConfig,
    dataset,
    manifest: CacheManifest,
    layout: TokenLayout,
    output: Path,
    todo: list[int],
    teachers: PassTeachers,
    channels: SimChannels | None,
    image_frames: PassFrames,
) -> tuple[QualityStats, list]:
    """Fit and write the shards ``todo``: their quality statistics and the first frames' pictures."""
    cameras = list(layout.cameras)
    teacher = GaussianTeacher(config.fit)
    stats = QualityStats()
    pictures: list[tuple[int, dict, TeacherResult]] = []
    frames_todo = sum(manifest.shard_range(k)[1] - manifest.shard_range(k)[0] for k in todo)
    with tqdm(total=frames_todo, unit="frame", desc="gaussian targets", dynamic_ncols=True) as bar:
        for k in todo:
            first, stop = manifest.shard_range(k)
            gaussian_parts, direct_parts = [], []
            for begin in range(first, stop, config.batch_size):
                end = min(begin + config.batch_size, stop)
                frames = [dataset[i] for i in range(begin, end)] if "images" in teachers.reads else None
                batch = TeacherBatch(
                    frames=range(begin, end),
                    cameras=tuple(cameras),
                    images=torch.stack([torch.stack([f[c] for c in cameras]) for f in frames]) if frames else None,
                    channels=channels.batch(list(range(begin, end)), cameras) if channels is not None else None,
                )
                inputs = teachers.inputs(batch, image_frames)
                try:
                    result = teacher(**{key: inputs[key].to(config.device) for key in (*GEOMETRY_KEYS, "features")})
                except TeacherInputError as error:
                    sample, view = error.where[:2]
                    raise ValueError(
                        f"frame {begin + sample}, camera {cameras[view]}: {error}; no target was written for shard {k}"
                    ) from None
                stats.add(result)
                gaussian, direct = result.token_targets(layout, image_frames.fit, image_frames.images)
                gaussian_parts.append(gaussian)
                if config.direct_2d:
                    direct_parts.append(direct)
                if len(pictures) < config.report_frames:
                    pictures.append((begin, frames[0] if frames else dataset[begin], _on_cpu(result)))
                bar.update(end - begin)
            direct = _cat(direct_parts) if config.direct_2d else None
            try:
                tensors = shard_tensors(torch.arange(first, stop), _cat(gaussian_parts), direct)
            except ValueError as error:  # non-finite targets
                raise ValueError(f"shard {k}: {error}") from None
            write_shard(output, k, {n: t.cpu() for n, t in tensors.items()}, manifest.digest)
    return stats, pictures


def _on_cpu(result: TeacherResult) -> TeacherResult:
    """A batch's result with its maps on the CPU, where the report draws them (the fit may run on a GPU)."""

    def moved(part):
        return dataclasses.replace(
            part,
            **{
                f.name: getattr(part, f.name).cpu()
                for f in dataclasses.fields(part)
                if isinstance(getattr(part, f.name), torch.Tensor)
            },
        )

    return dataclasses.replace(
        result, observation=moved(result.observation), rendered=moved(result.rendered), targets=moved(result.targets)
    )


def _cat(parts: list[TargetMaps]) -> TargetMaps:
    return TargetMaps(*(torch.cat([getattr(p, n) for p in parts]) for n in ("semantic", "depth", "alpha", "valid")))


def _sizes(output: Path, manifest: CacheManifest) -> dict:
    gaussian = sum(field.nbytes for field in manifest.record if not field.name.startswith("direct_"))
    on_disk = sum(p.stat().st_size for p in output.glob("shard-*.safetensors"))
    return {"bytes_per_frame_gaussian": gaussian, "bytes_per_frame_on_disk": on_disk / max(manifest.num_frames, 1)}


def _write_report(output: Path, summary: dict, pictures, layout: TokenLayout, image_frames: PassFrames) -> None:
    """Per pictured frame, the fit (``frame_*.png``, in the fit's frame) and the cached targets
    over the dataset's images (``frame_*_targets.png``, as the policy's tokens see them)."""
    report = output / "report"
    names = [camera_name(c) for c in layout.cameras]
    for index, frame, result in pictures:  # the first frame of a batch: row 0
        obs, row = result.observation, 0
        stored = torch.stack([frame[c] for c in layout.cameras])  # [V, 3, H, W], the dataset's images
        images = uint8_pictures(convert(stored, image_frames.images, image_frames.fit))  # shown as the fit's maps are
        save_teacher_figure(
            report / f"frame_{index:06d}.png",
            images,
            torch.where(obs.geo_valid, obs.depth, torch.nan)[row],
            result.rendered.depth[row],
            result.rendered.alpha[row],
            result.targets.valid[row],
            result.rendered.features[row],
            view_names=names,
            title=f"frame {index}",
        )
        tokens, _ = result.token_targets(layout, image_frames.fit, image_frames.images)
        cached = view_targets(dataclasses.asdict(tokens), layout, row)
        save_target_overlay(
            report / f"frame_{index:06d}_targets.png",
            uint8_pictures(stored),
            **cached,
            view_names=names,
            title=f"frame {index}: the cached targets on the dataset's images",
        )
    atomic_write_bytes(report / "quality.json", json.dumps(summary, indent=2).encode())


def print_summary(summary: dict) -> None:
    if "quality" not in summary:  # a process that is not the distributed world's rank 0
        shards = ", ".join(map(str, summary["shards"])) or "none"
        print(
            f"process {summary['process']}: shards {shards} ({summary['shards_written']} written); "
            "rank 0 reports on the whole pass"
        )
        return
    q = summary["quality"]
    fps = summary["frames_per_second"]
    lines = [
        f"Gaussian cache     {summary['cache']}",
        f"frames             {summary['frames']} in {summary['shards_total']} shards "
        f"({summary['shards_written']} written, {summary['shards_skipped']} already done"
        + (f", by {summary['processes']} processes)" if summary["processes"] > 1 else ")"),
        f"throughput         {fps:.2f} frames/s over {summary['seconds']:.1f} s"
        if fps
        else "throughput         nothing to do",
        f"size per frame     {summary['bytes_per_frame_gaussian'] / 1024:.1f} KB of Gaussian targets, "
        f"{summary['bytes_per_frame_on_disk'] / 1024:.1f} KB on disk"
        + (" with the direct 2D maps" if summary["direct_2d"] else ""),
    ]
    if q["frames"]:
        lines += [
            f"valid fraction     {q['valid_fraction']:.3f}   coverage on geometry {q['coverage_on_geometry']:.3f}",
            f"depth rel. error   median {q['depth_rel_error_median']:.4f}, mean {q['depth_rel_error_mean']:.4f}",
            f"semantic cosine    {q['semantic_cosine_mean']:.4f} +- {q['semantic_cosine_std'] or 0:.4f}",
            f"report             {summary['cache']}/report/",
        ]
    print("\n".join(lines))


def main(argv: list[str] | None = None) -> None:
    with reported_user_errors(COMMAND):
        config = parse_command(COMMAND, PrecomputeConfig, argv, renamed=RENAMED_FLAGS)
        summary = run_precompute(config)
    print_summary(summary)


if __name__ == "__main__":
    main()
