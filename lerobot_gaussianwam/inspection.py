"""lerobot-gaussianwam-inspect: pictures of training samples as a GaussianWAM policy receives them.

It takes lerobot-train's own flags (the same command line, with ``lerobot-gaussianwam-inspect``
in place of ``lerobot-train``) and builds what lerobot-train builds: the dataset with its image
transforms, the policy and its preprocessor, whose targets step reads the cache. For a few
frames it then draws the augmentation a training step would draw and pictures each camera's
image as the network sees it with the targets the heads are trained on drawn over it (depth,
coverage, valid mask, semantic PCA colours): the look to take before spending GPU-days.

    lerobot-gaussianwam-inspect --policy.type=gaussianwam_cosmos --policy.preset=tiny \\
        --dataset.repo_id=local/libero --dataset.root=outputs/libero --output_dir=outputs/inspect
"""

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import torch
from lerobot.configs.train import TrainPipelineConfig

from .commands import command_line, parse_command, reported_user_errors
from .config_errors import check_number, reported_config_errors
from .distillation.config import DistillationConfig
from .files import atomic_directory, atomic_write_bytes, check_output_directory
from .figures import save_target_overlay, uint8_pictures, view_targets
from .teachers.sim import camera_name

COMMAND = "lerobot-gaussianwam-inspect"
KIND = "inspection pictures"
DEFAULT_OUTPUT = Path("outputs/inspect")


@dataclass
class InspectConfig(TrainPipelineConfig):
    """lerobot-train's config, and ``samples``: how many frames to picture (drawn with
    ``seed`` from the whole dataset, as is each one's augmentation)."""

    samples: int = 4

    def __post_init__(self) -> None:
        with reported_config_errors():
            check_number("--samples", self.samples, low=1, integer=True)


def run_inspection(cfg: InspectConfig) -> dict:
    """Write one picture per sampled frame into ``cfg.output_dir``: the list of what it wrote."""
    from lerobot.datasets import make_dataset
    from lerobot.policies import make_policy

    output = Path(cfg.output_dir) if cfg.output_dir is not None else DEFAULT_OUTPUT
    check_output_directory(output, KIND)  # before any work: nothing of the user's is replaced
    cfg.output_dir = None  # lerobot-train's checks refuse an existing run directory: the pictures go elsewhere
    cfg.validate()  # --policy.path, presets: as lerobot-train reads them
    if not isinstance(cfg.policy, DistillationConfig):
        raise ValueError(
            f"policy type {cfg.policy.type!r} has no Gaussian targets to picture; use a GaussianWAM policy type"
        )
    if not cfg.policy.distillation_enabled:
        raise ValueError(
            "distillation is off for this policy (every distillation loss is switched off or lambda_g is 0): "
            "there are no targets to picture"
        )
    dataset = make_dataset(cfg)  # with --dataset.image_transforms, as lerobot-train applies them
    policy = make_policy(cfg.policy, ds_meta=dataset.meta, rename_map=cfg.rename_map).train()
    preprocessor = _preprocessor(cfg, policy, dataset)
    generator = torch.Generator().manual_seed(cfg.seed or 0)
    frames = torch.randperm(len(dataset), generator=generator)[: cfg.samples].sort().values.tolist()
    torch.manual_seed(cfg.seed or 0)
    batch = preprocessor(torch.utils.data.default_collate([dataset[i] for i in frames]))
    with torch.no_grad():
        images, targets = policy.training_views(batch)  # [B, V, 3, H, W], targets on the token grid
    layout = cfg.policy.token_layout
    names = [camera_name(c) for c in layout.cameras]
    written = []
    with atomic_directory(output, KIND) as staging:
        for row, index in enumerate(frames):
            pictures = uint8_pictures(images[row])  # [V, H, W, 3]
            maps = {name: tensor.cpu() for name, tensor in view_targets(targets, layout, row).items()}
            name = f"frame_{index:06d}.png"
            save_target_overlay(
                staging / name,
                pictures,
                **maps,
                view_names=names,
                title=f"frame {index}: {cfg.policy.type} as trained (seed {cfg.seed})",
            )
            written.append(name)
        summary = {
            "policy": cfg.policy.type,
            "dataset": str(dataset.root),
            "frames": frames,
            "seed": cfg.seed,
            "pictures": written,
        }
        atomic_write_bytes(staging / "inspection.json", json.dumps(summary, indent=2).encode())
    return {"output_dir": str(output), **summary}


def _preprocessor(cfg: InspectConfig, policy, dataset):
    """The preprocessor lerobot-train makes for a new run (a checkpoint's own, given the
    dataset's stats, for ``--policy.path``)."""
    from lerobot.policies import make_pre_post_processors

    kwargs: dict = {"dataset_stats": dataset.meta.stats}
    if cfg.policy.pretrained_path is not None:
        kwargs = {
            "preprocessor_overrides": {
                "device_processor": {"device": policy.config.device},
                "normalizer_processor": {
                    "stats": dataset.meta.stats,
                    "features": {**policy.config.input_features, **policy.config.output_features},
                    "norm_map": policy.config.normalization_mapping,
                },
                "rename_observations_processor": {"rename_map": cfg.rename_map},
            }
        }
    preprocessor, _ = make_pre_post_processors(
        policy_cfg=cfg.policy, pretrained_path=cfg.policy.pretrained_path, **kwargs
    )
    return preprocessor


def main(argv: list[str] | None = None) -> None:
    args = sys.argv[1:] if argv is None else argv
    with reported_user_errors(COMMAND):
        config = parse_command(COMMAND, InspectConfig, args)
        with command_line(COMMAND, args):  # TrainPipelineConfig.validate reads --policy.path there
            summary = run_inspection(config)
    print(f"{len(summary['pictures'])} pictures of frames {summary['frames']} in {summary['output_dir']}/")


if __name__ == "__main__":
    main()
