"""``gaussianwam_targets``: a LeRobot processor step that joins each frame's cached
Gaussian targets to a training batch, by the batch's ``index``.

It is registered in lerobot's ``ProcessorStepRegistry``, so it is saved with a
preprocessor and rebuilt by ``PolicyProcessorPipeline.from_pretrained``; its
cache directory can be overridden there:

    PolicyProcessorPipeline.from_pretrained(
        checkpoint, config_filename="policy_preprocessor.json",
        overrides={"gaussianwam_targets": {"cache_dir": "/new/place/gaussian_cache"}},
    )

Any policy's preprocessor can carry it (``insert_targets_step``); the targets
arrive as ``observation.gaussian.*`` (or ``observation.teacher2d.*``) batch keys.
A transition without ``index`` (an environment observation at inference)
passes through untouched, so a training checkpoint still evaluates without its
cache; the cache is opened at the first training batch.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.processor import DeviceProcessorStep, ProcessorStep, ProcessorStepRegistry, TransitionKey

from ..cache import CacheError, GaussianCache
from ..dataset_identity import dataset_identity
from ..lerobot_internals import runtime_dataset_meta
from ..gaussian_field.layout import layout_dict
from .config import DistillationConfig
from .targets import check_distill_mode, target_keys

STEP_NAME = "gaussianwam_targets"
DEFAULT_CACHE_DIR = "gaussian_cache"  # inside the dataset root


@ProcessorStepRegistry.register(name=STEP_NAME)
@dataclass
class GaussianTargetsStep(ProcessorStep):
    """Adds the cached targets of the batch's frames to its observation.

    Args:
        cache_dir: the cache written by ``lerobot-gaussianwam-precompute``.
        distill_mode: ``gaussian`` (T_sem, T_depth, T_alpha, T_valid) or ``direct_2d``
            (the teachers' own maps; the cache must hold them).
        layout: the token layout the targets must be on (``layout_dict``), camera
            order included; None accepts the cache's.
        feature_dim: channels the semantic targets must have; None accepts the cache's.
        dataset: the dataset identity (``dataset_identity.dataset_identity``) the cache must
            have been made from; None skips the check.
    """

    cache_dir: str
    distill_mode: str = "gaussian"
    layout: dict | None = None
    feature_dim: int | None = None
    dataset: dict | None = None
    _cache: GaussianCache | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        check_distill_mode(self.distill_mode)
        self.cache_dir = str(self.cache_dir)

    def open(self) -> GaussianCache:
        """The cache, opened and checked once (a clear error for a missing or mismatched one)."""
        if self._cache is None:
            root = Path(self.cache_dir)
            _refuse_file(root, f"the {STEP_NAME} step's cache_dir")
            if not root.is_dir():
                raise CacheError(
                    f"Gaussian cache {root} does not exist: training needs its targets (evaluating or exporting "
                    "the policy does not). Rerun lerobot-gaussianwam-precompute, or point the preprocessor's "
                    f"{STEP_NAME} step at the cache's new place (its cache_dir)"
                )
            cache = GaussianCache(root)
            if self.dataset is not None:
                cache.check_dataset_identity(self.dataset)
            if self.layout is not None:
                cache.check_layout(self.layout)
            if self.feature_dim is not None:
                cache.check_feature_dim(self.feature_dim)
            if self.distill_mode == "direct_2d":
                cache.check_direct_2d()
            cache.check_shards()  # a missing, foreign or truncated shard is named before the first step
            self._cache = cache
        return self._cache

    def __call__(self, transition: dict) -> dict:
        observation = transition.get(TransitionKey.OBSERVATION)
        index = (transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}).get("index")
        keys = target_keys(self.distill_mode)
        if index is None or observation is None or all(key in observation for key in keys.values()):
            return transition  # an inference observation, or targets from dataset columns
        index = torch.as_tensor(index)
        targets = self.open().lookup(index, direct=self.distill_mode == "direct_2d")
        transition = dict(transition)
        transition[TransitionKey.OBSERVATION] = {
            **observation,
            **{keys[name]: value.to(index.device) for name, value in targets.items()},
        }
        return transition

    def get_config(self) -> dict[str, Any]:
        return {
            "cache_dir": self.cache_dir,
            "distill_mode": self.distill_mode,
            "layout": self.layout,
            "feature_dim": self.feature_dim,
            "dataset": self.dataset,
        }

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        # The targets are training-only batch keys, not policy input features.
        return features


def _refuse_file(root: Path, what: str) -> None:
    if root.exists() and not root.is_dir():
        raise CacheError(
            f"{what}={root} is a file; a Gaussian cache is the directory lerobot-gaussianwam-precompute "
            "writes (with manifest.json and its shards)"
        )


def insert_targets_step(pipeline, step: GaussianTargetsStep):
    """Put ``step`` into a preprocessor before its first device step (so the targets
    travel to the policy's device with the rest of the batch), or last if it has none."""
    position = next(
        (i for i, s in enumerate(pipeline.steps) if isinstance(s, DeviceProcessorStep)), len(pipeline.steps)
    )
    pipeline.steps.insert(position, step)
    return pipeline


def without_targets_step(pipeline):
    """``pipeline`` without its targets step: what deploys (the export) and what reads other
    datasets than the cache's (the study's analyses) keep."""
    pipeline.steps = [s for s in pipeline.steps if not isinstance(s, GaussianTargetsStep)]
    return pipeline


def targets_step_for(config: DistillationConfig, dataset_meta=None) -> GaussianTargetsStep | None:
    """The targets step of a GaussianWAM policy's training preprocessor, checked against
    its cache now; None when distillation is off or there is no cache (the targets then
    come as dataset columns, or the first batch says they are missing).

    The cache is ``config.gaussian_cache``, else ``<dataset root>/gaussian_cache``; the
    dataset is ``dataset_meta``, else the one ``make_policy`` attached to the config."""
    if not config.distillation_enabled:
        return None
    dataset_meta = runtime_dataset_meta(config, dataset_meta)
    if config.gaussian_cache is not None:
        root = Path(config.gaussian_cache)
        _refuse_file(root, "--policy.gaussian_cache")
        if not root.is_dir():
            raise CacheError(
                f"--policy.gaussian_cache={root} does not exist: run lerobot-gaussianwam-precompute "
                "into it, or pass the directory it wrote"
            )
    elif dataset_meta is not None and (Path(dataset_meta.root) / DEFAULT_CACHE_DIR).is_dir():
        root = Path(dataset_meta.root) / DEFAULT_CACHE_DIR
    else:
        return None
    step = GaussianTargetsStep(
        cache_dir=str(root.resolve()),
        distill_mode=config.distill_mode,
        layout=layout_dict(config.token_layout),
        feature_dim=config.target_feature_dim,
        dataset=dataset_identity(dataset_meta) if dataset_meta is not None else None,
    )
    step.open()  # a mismatched cache is refused before training starts
    return step


def add_targets_step(config: DistillationConfig, preprocessor, dataset_meta=None):
    """A base's processor factory calls this on its preprocessor (nothing happens when
    ``targets_step_for`` gives no step)."""
    step = targets_step_for(config, dataset_meta)
    return insert_targets_step(preprocessor, step) if step is not None else preprocessor


def check_checkpoint_step(checkpoint: str | Path | None, dataset_meta) -> None:
    """Refuse to train on ``dataset_meta`` from a checkpoint whose saved targets step reads
    another dataset's cache: lerobot-train reuses a checkpoint's processors as they were
    saved, so its targets would be looked up by this dataset's frame indices in the wrong
    cache. (Resuming on the same dataset passes.)"""
    path = Path(checkpoint) / "policy_preprocessor.json" if checkpoint is not None else None
    if dataset_meta is None or path is None or not path.is_file():
        return
    expected = dataset_identity(dataset_meta)
    for entry in json.loads(path.read_text()).get("steps", []):
        saved = entry.get("config", {}).get("dataset") if entry.get("registry_name") == STEP_NAME else None
        if saved is not None and saved != expected:
            raise CacheError(
                f"checkpoint {checkpoint} reads the Gaussian cache {entry['config'].get('cache_dir')} of dataset "
                f"{saved.get('repo_id')!r} ({saved.get('num_frames')} frames), not of {expected['repo_id']!r} "
                f"({expected['num_frames']} frames): to train on this dataset from its weights, export it "
                "(lerobot-gaussianwam-export) and start a new run with --policy.base_weights=<the export>"
            )
