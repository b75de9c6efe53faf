"""Which LIBERO-Plus dimensions have official tasks that run here (``libero_plus.py`` runs them)."""

from __future__ import annotations

# The dimensions whose official LIBERO-Plus tasks run on LIBERO's own assets (envs/libero_plus.py);
# the others' need LIBERO-Plus's own assets, which are on the Hub only.
OFFICIAL_DIMENSIONS = ("camera", "robot", "language", "noise", "layout")
NEED_LIBERO_PLUS_ASSETS = ("light", "background")


def check_official_dimension(dimension: str) -> None:
    """Raise a ValueError that says why, unless LIBERO-Plus's official ``dimension`` tasks run here."""
    if dimension in NEED_LIBERO_PLUS_ASSETS:
        raise ValueError(
            f"LIBERO-Plus's official {dimension} tasks need its own assets, which are not on PyPI; "
            f"use --env.type=libero_perturbed --env.perturbation={dimension}"
        )
    if dimension not in OFFICIAL_DIMENSIONS:
        raise ValueError(f"--env.perturbation={dimension!r} is not one of {list(OFFICIAL_DIMENSIONS)}")
