"""Geometry teacher: VGGT's depth, depth confidence and cameras for all views of a frame.

All cameras of a frame go through one forward pass (VGGT attends across them;
view 0 is the reference, so the world frame is camera 0's). Each image is
preprocessed as VGGT's own ``load_and_preprocess_images(mode="crop")`` does:
resized (bicubic) to ``img_size`` (518) pixels wide, the height scaled with
the aspect ratio and rounded to a multiple of the patch size (14), then
centre-cropped to ``img_size`` if taller. The outputs are mapped back to each
camera's own pixel grid: depth and confidence resampled, intrinsics rescaled;
rows cut by the crop come back as NaN depth and zero confidence.

VGGT's depth and translations share one arbitrary scale per sample (the
model normalises the scene), which the teacher's scale-free depth loss and
per-view confidence quantile handle.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import asdict, fields
from pathlib import Path
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import Tensor

from ..files import atomic_write_bytes
from ..image_frame import OF_ITS_IMAGES
from .interface import TeacherBatch, TeacherDefaults, inference_autocast, refuse_confidence_threshold_below_one
from .resampling import to_camera_grid, to_camera_intrinsics
from .vggt_model import VGGT, VGGTConfig, pose_encoding_to_cameras

if TYPE_CHECKING:
    from ..gaussian_field.config import FitConfig
    from .choice import TeacherArgs

VGGT_MODEL_ID = "facebook/VGGT-1B"
MAP_FRAME = OF_ITS_IMAGES  # its depth and cameras are of the images it is given (the dataset's)
WEIGHT_FILES = ("model.safetensors", "model.pt")
UNUSED_PREFIXES = ("point_head.", "track_head.")  # heads in the checkpoint that the teacher does not run


class VGGTLoadError(ValueError):
    pass


def _resolve(model_id_or_path: str) -> tuple[Path | None, Path]:
    """(config.json or None, weights file) from a local directory or the Hub."""
    path = Path(model_id_or_path)
    if path.is_dir():
        weights = next((path / n for n in WEIGHT_FILES if (path / n).is_file()), None)
        if weights is None:
            raise VGGTLoadError(f"{path} holds none of {list(WEIGHT_FILES)}")
        config = path / "config.json"
        return (config if config.is_file() else None), weights
    from huggingface_hub import hf_hub_download
    from huggingface_hub.errors import EntryNotFoundError

    try:
        config = Path(hf_hub_download(model_id_or_path, "config.json"))
    except EntryNotFoundError:
        config = None
    for name in WEIGHT_FILES:
        try:
            return config, Path(hf_hub_download(model_id_or_path, name))
        except EntryNotFoundError:
            continue
    raise VGGTLoadError(f"{model_id_or_path} on the Hub holds none of {list(WEIGHT_FILES)}")


def read_config(path: Path | None) -> VGGTConfig:
    """Our sizes from a config.json; keys it does not know (the published one's
    ``enable_*`` switches) are ignored."""
    if path is None:
        return VGGTConfig()
    raw = json.loads(path.read_text())
    known = {f.name for f in fields(VGGTConfig)}
    return VGGTConfig(**{k: v for k, v in raw.items() if k in known})


def read_state_dict(weights: Path) -> dict[str, Tensor]:
    if weights.suffix == ".safetensors":
        from safetensors.torch import load_file

        state = load_file(str(weights))
    else:
        state = torch.load(weights, map_location="cpu", weights_only=True)
        for key in ("model", "state_dict"):
            if isinstance(state.get(key), dict):
                state = state[key]
    return {
        k.removeprefix("module."): v
        for k, v in state.items()
        if not k.removeprefix("module.").startswith(UNUSED_PREFIXES)
    }


def load_vggt(model_id_or_path: str = VGGT_MODEL_ID) -> VGGT:
    """A VGGT in eval mode from a Hub id or a local directory (``model.safetensors``
    or a weights-only ``model.pt``, and optionally ``config.json``)."""
    config_path, weights = _resolve(str(model_id_or_path))
    model = VGGT(read_config(config_path))
    state = read_state_dict(weights)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    wrong = sorted(k for k in set(state) & set(expected) if state[k].shape != expected[k].shape)
    if missing or unexpected or wrong:
        details = [
            f"{len(missing)} missing (e.g. {missing[:3]})" if missing else "",
            f"{len(unexpected)} unexpected (e.g. {unexpected[:3]})" if unexpected else "",
            f"{len(wrong)} of another shape (e.g. {wrong[:3]})" if wrong else "",
        ]
        raise VGGTLoadError(f"{weights} is not a VGGT checkpoint of this size: " + "; ".join(d for d in details if d))
    model.load_state_dict(state)
    return model.eval().requires_grad_(False)


def save_vggt(model: VGGT, directory: str | Path) -> Path:
    """config.json and model.safetensors, each written atomically."""
    from safetensors.torch import save

    directory = Path(directory)
    atomic_write_bytes(directory / "config.json", json.dumps(asdict(model.config), indent=2).encode())
    state = {k: v.contiguous() for k, v in model.state_dict().items()}
    atomic_write_bytes(directory / "model.safetensors", save(state))
    return directory


def preprocess_size(height: int, width: int, img_size: int, patch_size: int) -> tuple[int, int, int]:
    """(resized height, width, rows cropped from the top) of VGGT's crop mode."""
    resized_height = round(height * (img_size / width) / patch_size) * patch_size
    if resized_height < patch_size:
        raise ValueError(f"a {height}x{width} image is too wide for VGGT's {img_size}-px preprocessing")
    crop_top = max(resized_height - img_size, 0) // 2
    return resized_height, img_size, crop_top


