"""Geometry teacher: Depth Anything 3's depth, depth confidence and cameras for all views of a frame.

The network is the ``depth-anything-3`` package's own (``DepthAnything3Net``, built
from the package's config of the checkpoint's ``model_name``); its published
checkpoints (``depth-anything/DA3-LARGE`` and its siblings) are a ``config.json``
naming the model and a ``model.safetensors`` of the package's ``DepthAnything3``
wrapper, whose network is its ``model.`` attribute. Only the network is used: the
package's ``inference`` API takes PIL images and writes exports.

All cameras of a frame go through one forward pass with view 0 as the reference view
(the package would pick one from three views on); the cameras it predicts share one
world frame and one arbitrary scale, which the fit's scale-free depth loss handles. Images are preprocessed as the package's
``upper_bound_resize`` does: the longer side resized to ``--teacher.da3_process_res``
(the package's default, 504), each
side then rounded to the nearest multiple of the patch size (14), normalised with
ImageNet's statistics; the resizes are torch's antialiased bicubic, where the package
uses OpenCV's (the same geometry, not the same bytes). Depth and confidence come back
on each camera's pixel grid, the intrinsics rescaled to it.

The package pins numpy<2 and a dozen exporters' dependencies the network does not
import, so it is installed without its dependencies: ``pip install --no-deps
depth-anything-3==0.1.1`` beside the ``[depth_anything_3]`` extra (what the network imports).
"""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import Tensor

from ..config_errors import MissingPackage, check_number
from ..image_frame import OF_ITS_IMAGES
from .interface import TeacherBatch, TeacherDefaults, inference_autocast, refuse_confidence_threshold_below_one
from .resampling import to_camera_grid, to_camera_intrinsics

if TYPE_CHECKING:
    from ..gaussian_field.config import FitConfig
    from .choice import TeacherArgs

DA3_MODEL_ID = "depth-anything/DA3-LARGE"
MAP_FRAME = OF_ITS_IMAGES  # its depth and cameras are of the images it is given (the dataset's)
PROCESS_RES = 504  # the package's default processing resolution (the longer side)
PATCH_SIZE = 14
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
CONFIG_FILE, WEIGHTS_FILE = "config.json", "model.safetensors"


class DepthAnything3LoadError(ValueError):
    pass


def _import_package():
    try:
        from depth_anything_3.cfg import create_object, load_config
        from depth_anything_3.registry import MODEL_REGISTRY
    except ImportError as error:
        raise MissingPackage(
            "--teacher.geometry=depth_anything_3 needs the depth-anything-3 package: pip install "
            "'lerobot_policy_gaussianwam[depth_anything_3]' && pip install --no-deps depth-anything-3==0.1.1 "
            f"({error})"
        ) from error
    return create_object, load_config, MODEL_REGISTRY


def build_network(model_name: str) -> torch.nn.Module:
    """The package's network for ``model_name`` (e.g. ``da3-large``), randomly initialised."""
    create_object, load_config, registry = _import_package()
    if model_name not in registry:
        raise DepthAnything3LoadError(f"Depth Anything 3 has no model {model_name!r}; it has {sorted(registry)}")
    return create_object(load_config(registry[model_name]))


def _checkpoint_files(model_id_or_path: str) -> tuple[Path, Path]:
    """(config.json, model.safetensors) from a local directory or the Hub."""
    path = Path(model_id_or_path)
    if path.is_dir():
        missing = [name for name in (CONFIG_FILE, WEIGHTS_FILE) if not (path / name).is_file()]
        if missing:
            raise DepthAnything3LoadError(f"{path} is not a Depth Anything 3 checkpoint: it has no {missing}")
        return path / CONFIG_FILE, path / WEIGHTS_FILE
    from huggingface_hub import hf_hub_download

    return Path(hf_hub_download(model_id_or_path, CONFIG_FILE)), Path(hf_hub_download(model_id_or_path, WEIGHTS_FILE))


def load_depth_anything_3(model_id_or_path: str = DA3_MODEL_ID) -> torch.nn.Module:
    """The network of a published checkpoint (or a directory laid out like one), in eval mode.

    The checkpoint is the package's ``DepthAnything3`` as huggingface_hub's mixin saves it
    (``safetensors.torch.save_model``: tensors the network shares are stored once), so it
    is read into a wrapper holding the network where ``DepthAnything3`` does, by the
    same library's ``load_model``, which knows the shared tensors."""
    from safetensors.torch import load_model

    config_path, weights = _checkpoint_files(str(model_id_or_path))
    model_name = json.loads(config_path.read_text()).get("model_name")
    if model_name is None:
        raise DepthAnything3LoadError(f"{config_path} names no model_name (e.g. 'da3-large')")
    wrapper = torch.nn.Module()
    wrapper.model = build_network(model_name)
    try:
        missing, unexpected = load_model(wrapper, str(weights), strict=False)
    except RuntimeError as error:  # a tensor of another shape
        reason = str(error).strip().splitlines()[-1].strip()
        raise DepthAnything3LoadError(f"{weights} is not a {model_name} checkpoint: {reason}") from None
    if missing or unexpected:
        missing, unexpected = sorted(missing), sorted(unexpected)
        details = [
            f"{len(missing)} missing (e.g. {missing[:3]})" if missing else "",
            f"{len(unexpected)} unexpected (e.g. {unexpected[:3]})" if unexpected else "",
        ]
        raise DepthAnything3LoadError(
            f"{weights} is not a {model_name} checkpoint: " + "; ".join(d for d in details if d)
        )
    return wrapper.model.eval().requires_grad_(False)


