"""VGGT (Wang et al., CVPR 2025), the parts the geometry teacher runs: the
alternating-attention aggregator over a DINOv2 ViT-L/14 (with registers), the
camera head and the depth (DPT) head.

Written in this project because no package ships VGGT. Module names follow
the published ``facebook/VGGT-1B`` checkpoint, so its ``aggregator.*``,
``camera_head.*`` and ``depth_head.*`` tensors load as they are
(``tests/data/vggt_1b_keys.txt`` lists them with their shapes). The point and
track heads are not built.

Conventions of the outputs:
- images in [0, 1], [B, S, 3, H, W], H and W multiples of the patch size;
  frame 0 of each sample is the reference (its camera defines the world frame);
- ``pose_enc`` [B, S, 9] = translation (3), quaternion (x, y, z, w: scalar
  last), field of view (vertical, horizontal) in radians;
- extrinsics [B, S, 3, 4] OpenCV camera-from-world ``[R | t]``; intrinsics
  [B, S, 3, 3] in pixels of the H x W input, principal point at the image centre;
- depth [B, S, H, W] z-depth (exp activation), confidence [B, S, H, W] = 1 + exp(.).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..gaussian_field.gaussians import quat_to_rotmat

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class VGGTConfig:
    """Sizes of a VGGT model; the defaults are those of VGGT-1B."""

    img_size: int = 518  # the input size the patch position embedding was trained at
    patch_size: int = 14
    embed_dim: int = 1024
    depth: int = 24  # frame / global attention block pairs
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    rope_frequency: float = 100.0
    init_values: float = 0.01  # LayerScale of the aggregator and camera-head blocks
    backbone_depth: int = 24  # DINOv2 blocks
    backbone_num_heads: int = 16
    camera_trunk_depth: int = 4
    camera_iterations: int = 4
    dpt_features: int = 256
    dpt_out_channels: tuple[int, int, int, int] = (256, 512, 1024, 1024)
    dpt_layers: tuple[int, int, int, int] = (4, 11, 17, 23)  # aggregator layers the DPT head reads

    def __post_init__(self) -> None:
        self.dpt_out_channels = tuple(self.dpt_out_channels)
        self.dpt_layers = tuple(self.dpt_layers)
        if any(not 0 <= i < self.depth for i in self.dpt_layers):
            raise ValueError(f"dpt_layers {self.dpt_layers} must index the {self.depth} aggregator layers")
        if self.embed_dim % self.num_heads or self.embed_dim % self.backbone_num_heads:
            raise ValueError(f"embed_dim {self.embed_dim} must divide into the attention heads")


# ----------------------------------------------------------------------------- transformer parts


class LayerScale(nn.Module):
    def __init__(self, dim: int, init_values: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init_values)))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int | None = None) -> None:
        super().__init__()
        self.fc1 = nn.Linear(in_dim, hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, out_dim or in_dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


def rope_tables(dim: int, length: int, frequency: float, device, dtype) -> tuple[Tensor, Tensor]:  # each [length, dim]
    inv_freq = 1.0 / frequency ** (torch.arange(0, dim, 2, device=device).float() / dim)
    angles = torch.arange(length, device=device, dtype=inv_freq.dtype)[:, None] * inv_freq[None]
    angles = torch.cat([angles, angles], dim=-1)
    return angles.cos().to(dtype), angles.sin().to(dtype)


def rotate_half(x: Tensor) -> Tensor:
    first, second = x.chunk(2, dim=-1)
    return torch.cat([-second, first], dim=-1)


def apply_rope_2d(x: Tensor, positions: Tensor, frequency: float) -> Tensor:
    """2D rotary embedding: the first half of each head's channels rotates with
    the row index, the second half with the column index.

    x: [B, heads, N, head_dim]; positions: [B, N, 2] integer (row, column).
    """
    half = x.shape[-1] // 2
    cos, sin = rope_tables(half, int(positions.max()) + 1, frequency, x.device, x.dtype)
    out = []
    for axis, part in enumerate(x.split(half, dim=-1)):
        c = F.embedding(positions[..., axis], cos)[:, None]
        s = F.embedding(positions[..., axis], sin)[:, None]
        out.append(part * c + rotate_half(part) * s)
    return torch.cat(out, dim=-1)


class Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int, qk_norm: bool = False, rope_frequency: float | None = None) -> None:
        super().__init__()
        self.num_heads = num_heads
        head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.q_norm = nn.LayerNorm(head_dim) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(head_dim) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim)
        self.rope_frequency = rope_frequency

    def forward(self, x: Tensor, positions: Tensor | None = None) -> Tensor:
        batch, tokens, dim = x.shape
        q, k, v = self.qkv(x).view(batch, tokens, 3, self.num_heads, -1).permute(2, 0, 3, 1, 4)
        q, k = self.q_norm(q), self.k_norm(k)
        if self.rope_frequency is not None and positions is not None:
            q = apply_rope_2d(q, positions, self.rope_frequency)
            k = apply_rope_2d(k, positions, self.rope_frequency)
        x = F.scaled_dot_product_attention(q, k, v)
        return self.proj(x.transpose(1, 2).reshape(batch, tokens, dim))


class Block(nn.Module):
    """Pre-norm transformer block with LayerScale."""

    def __init__(
        self,
        dim: int,
        num_heads: int,
        mlp_ratio: float,
        init_values: float,
        qk_norm: bool = False,
        rope_frequency: float | None = None,
        norm_eps: float = 1e-5,
    ) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=norm_eps)
        self.attn = Attention(dim, num_heads, qk_norm, rope_frequency)
        self.ls1 = LayerScale(dim, init_values)
        self.norm2 = nn.LayerNorm(dim, eps=norm_eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim, init_values)

    def forward(self, x: Tensor, positions: Tensor | None = None) -> Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), positions))
        return x + self.ls2(self.mlp(self.norm2(x)))


# ----------------------------------------------------------------------------- DINOv2 backbone


class PatchEmbed(nn.Module):
    def __init__(self, patch_size: int, dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, images: Tensor) -> Tensor:  # [N, 3, H, W] -> [N, h*w, dim]
        return self.proj(images).flatten(2).transpose(1, 2)


class DinoBackbone(nn.Module):
    """DINOv2 ViT with register tokens; returns the final-normed patch tokens."""

    def __init__(self, config: VGGTConfig) -> None:
        super().__init__()
        dim, grid = config.embed_dim, config.img_size // config.patch_size
        self.patch_size = config.patch_size
        self.num_register_tokens = config.num_register_tokens
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + grid * grid, dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, config.num_register_tokens, dim))
        self.mask_token = nn.Parameter(torch.zeros(1, dim), requires_grad=False)  # in the checkpoint, unused here
        self.patch_embed = PatchEmbed(config.patch_size, dim)
        self.blocks = nn.ModuleList(
            Block(dim, config.backbone_num_heads, config.mlp_ratio, init_values=1.0, norm_eps=1e-6)
            for _ in range(config.backbone_depth)
        )
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        for p in (self.cls_token, self.pos_embed, self.register_tokens):
            nn.init.trunc_normal_(p, std=0.02)

    def position_embedding(self, rows: int, cols: int) -> Tensor:  # [1, 1 + rows*cols, dim]
        pos = self.pos_embed
        grid = math.isqrt(pos.shape[1] - 1)
        if (rows, cols) == (grid, grid):
            return pos
        patch_pos = pos[:, 1:].float().reshape(1, grid, grid, -1).permute(0, 3, 1, 2)
        patch_pos = F.interpolate(patch_pos, size=(rows, cols), mode="bicubic", antialias=True)
        patch_pos = patch_pos.permute(0, 2, 3, 1).reshape(1, rows * cols, -1).to(pos.dtype)
        return torch.cat([pos[:, :1], patch_pos], dim=1)

    def forward(self, images: Tensor) -> Tensor:  # [N, 3, H, W] normalised -> [N, h*w, dim]
        n, _, height, width = images.shape
        x = torch.cat([self.cls_token.expand(n, -1, -1), self.patch_embed(images)], dim=1)
        x = x + self.position_embedding(height // self.patch_size, width // self.patch_size)
        x = torch.cat([x[:, :1], self.register_tokens.expand(n, -1, -1), x[:, 1:]], dim=1)
        for block in self.blocks:
            x = block(x)
        return self.norm(x)[:, 1 + self.num_register_tokens :]


# ----------------------------------------------------------------------------- aggregator


def frame_specific_tokens(tokens: Tensor, batch: int, frames: int) -> Tensor:
    """[1, 2, T, C] -> [batch * frames, T, C]: variant 0 for frame 0, variant 1 for the rest."""
    first = tokens[:, :1].expand(batch, 1, -1, -1)
    rest = tokens[:, 1:].expand(batch, frames - 1, -1, -1)
    return torch.cat([first, rest], dim=1).flatten(0, 1)


def patch_positions(
    rows: int, cols: int, special: int, count: int, device
) -> Tensor:  # [count, special + rows*cols, 2]
    """(row, column) of every token, patches from 1 so that the special tokens sit at 0."""
    grid = torch.cartesian_prod(torch.arange(rows, device=device), torch.arange(cols, device=device)) + 1
    positions = torch.cat([torch.zeros(special, 2, dtype=grid.dtype, device=device), grid])
    return positions[None].expand(count, -1, -1)


class Aggregator(nn.Module):
    """Alternates attention within each frame and across all frames of a sample."""

    def __init__(self, config: VGGTConfig) -> None:
        super().__init__()
        dim = config.embed_dim
        self.patch_size = config.patch_size
        self.patch_embed = DinoBackbone(config)

        def blocks() -> nn.ModuleList:
            return nn.ModuleList(
                Block(
                    dim,
                    config.num_heads,
                    config.mlp_ratio,
                    config.init_values,
                    qk_norm=True,
                    rope_frequency=config.rope_frequency,
                )
                for _ in range(config.depth)
            )

        self.frame_blocks = blocks()
        self.global_blocks = blocks()
        self.camera_token = nn.Parameter(torch.randn(1, 2, 1, dim) * 1e-6)
        self.register_token = nn.Parameter(torch.randn(1, 2, config.num_register_tokens, dim) * 1e-6)
        self.patch_start = 1 + config.num_register_tokens
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 1, 3, 1, 1), persistent=False)

    def forward(self, images: Tensor) -> list[Tensor]:  # [B, S, 3, H, W] -> per layer [B, S, P, 2 * dim]
        batch, frames, _, height, width = images.shape
        patches = self.patch_embed(((images - self.mean) / self.std).flatten(0, 1))
        tokens = torch.cat(
            [
                frame_specific_tokens(self.camera_token, batch, frames),
                frame_specific_tokens(self.register_token, batch, frames),
                patches,
            ],
            dim=1,
        )  # [B*S, P, C]
        count, dim = tokens.shape[1], tokens.shape[2]
        positions = patch_positions(
            height // self.patch_size, width // self.patch_size, self.patch_start, batch * frames, images.device
        )
        global_positions = positions.reshape(batch, frames * count, 2)
        outputs = []
        for frame_block, global_block in zip(self.frame_blocks, self.global_blocks):
            tokens = frame_block(tokens.reshape(batch * frames, count, dim), positions)
            frame_out = tokens.view(batch, frames, count, dim)
            tokens = global_block(tokens.reshape(batch, frames * count, dim), global_positions)
            outputs.append(torch.cat([frame_out, tokens.view(batch, frames, count, dim)], dim=-1))
        return outputs


# ----------------------------------------------------------------------------- camera head


class CameraHead(nn.Module):
    """Iteratively refined pose encoding from each frame's camera token."""

    def __init__(self, config: VGGTConfig) -> None:
        super().__init__()
        dim = 2 * config.embed_dim
        self.iterations = config.camera_iterations
        self.trunk = nn.Sequential(
            *(
                Block(dim, config.num_heads, config.mlp_ratio, config.init_values)
                for _ in range(config.camera_trunk_depth)
            )
        )
        self.token_norm = nn.LayerNorm(dim)
        self.trunk_norm = nn.LayerNorm(dim)
        self.empty_pose_tokens = nn.Parameter(torch.zeros(1, 1, 9))
        self.embed_pose = nn.Linear(9, dim)
        self.poseLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 3 * dim))
        self.adaln_norm = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.pose_branch = Mlp(dim, dim // 2, 9)

    def forward(self, layer_tokens: list[Tensor]) -> Tensor:  # -> pose_enc [B, S, 9]
        camera_tokens = self.token_norm(layer_tokens[-1][:, :, 0])
        batch, frames, _ = camera_tokens.shape
        pose = None
        for _ in range(self.iterations):
            previous = self.empty_pose_tokens.expand(batch, frames, -1) if pose is None else pose.detach()
            shift, scale, gate = self.poseLN_modulation(self.embed_pose(previous)).chunk(3, dim=-1)
            x = gate * (self.adaln_norm(camera_tokens) * (1 + scale) + shift) + camera_tokens
            delta = self.pose_branch(self.trunk_norm(self.trunk(x)))
            pose = delta if pose is None else pose + delta
        # Translation and quaternion are linear; the fields of view pass a ReLU.
        return torch.cat([pose[..., :7], F.relu(pose[..., 7:])], dim=-1)


# ----------------------------------------------------------------------------- depth head


class ResidualConvUnit(nn.Module):
    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        # The published model applies an in-place ReLU to its input, so the skip
        # connection carries relu(x), not x; the weights were trained that way.
        x = F.relu(x)
        return self.conv2(F.relu(self.conv1(x))) + x


class FusionBlock(nn.Module):
    def __init__(self, features: int, has_residual: bool = True) -> None:
        super().__init__()
        self.out_conv = nn.Conv2d(features, features, 1)
        if has_residual:
            self.resConfUnit1 = ResidualConvUnit(features)
        self.has_residual = has_residual
        self.resConfUnit2 = ResidualConvUnit(features)

    def forward(self, x: Tensor, skip: Tensor | None = None, size: tuple[int, int] | None = None) -> Tensor:
        if self.has_residual:
            x = x + self.resConfUnit1(skip)
        x = self.resConfUnit2(x)
        resize = {"size": tuple(size)} if size is not None else {"scale_factor": 2.0}
        return self.out_conv(F.interpolate(x, mode="bilinear", align_corners=True, **resize))


def uv_grid(width: int, height: int, aspect_ratio: float, device, dtype) -> Tensor:  # [H, W, 2]
    """Normalised pixel coordinates spanning the image diagonal at unit length."""
    diagonal = math.sqrt(aspect_ratio**2 + 1)
    span_x, span_y = aspect_ratio / diagonal, 1 / diagonal
    x = torch.linspace(-span_x * (width - 1) / width, span_x * (width - 1) / width, width, device=device, dtype=dtype)
    y = torch.linspace(
        -span_y * (height - 1) / height, span_y * (height - 1) / height, height, device=device, dtype=dtype
    )
    return torch.stack(torch.meshgrid(x, y, indexing="xy"), dim=-1)


def sincos_embedding(coords: Tensor, dim: int, omega: float = 100.0) -> Tensor:  # [N] -> [N, dim]
    freqs = 1.0 / omega ** (torch.arange(dim // 2, dtype=torch.float64, device=coords.device) / (dim / 2.0))
    angles = coords.reshape(-1).double()[:, None] * freqs[None]
    return torch.cat([angles.sin(), angles.cos()], dim=1).float()


def add_position_embedding(x: Tensor, aspect_ratio: float, ratio: float = 0.1) -> Tensor:  # [N, C, h, w]
    channels, height, width = x.shape[1:]
    grid = uv_grid(width, height, aspect_ratio, x.device, x.dtype).reshape(-1, 2)
    embedding = torch.cat(
        [sincos_embedding(grid[:, 0], channels // 2), sincos_embedding(grid[:, 1], channels // 2)], dim=-1
    )
    return x + ratio * embedding.view(height, width, channels).permute(2, 0, 1).to(x.dtype)[None]


class DPTHead(nn.Module):
    """Dense prediction from four aggregator layers (DPT-style multi-scale fusion)."""

    def __init__(self, config: VGGTConfig, output_dim: int = 2) -> None:
        super().__init__()
        dim, features, channels = 2 * config.embed_dim, config.dpt_features, config.dpt_out_channels
        self.patch_size = config.patch_size
        self.layers = config.dpt_layers
        self.norm = nn.LayerNorm(dim)
        self.projects = nn.ModuleList(nn.Conv2d(dim, c, 1) for c in channels)
        self.resize_layers = nn.ModuleList(
            [
                nn.ConvTranspose2d(channels[0], channels[0], kernel_size=4, stride=4),
                nn.ConvTranspose2d(channels[1], channels[1], kernel_size=2, stride=2),
                nn.Identity(),
                nn.Conv2d(channels[3], channels[3], kernel_size=3, stride=2, padding=1),
            ]
        )
        self.scratch = nn.Module()
        for i, c in enumerate(channels, start=1):
            setattr(self.scratch, f"layer{i}_rn", nn.Conv2d(c, features, 3, padding=1, bias=False))
        for i in (1, 2, 3, 4):
            setattr(self.scratch, f"refinenet{i}", FusionBlock(features, has_residual=i != 4))
        self.scratch.output_conv1 = nn.Conv2d(features, features // 2, 3, padding=1)
        self.scratch.output_conv2 = nn.Sequential(
            nn.Conv2d(features // 2, 32, 3, padding=1), nn.ReLU(), nn.Conv2d(32, output_dim, 1)
        )

    def forward(
        self, layer_tokens: list[Tensor], image_size: tuple[int, int], patch_start: int
    ) -> tuple[Tensor, Tensor]:
        height, width = image_size
        rows, cols = height // self.patch_size, width // self.patch_size
        aspect = width / height
        maps = []
        for project, resize, layer in zip(self.projects, self.resize_layers, self.layers):
            x = layer_tokens[layer][:, :, patch_start:]
            batch, frames = x.shape[:2]
            x = self.norm(x.flatten(0, 1)).transpose(1, 2).reshape(batch * frames, -1, rows, cols)
            maps.append(resize(add_position_embedding(project(x), aspect)))
        s = self.scratch
        reduced = [s.layer1_rn(maps[0]), s.layer2_rn(maps[1]), s.layer3_rn(maps[2]), s.layer4_rn(maps[3])]
        x = s.refinenet4(reduced[3], size=reduced[2].shape[2:])
        x = s.refinenet3(x, reduced[2], size=reduced[1].shape[2:])
        x = s.refinenet2(x, reduced[1], size=reduced[0].shape[2:])
        x = s.output_conv1(s.refinenet1(x, reduced[0]))
        x = F.interpolate(x, size=(rows * self.patch_size, cols * self.patch_size), mode="bilinear", align_corners=True)
        x = s.output_conv2(add_position_embedding(x, aspect))
        depth = torch.exp(x[:, 0]).view(batch, frames, *x.shape[2:])
        confidence = (1 + torch.exp(x[:, 1])).view(batch, frames, *x.shape[2:])
        return depth, confidence


# ----------------------------------------------------------------------------- model and cameras


class VGGT(nn.Module):
    def __init__(self, config: VGGTConfig | None = None) -> None:
        super().__init__()
        self.config = config or VGGTConfig()
        self.aggregator = Aggregator(self.config)
        self.camera_head = CameraHead(self.config)
        self.depth_head = DPTHead(self.config)

    def forward(self, images: Tensor) -> dict[str, Tensor]:
        """images [B, S, 3, H, W] in [0, 1] -> pose_enc [B, S, 9], depth and confidence [B, S, H, W]."""
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be [B, S, 3, H, W], got {list(images.shape)}")
        height, width = images.shape[-2:]
        p = self.config.patch_size
        if height % p or width % p:
            raise ValueError(f"image size {height}x{width} is not a multiple of the patch size {p}")
        layer_tokens = self.aggregator(images)
        # Both heads run in float32 under mixed precision, as VGGT's own code runs them: in bf16 the
        # camera head's focal lengths move by up to ~1%.
        with torch.autocast(images.device.type, enabled=False):
            layer_tokens = [t.float() for t in layer_tokens]
            pose_enc = self.camera_head(layer_tokens)
            depth, confidence = self.depth_head(layer_tokens, (height, width), self.aggregator.patch_start)
        return {"pose_enc": pose_enc.float(), "depth": depth, "depth_conf": confidence}


def quat_xyzw_to_rotmat(quats: Tensor) -> Tensor:  # [..., 4] (x, y, z, w), any norm -> [..., 3, 3]
    return quat_to_rotmat(quats[..., [3, 0, 1, 2]])  # the project's (w, x, y, z) conversion normalises


def pose_encoding_to_cameras(
    pose_enc: Tensor,  # [..., 9]
    image_size: tuple[int, int],  # (H, W) of the images the encoding refers to
) -> tuple[Tensor, Tensor]:  # extrinsics [..., 3, 4] camera-from-world, intrinsics [..., 3, 3]
    translation, quat, fov_h, fov_w = pose_enc[..., :3], pose_enc[..., 3:7], pose_enc[..., 7], pose_enc[..., 8]
    extrinsics = torch.cat([quat_xyzw_to_rotmat(quat), translation[..., None]], dim=-1)
    height, width = image_size
    intrinsics = torch.zeros(*pose_enc.shape[:-1], 3, 3, dtype=pose_enc.dtype, device=pose_enc.device)
    intrinsics[..., 0, 0] = (width / 2) / torch.tan(fov_w / 2)
    intrinsics[..., 1, 1] = (height / 2) / torch.tan(fov_h / 2)
    intrinsics[..., 0, 2] = width / 2
    intrinsics[..., 1, 2] = height / 2
    intrinsics[..., 2, 2] = 1.0
    return extrinsics, intrinsics


def tiny_vggt_config() -> VGGTConfig:
    """VGGT at toy size (every module present, 56-px input) for tests and offline runs."""
    return VGGTConfig(
        img_size=56,
        embed_dim=32,
        depth=2,
        num_heads=2,
        backbone_depth=1,
        backbone_num_heads=2,
        camera_trunk_depth=1,
        dpt_features=16,
        dpt_out_channels=(8, 16, 32, 32),
        dpt_layers=(0, 0, 1, 1),
    )
