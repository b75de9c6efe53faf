"""The offline teacher cache: distillation targets of every frame of a dataset.

A cache is a directory with ``manifest.json`` (what the targets were made from:
its fingerprint) and safetensors shards ``shard-00000.safetensors``, ... Shard
k holds the global frame indices ``[k * shard_size, (k + 1) * shard_size)`` as

    index     [n]        int64   global frame index
    records   [n, R]     uint8   one record of R bytes per frame

A record is the frame's targets on the token grid [F, h, w] of the layout
(``manifest.layout``, camera order included), little-endian, back to back:

    depth            [F, h, w]      float32   T_depth
    semantic         [F, h, w, C]   float16   T_sem
    alpha            [F, h, w]      float16   T_alpha
    valid            [F, h, w]      uint8     T_valid
    checksum         []             uint64    of the fields above

followed, only in a cache made with the direct 2D maps (``manifest.direct_2d``),
by the teachers' own maps (the direct 2D baseline's targets):

    direct_depth     [F, h, w]      float32
    direct_semantic  [F, h, w, C]   float16
    direct_valid     [F, h, w]      uint8     M_geo on the token grid
    direct_checksum  []             uint64    of the three direct fields

(``record_fields`` gives the byte offsets). A frame is one contiguous read: a
random training batch costs one read per frame, whatever the cache's size, and
the reads of a batch are all requested before the first is waited for
(``bench/cache_loading.py``: 1.7 ms a batch of 32 from disk at LIBERO's size).

A cache proves its content. A checksum is the 64-bit xxh3 of a part's bytes,
seeded with the frame's global index (so a record copied to another frame fails
too); a reader verifies each record, its checksum and that its targets are finite,
the first time it reads it (the first epoch pays, 1.07x a batch at LIBERO's size;
later epochs read verified records at the old cost), and an error names the shard
and the frame. Opening a cache for training checks the manifest's
own checksum and every shard's header and size, so a truncated or foreign shard is
named before the first step. The pass refuses non-finite targets before it writes
them; the pass's verification of finished shards checks both.

Every file is written under a temporary name and renamed, so a shard on disk
is always whole; a rerun verifies the shards that are there and recomputes the
missing or damaged ones, in the same batches, so an interrupted and resumed pass
writes the same bytes as an uninterrupted one.
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import xxhash
from safetensors.torch import load, save
from torch import Tensor

from .dataset_identity import dataset_identity
from .files import atomic_write_bytes
from .gaussian_field.layout import TokenLayout, layout_dict, layout_from_dict
from .gaussian_field.targets import TargetMaps

MANIFEST = "manifest.json"
# 2: one record per frame; direct 2D maps optional (manifest.direct_2d); the layout records its camera order.
# 3: a checksum ends each part of a record; the manifest carries its own checksum; content in the dataset identity.
CACHE_VERSION = 3
CHECKSUM = np.dtype("<u8")
_WILL_NEED = getattr(os, "POSIX_FADV_WILLNEED", None)  # not on every OS; reads are then requested one by one
READ_AHEAD = 64  # frames whose reads are in flight together (each holds a file open meanwhile)


class CacheError(ValueError):
    """A cache that cannot serve a dataset: mismatched, incomplete or corrupt."""


@dataclass(frozen=True)
class RecordField:
    name: str
    dtype: np.dtype
    shape: tuple[int, ...]  # of one frame
    offset: int  # bytes from the start of the record

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.shape)) * self.dtype.itemsize


def record_fields(token_grid: tuple[int, int, int], feature_dim: int, direct_2d: bool) -> tuple[RecordField, ...]:
    """The fields of a frame's record, in order, with their byte offsets."""
    grid = tuple(token_grid)
    specs = [
        ("depth", "<f4", grid),
        ("semantic", "<f2", (*grid, feature_dim)),
        ("alpha", "<f2", grid),
        ("valid", "|u1", grid),
        ("checksum", CHECKSUM, ()),
    ]
    if direct_2d:
        specs += [
            ("direct_depth", "<f4", grid),
            ("direct_semantic", "<f2", (*grid, feature_dim)),
            ("direct_valid", "|u1", grid),
            ("direct_checksum", CHECKSUM, ()),
        ]
    fields, offset = [], 0
    for name, dtype, shape in specs:
        field = RecordField(name, np.dtype(dtype), shape, offset)
        fields.append(field)
        offset += field.nbytes
    return tuple(fields)


