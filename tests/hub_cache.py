"""A local Hugging Face cache, laid out as huggingface_hub lays out what it downloads, so that
the real loading code (``hf_hub_download``, ``snapshot_download``, ``from_pretrained``) finds
files by repository id with ``HF_HUB_OFFLINE=1``:

    <HF_HUB_CACHE>/models--<org>--<name>/blobs/<sha256 of the file>
                                        /snapshots/<revision>/<path>  -> ../../blobs/<sha256>
                                        /refs/main                    (the revision)
"""

from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path

from lerobot_gaussianwam.commands import offline_environment

REVISION = "0123456789abcdef0123456789abcdef01234567"  # any 40-hex commit id


def cache_repository(cache: Path, repo_id: str, files: dict[str, Path]) -> Path:
    """Put ``files`` (path in the repository -> a local file) in ``cache`` as ``repo_id``'s main
    revision; returns the snapshot directory."""
    repository = cache / f"models--{repo_id.replace('/', '--')}"
    snapshot = repository / "snapshots" / REVISION
    (repository / "blobs").mkdir(parents=True, exist_ok=True)
    for name, source in files.items():
        blob = repository / "blobs" / hashlib.sha256(Path(source).read_bytes()).hexdigest()
        if not blob.exists():
            shutil.copyfile(source, blob)
        link = snapshot / name
        link.parent.mkdir(parents=True, exist_ok=True)
        link.symlink_to(os.path.relpath(blob, link.parent))
    (repository / "refs").mkdir(exist_ok=True)
    (repository / "refs" / "main").write_text(REVISION)
    return snapshot


def folder_files(folder: Path) -> dict[str, Path]:
    """Every file under ``folder``, by its path relative to it."""
    return {str(path.relative_to(folder)): path for path in sorted(folder.rglob("*")) if path.is_file()}


def offline_with_cache(cache: Path) -> dict[str, str]:
    """The environment of a user's machine after the downloads: the Hub offline, this cache."""
    return offline_environment() | {"HF_HUB_CACHE": str(cache), "HF_HOME": str(cache.parent / "hf_home")}
