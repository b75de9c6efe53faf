"""The private parts of lerobot 0.6.1 this package relies on, in one place.

Each function says which internal it reaches and why no public API serves.
When lerobot moves, this is the module to mend.
"""

from __future__ import annotations

from typing import Any


def runtime_dataset_meta(policy_config) -> Any | None:
    """The dataset metadata ``make_policy`` attached to a policy config, or None.

    lerobot-train builds the policy (``make_policy(cfg, ds_meta=...)``) before the
    processors, but passes the dataset's metadata to a policy's processor factory
    only for reward models; ``make_policy`` keeps it on the config as
    ``_runtime_dataset_meta`` (lerobot's own groot processor reads it the same way).
    The targets step needs it to find ``<dataset root>/gaussian_cache`` and to
    check that the cache was made from this dataset; Cosmos Policy's value step
    reads the episodes' ends from it.
    """
    return getattr(policy_config, "_runtime_dataset_meta", None)


def take_fastwam_auto_base(config) -> str | None:
    """The base checkpoint FastWAM made this config's ``pretrained_path`` by itself, taken
    back out of it (``pretrained_path`` becomes None); None when FastWAM did not.

    FastWAMConfig starts a fresh run from ``base_model_id`` by setting ``pretrained_path``
    to it and marking that with the private ``_auto_pretrained_path``. lerobot-train then
    loads the processors of that checkpoint too, not the policy's own, and a GaussianWAM
    policy's own preprocessor carries the targets step; no public API tells the two
    kinds of ``pretrained_path`` apart.
    """
    if not getattr(config, "_auto_pretrained_path", False):
        return None
    base = str(config.pretrained_path)
    config.pretrained_path = None
    config._auto_pretrained_path = False
    return base