def processed_size(
    height: int, width: int, process_res: int = PROCESS_RES, patch_size: int = PATCH_SIZE
) -> tuple[int, int]:
    """(height, width) of the package's ``upper_bound_resize`` of a ``height`` x ``width`` image."""

    def nearest_multiple(x: int) -> int:
        down = (x // patch_size) * patch_size
        up = down + patch_size
        return up if abs(up - x) <= abs(x - down) else down

    scale = process_res / max(height, width)
    size = nearest_multiple(max(1, round(height * scale))), nearest_multiple(max(1, round(width * scale)))
    if min(size) < patch_size:
        raise ValueError(
            f"a {height}x{width} image is too narrow for Depth Anything 3's {process_res}-px preprocessing"
        )
    return size


class DepthAnything3GeometryTeacher(TeacherDefaults):
    """images [B, V, 3, H, W] in [0, 1] -> depth, confidence [B, V, H, W], intrinsics
    [B, V, 3, 3] (of the H x W images), extrinsics [B, V, 3, 4] (OpenCV
    camera-from-world, in the frame the network predicts). ``interface.Teacher``; the model loads at the
    first batch."""

    name = "depth_anything_3"
    map_frame = MAP_FRAME
    reads = "images"

    def __init__(
        self, model_id_or_path: str = DA3_MODEL_ID, device: str = "cpu", process_res: int = PROCESS_RES
    ) -> None:
        self.model_id = str(model_id_or_path)
        self.device = torch.device(device)
        self.process_res = process_res
        self.mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
        self.std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)

    @classmethod
    def from_choice(cls, choice: TeacherArgs, fit: FitConfig, device: str) -> DepthAnything3GeometryTeacher:
        _import_package()  # a missing package is named before the pass does any work
        return cls(choice.da3_model, device, choice.da3_process_res)

    @staticmethod
    def check_choice(choice: TeacherArgs, fit: FitConfig) -> None:
        refuse_confidence_threshold_below_one(fit, "Depth Anything 3")  # its confidences are exp(.) + 1
        check_number("--teacher.da3_process_res", choice.da3_process_res, low=PATCH_SIZE, integer=True)

    @functools.cached_property
    def model(self) -> torch.nn.Module:
        return load_depth_anything_3(self.model_id).to(self.device)

    def fingerprint(self) -> dict:
        return {"da3_model": self.model_id, "da3_preprocess": f"upper_bound_resize {self.process_res}"}

    def __call__(self, batch: TeacherBatch) -> dict[str, Tensor]:
        return self.predict(batch.images)

    def preprocess(self, images: Tensor) -> Tensor:  # [B, V, 3, H, W] in [0, 1] -> [B, V, 3, h, w] normalised
        size = processed_size(*images.shape[-2:], self.process_res)
        x = F.interpolate(
            images.flatten(0, 1).float(), size=size, mode="bicubic", align_corners=False, antialias=True
        ).clamp(0, 1)
        return ((x - self.mean) / self.std).unflatten(0, images.shape[:2])

    @torch.no_grad()
    def predict(self, images: Tensor) -> dict[str, Tensor]:
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be [B, V, 3, H, W], got {list(images.shape)}")
        height, width = images.shape[-2:]
        x = self.preprocess(images)
        with inference_autocast(self.device):
            # View 0 as the reference, whatever the number of views (the package picks one from 3 views on).
            out = self.model(x.to(self.device), export_feat_layers=[], ref_view_strategy="first")
        intrinsics = out["intrinsics"].float().cpu()
        processed = (*x.shape[-2:], 0)  # no rows cropped
        fov = 2 * torch.atan(x.shape[-1] / (2 * intrinsics[..., 0, 0]))
        if not (torch.isfinite(fov).all() and (fov > 1e-3).all()):
            raise ValueError(
                f"Depth Anything 3 predicted fields of view outside (0, pi): {fov.flatten().tolist()[:8]}; "
                "are these the published weights?"
            )
        return {
            "depth": to_camera_grid(out["depth"].float().cpu(), processed, (height, width), fill=math.nan),
            "confidence": to_camera_grid(out["depth_conf"].float().cpu(), processed, (height, width), fill=0.0),
            "intrinsics": to_camera_intrinsics(intrinsics, processed, (height, width)),
            "extrinsics": out["extrinsics"].float().cpu()[..., :3, :],
        }