def shard_name(shard: int) -> str:
    return f"shard-{shard:05d}.safetensors"


def record_checksums(part: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """The checksum of each row of ``part`` [n, bytes] uint8: xxh3-64 seeded with the
    row's global frame index ``indices`` [n]."""
    return np.array([xxhash.xxh3_64_intdigest(row, seed=int(i)) for row, i in zip(part, indices)], dtype=CHECKSUM)


def failed_checksums(part: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """The rows of ``part`` [n, bytes] uint8, record bytes followed by their checksum, whose
    checksum does not match (their positions in ``part``)."""
    stored = np.ascontiguousarray(part[:, -CHECKSUM.itemsize :]).view(CHECKSUM)[:, 0]
    return np.flatnonzero(stored != record_checksums(part[:, : -CHECKSUM.itemsize], indices))


def finite_rows(values: np.ndarray) -> np.ndarray:  # [n, ...] float16 or float32 -> [n] bool
    """Whether each row is finite, read from the exponent bits (all ones: inf or NaN); six
    times faster than ``np.isfinite`` on float16, which numpy computes element by element."""
    exponent = {2: np.uint16(0x7C00), 4: np.uint32(0x7F800000)}[values.dtype.itemsize]
    bits = np.ascontiguousarray(values).view(exponent.dtype).reshape(len(values), -1)
    return ((bits & exponent) != exponent).all(1)


def _check_finite(name: str, values: np.ndarray, indices: Tensor) -> None:  # as stored: float16 overflows too
    bad = ~finite_rows(values)
    if bad.any():
        raise ValueError(
            f"the {name} targets of frame {int(indices[bad.nonzero()[0][0]])} are not finite "
            "(as stored): nothing was written"
        )


def shard_tensors(indices: Tensor, gaussian: TargetMaps, direct: TargetMaps | None = None) -> dict[str, Tensor]:
    """The tensors of one shard from the token-grid targets of its frames (batch = frames);
    non-finite targets are refused, naming the frame."""
    grid, feature_dim = tuple(gaussian.valid.shape[1:]), gaussian.semantic.shape[-1]
    maps = {
        "depth": gaussian.depth,
        "semantic": gaussian.semantic,
        "alpha": gaussian.alpha,
        "valid": gaussian.valid,
    }
    if direct is not None:
        maps |= {"direct_depth": direct.depth, "direct_semantic": direct.semantic, "direct_valid": direct.valid}
    rows = indices.to(torch.int64).contiguous()
    columns, part = [], []
    for field in record_fields(grid, feature_dim, direct is not None):
        if field.dtype == CHECKSUM:  # closes the fields since the last checksum
            joined = np.concatenate(part, axis=1)
            columns += [joined, record_checksums(joined, rows.numpy())[:, None].view(np.uint8)]
            part = []
            continue
        with np.errstate(over="ignore"):  # a value float16 cannot hold becomes inf, refused just below
            values = maps[field.name].detach().cpu().numpy().astype(field.dtype)
        if field.dtype.kind == "f":
            _check_finite(field.name, values, rows)
        if values.shape[1:] != field.shape:
            raise ValueError(
                f"{field.name} targets have shape {list(values.shape[1:])}, the record holds {list(field.shape)}"
            )
        part.append(np.ascontiguousarray(values).view(np.uint8).reshape(len(values), field.nbytes))
    return {"index": rows, "records": torch.from_numpy(np.concatenate(columns, axis=1))}


def write_shard(root: Path, shard: int, tensors: dict[str, Tensor], fingerprint: str) -> Path:
    """Write a shard atomically (serialised in memory, then one atomic file write)."""
    path = root / shard_name(shard)
    # One metadata entry: safetensors writes a metadata map in hash order, which
    # differs between processes, and the bytes of a shard must not.
    metadata = {"gaussian_cache": json.dumps({"fingerprint": fingerprint, "shard": shard}, sort_keys=True)}
    atomic_write_bytes(path, save(tensors, metadata=metadata))
    return path


@dataclass
class CacheManifest:
    fingerprint: dict  # dataset identity, teachers and their config, layout, package version
    shard_size: int
    num_frames: int
    layout: dict  # layout_dict(TokenLayout): name, frames, view_tokens, cameras
    feature_dim: int
    direct_2d: bool = False  # the shards also hold the teachers' own maps
    version: int = CACHE_VERSION

    @property
    def num_shards(self) -> int:
        return -(-self.num_frames // self.shard_size)

    @property
    def digest(self) -> str:
        text = json.dumps(self.fingerprint, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    @property
    def record(self) -> tuple[RecordField, ...]:
        return record_fields(layout_from_dict(self.layout).token_grid, self.feature_dim, self.direct_2d)

    def shard_range(self, shard: int) -> tuple[int, int]:
        start = shard * self.shard_size
        return start, min(start + self.shard_size, self.num_frames)

    def _content(self) -> dict:
        return {
            "version": self.version,
            "fingerprint": self.fingerprint,
            "shard_size": self.shard_size,
            "num_frames": self.num_frames,
            "layout": self.layout,
            "feature_dim": self.feature_dim,
            "direct_2d": self.direct_2d,
        }

    def to_json(self) -> str:
        content = self._content()
        return json.dumps(content | {"checksum": _checksum_of(content)}, indent=2, sort_keys=True)

    @classmethod
    def read(cls, root: Path) -> "CacheManifest":
        path = Path(root) / MANIFEST
        if not path.is_file():
            raise CacheError(f"{root} is not a Gaussian cache: it has no {MANIFEST}")
        try:
            data = json.loads(path.read_text())
            version = int(data["version"])
        except (ValueError, KeyError, TypeError) as error:
            raise CacheError(f"{path} is not a valid cache manifest: {error}") from None
        if version != CACHE_VERSION:
            raise CacheError(
                f"{path} is a version {version} cache; this package reads version "
                f"{CACHE_VERSION}: rerun lerobot-gaussianwam-precompute into a new --output_dir"
            )
        try:
            manifest = cls(
                fingerprint=data["fingerprint"],
                shard_size=int(data["shard_size"]),
                num_frames=int(data["num_frames"]),
                layout=data["layout"],
                feature_dim=int(data["feature_dim"]),
                direct_2d=bool(data["direct_2d"]),
                version=version,
            )
        except (ValueError, KeyError, TypeError) as error:
            raise CacheError(f"{path} is not a valid cache manifest: {error}") from None
        if data.get("checksum") != _checksum_of({k: v for k, v in data.items() if k != "checksum"}):
            raise CacheError(
                f"{path} was changed after the pass wrote it (its checksum no longer matches its "
                "content), so its shards cannot be trusted to match it: rerun lerobot-gaussianwam-precompute "
                "into a new --output_dir"
            )
        return manifest


def _checksum_of(content: dict) -> str:
    return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()[:16]


def read_safetensors_header(path: Path) -> tuple[dict, int]:
    """A safetensors file's header (tensor dtypes, shapes and data offsets, ``__metadata__``)
    and where its data begins. The format is the published one: an 8-byte little-endian
    header length, then the header as JSON. Read by hand because ``safe_open`` reads much
    of a file when it opens it (measured on a cold 3.4 MB shard: 1.9 ms, against 0.12 ms
    for the header alone), and the first batches of a run open a new shard for almost
    every frame (1,055 shards at LIBERO's size)."""
    with open(path, "rb") as f:
        prefix = f.read(8)
        if len(prefix) != 8:
            raise ValueError("shorter than a safetensors header")
        (length,) = struct.unpack("<Q", prefix)
        header = json.loads(f.read(length))
    return header, 8 + length


class _Shard:
    """Where one shard's records are on disk. Opening reads only the header: the shard's
    own metadata must name this cache's fingerprint and this shard, and it must hold one
    record per frame of the shard."""

    def __init__(self, path: Path, shard: int, frames: int, digest: str, record_bytes: int) -> None:
        try:
            header, data_start = read_safetensors_header(path)
            stamp = json.loads(header.get("__metadata__", {}).get("gaussian_cache", "{}"))
            records, index = header["records"], header["index"]
            begin, end = records["data_offsets"]
        except (OSError, ValueError, KeyError, TypeError) as error:
            raise CacheError(
                f"Gaussian cache shard {path} is corrupt ({error}); delete it and rerun the pass"
            ) from None
        if stamp != {"fingerprint": digest, "shard": shard} or index["shape"] != [frames]:
            raise CacheError(
                f"Gaussian cache shard {path} is not shard {shard} of this cache ({frames} frames); "
                "delete it and rerun the pass"
            )
        if (
            records["dtype"] != "U8"
            or records["shape"] != [frames, record_bytes]
            or end - begin != frames * record_bytes
        ):
            raise CacheError(
                f"Gaussian cache shard {path} holds records of shape {records['shape']}, the manifest "
                f"says [{frames}, {record_bytes}]; delete it and rerun the pass"
            )
        if path.stat().st_size < data_start + end:
            raise CacheError(f"Gaussian cache shard {path} is corrupt (truncated); delete it and rerun the pass")
        self.path, self.start, self.record_bytes = path, data_start + begin, record_bytes

    def open_record(self, offset: int, span: tuple[int, int]):
        """Frame ``offset``'s record bytes ``span``: an open file positioned at them, their
        read already requested from the OS (so the reads of a batch overlap)."""
        f = open(self.path, "rb", buffering=0)
        position = self.start + offset * self.record_bytes + span[0]
        if _WILL_NEED is not None:
            os.posix_fadvise(f.fileno(), position, span[1] - span[0], _WILL_NEED)
        f.seek(position)
        return f

    def read(self, f, buffer: np.ndarray) -> None:
        with f:
            if f.readinto(memoryview(buffer)) != len(buffer):
                raise CacheError(
                    f"Gaussian cache shard {self.path} is corrupt (truncated); delete it and rerun the pass"
                )


class GaussianCache:
    """Reads the targets of any frames by global index: one read of each frame's record
    (no shard is loaded, no file is held open), so a batch costs the same at any cache size."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.manifest = CacheManifest.read(self.root)
        self._record = self.manifest.record
        self._record_bytes = sum(f.nbytes for f in self._record)
        self._shards: dict[int, _Shard] = {}
        # Per record part: whether this reader has verified it already.
        self._verified = {
            False: np.zeros(self.manifest.num_frames, dtype=bool),
            True: np.zeros(self.manifest.num_frames if self.manifest.direct_2d else 0, dtype=bool),
        }

    @property
    def cameras(self) -> list[str]:
        return list(self.manifest.layout.get("cameras", []))

    def check_dataset(self, meta) -> None:
        """Refuse a cache that was made from another dataset (or another version of it)."""
        self.check_dataset_identity(dataset_identity(meta))

    def check_dataset_identity(self, expected: dict) -> None:
        found = self.manifest.fingerprint.get("dataset", {})
        differing = sorted(k for k in expected if found.get(k) != expected[k])
        if differing:
            details = ", ".join(f"{k}: cache {found.get(k)!r} vs dataset {expected[k]!r}" for k in differing)
            hint = (
                (
                    "; the dataset's content differs from what the targets were made from (re-recorded or edited "
                    "since): rerun lerobot-gaussianwam-precompute on it"
                )
                if "content" in differing
                else ""
            )
            raise CacheError(f"Gaussian cache {self.root} does not match the dataset ({details}){hint}")

    def check_layout(self, layout: TokenLayout | dict) -> None:
        """Refuse targets composed in another camera order or on another token grid."""
        expected = layout if isinstance(layout, dict) else layout_dict(layout)
        if expected.get("cameras") and self.cameras != list(expected["cameras"]):
            raise CacheError(
                f"Gaussian cache {self.root} composed its views in the camera order {self.cameras}, "
                f"the policy tiles its cameras as {list(expected['cameras'])}: rerun lerobot-gaussianwam-precompute "
                "with this policy's config"
            )
        if self.manifest.layout != expected:
            raise CacheError(
                f"Gaussian cache {self.root} is on the {self.manifest.layout} token layout, the policy uses {expected}"
            )

    def check_feature_dim(self, feature_dim: int) -> None:
        if self.manifest.feature_dim != feature_dim:
            raise CacheError(
                f"Gaussian cache {self.root} has {self.manifest.feature_dim}-D semantic targets, "
                f"the policy's target_feature_dim is {feature_dim}"
            )

    def check_direct_2d(self) -> None:
        if not self.manifest.direct_2d:
            raise CacheError(
                f"Gaussian cache {self.root} has no direct 2D maps, which distill_mode=direct_2d trains on: "
                "rerun lerobot-gaussianwam-precompute with --direct_2d=true"
            )

    def _shard(self, shard: int) -> _Shard:
        opened = self._shards.get(shard)
        if opened is None:
            path = self.root / shard_name(shard)
            if not path.is_file():
                raise CacheError(
                    f"Gaussian cache {self.root} has no {path.name}: run the preprocessing pass to completion"
                )
            start, stop = self.manifest.shard_range(shard)
            opened = self._shards[shard] = _Shard(path, shard, stop - start, self.manifest.digest, self._record_bytes)
        return opened

    def check_shards(self) -> None:
        """Open every shard: each must be there, be this cache's, and be as long as its
        header says (headers only; the records are verified as they are read)."""
        for shard in range(self.manifest.num_shards):
            self._shard(shard)

    def lookup(self, indices: Tensor, direct: bool = False) -> dict[str, Tensor]:
        """Targets of the frames ``indices`` [B], each [B, F, h, w(, C)] float32 (valid: bool):
        ``semantic``, ``depth``, ``alpha``, ``valid``; with ``direct``, the teachers' own
        maps ``semantic``, ``depth``, ``valid``."""
        if direct:
            self.check_direct_2d()
        indices = torch.as_tensor(indices).reshape(-1).to(torch.int64).cpu()
        num_frames = self.manifest.num_frames
        if indices.numel() == 0:
            raise CacheError("no frame indices to look up")
        if indices.min() < 0 or indices.max() >= num_frames:
            bad = indices[(indices < 0) | (indices >= num_frames)][0].item()
            raise CacheError(f"frame index {bad} has no target in Gaussian cache {self.root} ({num_frames} frames)")
        fields = [f for f in self._record if f.name.startswith("direct_") == direct]  # the part's checksum last
        span = (fields[0].offset, fields[-1].offset + fields[-1].nbytes)
        buffer = np.empty((len(indices), span[1] - span[0]), dtype=np.uint8)
        shards, offsets = np.divmod(indices.numpy(), self.manifest.shard_size)
        # The reads of up to READ_AHEAD frames are requested before the first is waited for:
        # on a cold cache the disk serves them together instead of one after another.
        for first in range(0, len(indices), READ_AHEAD):
            pending = []
            try:
                for shard, offset in zip(
                    shards[first : first + READ_AHEAD].tolist(), offsets[first : first + READ_AHEAD].tolist()
                ):
                    opened = self._shard(shard)
                    pending.append((opened, opened.open_record(offset, span)))
                for row, (opened, f) in enumerate(pending, start=first):
                    opened.read(f, buffer[row])
            finally:
                for _, f in pending:
                    f.close()
        out, columns = {}, {}
        for field in fields[:-1]:
            start = field.offset - span[0]
            column = columns[field] = np.ascontiguousarray(buffer[:, start : start + field.nbytes]).view(field.dtype)
            values = torch.from_numpy(column.reshape(len(indices), *field.shape))
            out[field.name.removeprefix("direct_")] = values.bool() if field.name.endswith("valid") else values.float()
        rows = indices.numpy()
        fresh = np.flatnonzero(~self._verified[direct][rows])  # rows this reader has not verified before
        if len(fresh):
            self._verify(buffer[fresh], columns, fresh, rows[fresh], shards[fresh])
            self._verified[direct][rows[fresh]] = True
        return out

    def _verify(
        self, records: np.ndarray, columns: dict, fresh: np.ndarray, indices: np.ndarray, shards: np.ndarray
    ) -> None:
        """Records [n, bytes] of one part end with the checksum of the rest; their float
        ``columns`` (rows ``fresh``) must be finite (a record written by another program may
        pass its checksum and still hold NaN)."""
        bad = failed_checksums(records, indices)
        if len(bad):
            raise CacheError(
                f"Gaussian cache shard {self.root / shard_name(int(shards[bad[0]]))} is corrupt: the record "
                f"of frame {int(indices[bad[0]])} fails its checksum; delete the shard and rerun the pass"
            )
        for field, column in columns.items():
            if field.dtype.kind != "f":
                continue
            bad = np.flatnonzero(~finite_rows(column if len(fresh) == len(column) else column[fresh]))
            if len(bad):
                raise CacheError(
                    f"Gaussian cache shard {self.root / shard_name(int(shards[bad[0]]))} holds non-finite "
                    f"{field.name.removeprefix('direct_')} targets for frame {int(indices[bad[0]])}; "
                    "delete the shard and rerun the pass"
                )


def shard_problem(root: Path, manifest: CacheManifest, shard: int) -> str | None:
    """What is wrong with shard ``shard`` of the cache at ``root`` (None: it is whole and
    right), read in full: its header, its frame indices, every record's checksums and
    finite targets."""
    path = Path(root) / shard_name(shard)
    if not path.is_file():
        return "missing"
    record = manifest.record
    record_bytes = sum(f.nbytes for f in record)
    start, stop = manifest.shard_range(shard)
    try:
        _Shard(path, shard, stop - start, manifest.digest, record_bytes)
        tensors = load(path.read_bytes())
    except (CacheError, OSError, ValueError, RuntimeError) as error:  # safetensors raises its own errors as these
        return str(error)
    indices = np.arange(start, stop)
    if not np.array_equal(tensors["index"].numpy(), indices):
        return "its frame indices are not the shard's"
    records = tensors["records"].numpy()
    part_start = 0
    for field in record:
        end = field.offset + field.nbytes
        if field.dtype == CHECKSUM:
            bad = failed_checksums(records[:, part_start:end], indices)
            if len(bad):
                return f"the record of frame {start + int(bad[0])} fails its checksum"
            part_start = end
        elif field.dtype.kind == "f":
            values = np.ascontiguousarray(records[:, field.offset : end]).view(field.dtype)
            bad = np.flatnonzero(~finite_rows(values))
            if len(bad):
                return f"the {field.name} targets of frame {start + int(bad[0])} are not finite"
    return None


def save_manifest(root: Path, manifest: CacheManifest) -> None:
    atomic_write_bytes(Path(root) / MANIFEST, manifest.to_json().encode())
