"""The frozen Wan components of a FastWAM at small size, built offline.

lerobot's FastWAM always loads its Wan2.2 VAE, UMT5 text encoder and tokenizer
from the Hub. The tiny preset swaps them, only while a policy is constructed,
for real ``diffusers.AutoencoderKLWan`` / ``transformers.UMT5EncoderModel``
instances at small size. They are frozen and not in ``model.safetensors``, so
they are built from a fixed seed: every construction, in any process, gives
the same weights, and a tiny checkpoint reloads to the same model.

    with tiny_wan_components():
        policy = FastWAMPolicy.from_pretrained(exported_tiny_checkpoint)
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence

import torch

from ..lerobot_internals import fastwam_loaders_replaced

TINY_SEED = 0
TINY_TEXT_DIM = 32
TINY_VOCAB = 256
TINY_TOKENIZER_LEN = 16

# Small video and action experts: 2 layers, 2 heads of 16, hidden 32.
TINY_VIDEO_DIT = {
    "patch_size": [1, 2, 2],
    "in_dim": 48,  # Wan2.2 VAE latent channels, fixed by FastWAM
    "hidden_dim": 32,
    "ffn_dim": 64,
    "freq_dim": 32,
    "text_dim": TINY_TEXT_DIM,
    "out_dim": 48,
    "num_heads": 2,
    "attn_head_dim": 16,
    "num_layers": 2,
}
TINY_ACTION_DIT = {
    "hidden_dim": 32,
    "ffn_dim": 64,
    "num_heads": 2,
    "attn_head_dim": 16,
    "num_layers": 2,
    "text_dim": TINY_TEXT_DIM,
    "freq_dim": 32,
}

# The per-channel mean and standard deviation of the tiny VAE's raw latents, measured by
# bench/tiny_vae_latents.py on LIBERO libero_object frames (64 px, two cameras side by side). As
# Wan2.2's own constants do for its VAE, they standardize its latents: raw, they sit within
# +-0.22 of 0 with a spread of 0.04-0.1, so against the diffusion's unit noise the images
# would barely register.
# fmt: off
TINY_LATENTS_MEAN = [
    -0.0078, 0.0513, -0.1112, -0.1365, -0.0736, -0.0009, 0.003, 0.0062, -0.1014, 0.1437, 0.2225, -0.0325,
    -0.0533, -0.0257, 0.1854, -0.0014, 0.1517, -0.0923, 0.0772, -0.1062, 0.0679, 0.1037, -0.1791, -0.0736,
    -0.0111, 0.002, -0.0892, 0.2174, 0.1181, 0.0661, 0.0603, 0.0829, 0.0581, 0.0461, -0.0358, -0.0442,
    -0.1446, 0.0734, 0.0688, -0.1114, -0.2143, 0.1012, -0.0442, -0.016, 0.0556, -0.0817, 0.0201, -0.0333,
]
TINY_LATENTS_STD = [
    0.0621, 0.067, 0.073, 0.0731, 0.0501, 0.06, 0.0354, 0.0537, 0.0725, 0.0498, 0.0971, 0.0961, 0.0604,
    0.0832, 0.0545, 0.0688, 0.0627, 0.0467, 0.0757, 0.0611, 0.0485, 0.0704, 0.0868, 0.0589, 0.0464, 0.0835,
    0.0575, 0.0718, 0.049, 0.0853, 0.063, 0.0364, 0.0801, 0.0466, 0.052, 0.0648, 0.0622, 0.0611, 0.0735,
    0.0446, 0.0589, 0.0542, 0.0459, 0.0462, 0.0521, 0.0675, 0.0594, 0.074,
]
# fmt: on


class ByteTokenizer:
    """A tokenizer that needs no files: UTF-8 bytes, an end token, padding to a fixed length.
    Called like FastWAM's UMT5 tokenizer wrapper: ``(ids, mask)`` with ``return_mask``."""

    def __init__(self, seq_len: int = TINY_TOKENIZER_LEN, vocab_size: int = TINY_VOCAB) -> None:
        self.seq_len, self.vocab_size = seq_len, vocab_size

    def __call__(self, sequence: str | Sequence[str], return_mask: bool = False, add_special_tokens: bool = True, **_):
        if isinstance(sequence, str):
            sequence = [sequence]
        ids = torch.zeros(len(sequence), self.seq_len, dtype=torch.long)
        mask = torch.zeros_like(ids)
        for row, text in enumerate(sequence):
            tokens = [2 + b % (self.vocab_size - 2) for b in text.encode("utf-8")][: self.seq_len - 1]
            if add_special_tokens:
                tokens.append(1)  # end of sequence
            ids[row, : len(tokens)] = torch.tensor(tokens, dtype=torch.long)
            mask[row, : len(tokens)] = 1
        return (ids, mask) if return_mask else ids


