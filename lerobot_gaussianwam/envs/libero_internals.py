"""The private parts of hf-libero (LIBERO's package on PyPI) this package relies on.

hf-libero finds its assets (meshes, textures) through ``get_assets_path``, which returns a
cached path held in a private module global and otherwise looks beside the package or
downloads them from the Hub. It has no public way to say where assets already installed
elsewhere are, so the offline set-up fills that cache.
"""

from __future__ import annotations

import inspect
from pathlib import Path

ASSETS_CACHE = "_assets_path_cache"  # the module global of ``libero.libero`` the lookup returns while it exists


def point_assets(libero_paths, assets: Path) -> None:
    """Make ``libero.libero`` (the module ``libero_paths``) find its assets at ``assets``,
    unless the package has its own beside it."""
    if not hasattr(libero_paths, ASSETS_CACHE):
        raise RuntimeError(
            f"hf-libero's libero.libero has no {ASSETS_CACHE} any more: mend "
            "lerobot_gaussianwam/envs/libero_internals.py for this hf-libero"
        )
    if not (Path(libero_paths.__file__).parent / "assets").is_dir():
        setattr(libero_paths, ASSETS_CACHE, str(assets))


def assets_lookup_reads_the_cache(libero_paths) -> bool:
    """Whether hf-libero's asset lookup still returns the cache ``point_assets`` fills."""
    return ASSETS_CACHE in inspect.getsource(libero_paths.get_assets_path)
