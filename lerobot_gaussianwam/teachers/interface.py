"""What a teacher of the preprocessing pass is, and the batch it reads.

A teacher is a frozen source of the Gaussian fit's inputs: a geometry teacher gives
``depth`` and ``confidence`` [B, V, H, W], ``intrinsics`` [B, V, 3, 3] (pixel-space,
centres at +0.5) and ``extrinsics`` [B, V, 3, 4] (OpenCV camera-from-world); a
semantic teacher gives ``features`` [B, V, C, G, G] on the teacher grid. The pass
loops over "the geometry teacher" and "the semantic teacher" (``teachers.choice``
names them) and knows nothing else of any one of them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol

import torch
from torch import Tensor

from ..image_frame import ImageFrame

GEOMETRY_KEYS = ("depth", "confidence", "intrinsics", "extrinsics")
SEMANTIC_KEYS = ("features",)
# What a teacher reads of a batch: the dataset's camera images, or the simulator
# channels recorded beside them (sim_channels.py).
Reads = Literal["images", "sim_channels"]


@dataclass(frozen=True)
class TeacherBatch:
    """One batch of the pass as the teachers see it; only what some teacher reads is loaded."""

    frames: range  # dataset indices
    cameras: tuple[str, ...]  # the image keys, in the policy's camera order
    images: Tensor | None  # [B, V, 3, H, W] in [0, 1]: the dataset's stored images
    channels: dict[str, Tensor] | None  # the simulator's depth, segmentation and cameras of these frames


class Teacher(Protocol):
    """A frozen teacher: its name, the frame its maps are in, what it adds to the cache's
    fingerprint, and a call from a batch to its share of the fit's inputs."""

    name: str
    # ``image_frame.CAMERA`` for maps of the physical camera, ``image_frame.OF_ITS_IMAGES``
    # for maps of whatever images it is given.
    map_frame: ImageFrame | str
    reads: Reads

    @classmethod
    def from_choice(cls, choice, fit, device: str) -> Teacher:
        """This teacher as ``teachers.choice.TeacherArgs`` sets it up, for the Gaussian fit
        ``fit`` (a ``FitConfig``: its grid and feature size) on ``device``."""
        ...

    @staticmethod
    def check_choice(choice, fit) -> None:
        """Refuse settings it cannot run with (``TeacherArgs``, the fit's), before any work."""
        ...

    def fingerprint(self) -> dict:
        """What the cache must record so that a different teacher's cache is refused
        (model, preprocessing, seeds). Cheap: no model is loaded for it."""
        ...

    def files(self) -> dict[str, bytes]:
        """Files the cache keeps beside its shards (e.g. a feature projection), by name."""
        ...

    def __call__(self, batch: TeacherBatch) -> dict[str, Tensor]:
        """The fit's inputs this teacher gives (GEOMETRY_KEYS or SEMANTIC_KEYS), on the CPU."""
        ...


class TeacherDefaults:
    """What a teacher without settings checks, records and keeps: nothing."""

    @staticmethod
    def check_choice(choice, fit) -> None:
        """Refuse settings of ``teachers.choice.TeacherArgs`` this teacher cannot run with."""

    def fingerprint(self) -> dict:
        return {}

    def files(self) -> dict[str, bytes]:
        return {}


def refuse_confidence_threshold_below_one(fit, teacher: str) -> None:
    """Teachers whose confidences are 1 + exp(.) (VGGT, Depth Anything 3) need a mask that
    an absolute threshold below 1 would not give: it keeps every cell."""
    mask = fit.geometry
    if mask.mode == "absolute" and mask.threshold < 1.0:
        raise ValueError(
            f"--fit.geometry.threshold={mask.threshold} keeps every {teacher} cell (its "
            "confidences are >= 1); use --fit.geometry.mode=quantile or a threshold above 1"
        )


def inference_autocast(device: torch.device):
    """How a frozen model runs: in bfloat16 on CUDA GPUs that have it (float16 before
    them), in float32 elsewhere."""
    if device.type != "cuda":
        return torch.autocast("cpu", enabled=False)
    dtype = torch.bfloat16 if torch.cuda.get_device_capability(device)[0] >= 8 else torch.float16
    return torch.autocast("cuda", dtype=dtype)


def checked_inputs(teacher: Teacher, batch: TeacherBatch, keys: tuple[str, ...]) -> dict[str, Tensor]:
    """The teacher's inputs for ``batch``; a teacher that leaves one out is named."""
    inputs = teacher(batch)
    missing = [key for key in keys if key not in inputs]
    if missing:
        raise ValueError(f"the {teacher.name!r} teacher gave {sorted(inputs)}, not {missing}")
    if inputs[keys[0]].shape[:2] != (len(batch.frames), len(batch.cameras)):
        raise ValueError(
            f"the {teacher.name!r} teacher gave {keys[0]} of shape {list(inputs[keys[0]].shape)} for "
            f"{len(batch.frames)} frames of {len(batch.cameras)} cameras"
        )
    return {key: inputs[key] for key in keys}
