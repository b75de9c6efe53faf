"""What a Gaussian cache must match in a dataset: its name, size, cameras, format
revision, and content.

The counts alone do not tell two recordings apart (a dataset re-recorded from
another task with as many episodes and frames has the same ones), so the identity
also holds a digest of the dataset's content: its task strings, its episodes'
metadata (length, tasks, index range, and any per-episode statistics), its
statistics (which lerobot computes from every frame's values, images included)
and the stored values of the first frame of up to ``SAMPLED_EPISODES`` episodes
spread over the dataset (every column but the cameras': those are read for the
statistics, and reading a frame's images would read a whole row group of them).
All of it comes from the dataset's metadata and a few small columns of its data files.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

SAMPLED_EPISODES = 8
# Where an episode is stored, not what it holds: a dataset re-chunked on the Hub keeps its content.
LOCATION_PREFIXES = ("data/", "videos/", "meta/episodes/")


def dataset_identity(meta) -> dict:
    """The identity of a LeRobotDataset from its ``LeRobotDatasetMetadata``."""
    return {
        "repo_id": meta.repo_id,
        "revision": str(meta.info.get("codebase_version")),
        "num_frames": int(meta.total_frames),
        "num_episodes": int(meta.total_episodes),
        "fps": int(meta.fps),
        "camera_keys": sorted(meta.camera_keys),
        "content": content_digest(meta),
    }


def content_digest(meta) -> str:
    digest = hashlib.sha256()
    tasks = (
        [] if meta.tasks is None else sorted((int(row.task_index), str(task)) for task, row in meta.tasks.iterrows())
    )
    _feed(digest, {"tasks": tasks, "stats": _stored_stats(meta)})
    if meta.episodes is not None:
        columns = [c for c in meta.episodes.column_names if not c.startswith(LOCATION_PREFIXES)]
        _feed(digest, meta.episodes.select_columns(columns).data.table.to_pylist())
        for episode in _sampled_episodes(meta.total_episodes):
            _feed(digest, _first_frame(meta, episode))
    return digest.hexdigest()[:16]


def _stored_stats(meta) -> dict:
    """The statistics as the dataset stores them: ``meta.stats`` is what its users made of
    them (lerobot-train turns them into float32 tensors), which would hash differently."""
    from lerobot.datasets.utils import STATS_PATH

    path = Path(meta.root) / STATS_PATH
    return json.loads(path.read_text()) if path.is_file() else {}


def _sampled_episodes(num_episodes: int) -> list[int]:
    return sorted({int(e) for e in np.linspace(0, num_episodes - 1, min(num_episodes, SAMPLED_EPISODES))})


def _first_frame(meta, episode: int) -> dict:
    """The stored row of ``episode``'s first frame, every column but the cameras'."""
    import pyarrow.parquet as pq

    first = int(meta.episodes[episode]["dataset_from_index"])
    path = Path(meta.root) / meta.get_data_file_path(episode)
    columns = [name for name in pq.read_schema(path).names if name not in set(meta.camera_keys)]
    rows = pq.read_table(path, columns=columns, filters=[("index", "=", first)]).to_pylist()
    if len(rows) != 1:
        raise ValueError(f"{path} holds {len(rows)} rows of frame {first} (the first of episode {episode})")
    return rows[0]


def _feed(digest, value) -> None:
    """Hash ``value`` (JSON-like, with bytes and numpy arrays) by its content, independently
    of how it was stored: keys sorted, arrays as nested lists."""
    if isinstance(value, bytes):
        digest.update(b"b%d:" % len(value) + value)
    elif isinstance(value, dict):
        digest.update(b"{")
        for key in sorted(value):
            digest.update(json.dumps(str(key)).encode())
            _feed(digest, value[key])
        digest.update(b"}")
    elif isinstance(value, (list, tuple)):
        digest.update(b"[")
        for item in value:
            _feed(digest, item)
        digest.update(b"]")
    elif isinstance(value, np.ndarray | np.generic):
        _feed(digest, value.tolist())
    else:
        digest.update(json.dumps(value).encode())