@contextlib.contextmanager
def _seeded(seed: int) -> Iterator[None]:
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        yield


def tiny_wan_vae(*, torch_dtype: torch.dtype = torch.float32, device: str = "cpu", **_):
    """A Wan2.2-style VAE (16x spatial, 4x temporal, 48 latent channels) with 8 base channels."""
    from diffusers import AutoencoderKLWan
    from lerobot.policies.fastwam.wan.adapters import WanVideoVAE38

    with _seeded(TINY_SEED):
        vae = AutoencoderKLWan(
            base_dim=8,
            z_dim=48,
            dim_mult=[1, 1, 1, 1],
            num_res_blocks=1,
            temperal_downsample=[False, True, True],
            is_residual=True,
            in_channels=12,
            out_channels=12,
            patch_size=2,
            scale_factor_spatial=16,
            scale_factor_temporal=4,
            latents_mean=TINY_LATENTS_MEAN,
            latents_std=TINY_LATENTS_STD,
        )
    return WanVideoVAE38(dtype=torch_dtype, device=device, pretrained=vae)


def raw_latent_statistics(vae, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:  # [48], [48]
    """The per-channel mean and standard deviation of ``vae``'s raw latents (before its
    standardization) of ``frames`` [N, 3, H, W] in [0, 1], each encoded as a one-frame video."""
    with torch.no_grad():
        latents = torch.cat([vae.encode((frame * 2 - 1)[None, :, None], device="cpu") for frame in frames])
    raw = latents * vae.latents_std + vae.latents_mean  # [N, 48, 1, h, w]
    channels = raw.transpose(0, 1).reshape(raw.shape[1], -1)
    return channels.mean(1), channels.std(1)


def tiny_wan_text_encoder(*, torch_dtype: torch.dtype = torch.float32, device: str = "cpu", **_):
    """A one-layer UMT5 encoder with 32-D states."""
    from lerobot.policies.fastwam.wan.components import WanTextEncoder
    from transformers import UMT5Config, UMT5EncoderModel

    config = UMT5Config(
        vocab_size=TINY_VOCAB,
        d_model=TINY_TEXT_DIM,
        d_kv=8,
        d_ff=64,
        num_layers=1,
        num_heads=4,
        relative_attention_num_buckets=8,
        dropout_rate=0.0,
    )
    with _seeded(TINY_SEED + 1):
        encoder = UMT5EncoderModel(config)
    return WanTextEncoder(dtype=torch_dtype, device=device, pretrained=encoder)


def tiny_wan_tokenizer(*, tokenizer_max_len: int = TINY_TOKENIZER_LEN, **_) -> ByteTokenizer:
    return ByteTokenizer(seq_len=int(tokenizer_max_len))


@contextlib.contextmanager
def tiny_wan_components() -> Iterator[None]:
    """While active, FastWAM policies are built with the tiny Wan components
    instead of downloading the Wan2.2 ones."""
    with fastwam_loaders_replaced(
        {
            "load_pretrained_wan_vae": tiny_wan_vae,
            "load_pretrained_wan_text_encoder": tiny_wan_text_encoder,
            "build_wan_tokenizer": tiny_wan_tokenizer,
        }
    ):
        yield