class VGGTGeometryTeacher(TeacherDefaults):
    """images [B, V, 3, H, W] in [0, 1] -> depth, confidence [B, V, H, W],
    intrinsics [B, V, 3, 3] (of the H x W images), extrinsics [B, V, 3, 4]
    (OpenCV camera-from-world, world = camera 0). ``interface.Teacher``; the model
    loads at the first batch."""

    name = "vggt"
    map_frame = MAP_FRAME
    reads = "images"

    def __init__(self, model_id_or_path: str = VGGT_MODEL_ID, device: str = "cpu") -> None:
        self.model_id = str(model_id_or_path)
        self.device = torch.device(device)

    @classmethod
    def from_choice(cls, choice: TeacherArgs, fit: FitConfig, device: str) -> VGGTGeometryTeacher:
        return cls(choice.vggt_model, device)

    @staticmethod
    def check_choice(choice: TeacherArgs, fit: FitConfig) -> None:
        refuse_confidence_threshold_below_one(fit, "VGGT")  # its confidences are 1 + exp(.)

    @functools.cached_property
    def model(self) -> VGGT:
        return load_vggt(self.model_id).to(self.device)

    def fingerprint(self) -> dict:
        return {"vggt_model": self.model_id, "vggt_preprocess": "crop"}

    def __call__(self, batch: TeacherBatch) -> dict[str, Tensor]:
        return self.predict(batch.images)

    @property
    def config(self) -> VGGTConfig:
        return self.model.config

    def preprocess(self, images: Tensor) -> tuple[Tensor, int]:  # -> [B, V, 3, h, w], rows cropped from the top
        height, width = images.shape[-2:]
        resized_height, resized_width, crop_top = preprocess_size(
            height, width, self.config.img_size, self.config.patch_size
        )
        x = F.interpolate(
            images.flatten(0, 1).float(),
            size=(resized_height, resized_width),
            mode="bicubic",
            align_corners=False,
            antialias=True,
        ).clamp(0, 1)
        crop_height = min(resized_height, self.config.img_size)
        x = x[:, :, crop_top : crop_top + crop_height]
        return x.unflatten(0, images.shape[:2]), crop_top

    @torch.no_grad()
    def predict(self, images: Tensor) -> dict[str, Tensor]:
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be [B, V, 3, H, W], got {list(images.shape)}")
        height, width = images.shape[-2:]
        x, _ = self.preprocess(images)
        with inference_autocast(self.device):
            out = self.model(x.to(self.device))
        pose_enc = out["pose_enc"].float().cpu()
        fov = pose_enc[..., 7:]
        if not ((fov > 0) & (fov < math.pi)).all():
            raise ValueError(
                f"VGGT predicted fields of view outside (0, pi): {fov.flatten().tolist()[:8]}; "
                "are these the published weights?"
            )
        extrinsics, intrinsics = pose_encoding_to_cameras(pose_enc, tuple(x.shape[-2:]))
        depth = out["depth"].float().cpu()
        confidence = out["depth_conf"].float().cpu()
        resized = preprocess_size(height, width, self.config.img_size, self.config.patch_size)
        return {
            "depth": to_camera_grid(depth, resized, (height, width), fill=math.nan),
            "confidence": to_camera_grid(confidence, resized, (height, width), fill=0.0),
            "intrinsics": to_camera_intrinsics(intrinsics, resized, (height, width)),
            "extrinsics": extrinsics,
        }
