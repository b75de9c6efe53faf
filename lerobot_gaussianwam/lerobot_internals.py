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
    check that the cache was made from this dataset.
    """
    return getattr(policy_config, "_runtime_dataset_meta", None)
