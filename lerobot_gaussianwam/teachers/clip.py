"""Semantic teacher: frozen CLIP ViT patch tokens, projected to 64-D.

transformers' ``CLIPVisionModel`` (``openai/clip-vit-base-patch16`` by default,
or any local directory) gives ``last_hidden_state[:, 1:]``: one token per
16 x 16 patch, 14 x 14 at 224 px. Each camera image is resized whole to the
model's input size (no centre crop, so the token grid covers exactly the
image that the geometry teacher sees) and normalised with CLIP's statistics.

The projection to 64-D is a seeded random orthogonal map (rows of a QR factor),
not a PCA: it needs no pass over the data, it is the same for every dataset,
and it preserves inner products up to a common subspace, so cosine targets stay
meaningful. Its hash goes into the cache fingerprint, and the cache keeps a copy.
"""

from __future__ import annotations

import functools
import hashlib
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import Tensor

from ..image_frame import OF_ITS_IMAGES
from .interface import TeacherBatch, TeacherDefaults

if TYPE_CHECKING:
    from ..gaussian_field.config import FitConfig
    from .choice import TeacherArgs

CLIP_MODEL_ID = "openai/clip-vit-base-patch16"
MAP_FRAME = OF_ITS_IMAGES  # its feature maps are on the grid of the images it is given (the dataset's)
# CLIP's image normalisation (transformers' CLIPImageProcessor defaults).
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


def orthogonal_projection(in_dim: int, out_dim: int, seed: int = 0) -> Tensor:  # [in_dim, out_dim]
    """A fixed map with orthonormal columns, drawn from a seeded generator."""
    if out_dim > in_dim:
        raise ValueError(f"cannot project {in_dim}-D features orthogonally to {out_dim}-D")
    generator = torch.Generator().manual_seed(seed)
    q, r = torch.linalg.qr(torch.randn(in_dim, out_dim, generator=generator, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r))  # a unique factor, whatever the LAPACK build
    return q.float().contiguous()


def tensor_hash(tensor: Tensor) -> str:
    return hashlib.sha256(tensor.contiguous().numpy().tobytes()).hexdigest()[:16]


class ClipSemanticTeacher(TeacherDefaults):
    """images [B, V, 3, H, W] in [0, 1] -> features [B, V, feature_dim, g, g] (``interface.Teacher``;
    the model loads at the first batch, its config at construction)."""

    name = "clip"
    map_frame = MAP_FRAME
    reads = "images"

    def __init__(
        self,
        model_id_or_path: str = CLIP_MODEL_ID,
        feature_dim: int = 64,
        device: str = "cpu",
        projection_seed: int = 0,
    ):
        from transformers import CLIPVisionConfig

        self.model_id = str(model_id_or_path)
        config = CLIPVisionConfig.from_pretrained(self.model_id)
        self.image_size, self.patch_size = int(config.image_size), int(config.patch_size)
        self.device = device
        self.projection_seed = projection_seed
        self.projection = orthogonal_projection(int(config.hidden_size), feature_dim, projection_seed)
        self.mean = torch.tensor(CLIP_MEAN).view(1, 3, 1, 1)
        self.std = torch.tensor(CLIP_STD).view(1, 3, 1, 1)

    @classmethod
    def from_choice(cls, choice: TeacherArgs, fit: FitConfig, device: str) -> ClipSemanticTeacher:
        teacher = cls(choice.clip_model, fit.feature_dim, device, choice.projection_seed)
        if teacher.grid_size != fit.grid_size:
            raise ValueError(
                f"CLIP gives a {teacher.grid_size}x{teacher.grid_size} token grid, the fit's grid is "
                f"{fit.grid_size} (--fit.grid_size)"
            )
        return teacher

    @functools.cached_property
    def model(self):
        from transformers import CLIPVisionModel

        return CLIPVisionModel.from_pretrained(self.model_id).eval().to(self.device).requires_grad_(False)

    @property
    def grid_size(self) -> int:
        return self.image_size // self.patch_size

    @property
    def projection_hash(self) -> str:
        return tensor_hash(self.projection)

    def fingerprint(self) -> dict:
        return {
            "clip_model": self.model_id,
            "projection_seed": self.projection_seed,
            "projection_hash": self.projection_hash,
        }

    def files(self) -> dict[str, bytes]:
        from safetensors.torch import save

        return {"projection.safetensors": save({"projection": self.projection})}

    def __call__(self, batch: TeacherBatch) -> dict[str, Tensor]:
        return {"features": self.encode(batch.images)}

    @torch.no_grad()
    def encode(self, images: Tensor) -> Tensor:  # [B, V, 3, H, W] in [0, 1] -> [B, V, feature_dim, g, g]
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be [B, V, 3, H, W], got {list(images.shape)}")
        batch, views = images.shape[:2]
        x = images.flatten(0, 1).float()
        x = F.interpolate(
            x, size=(self.image_size, self.image_size), mode="bicubic", antialias=True, align_corners=False
        )
        x = ((x.clamp(0, 1) - self.mean) / self.std).to(self.device)
        tokens = self.model(pixel_values=x).last_hidden_state[:, 1:].float().cpu()  # [BV, g*g, hidden]
        features = tokens @ self.projection  # [BV, g*g, feature_dim]
        g = self.grid_size
        return features.transpose(1, 2).reshape(batch, views, -1, g, g)
