"""The three networks of Cosmos Policy, from diffusers and transformers.

- the DiT: ``diffusers.CosmosTransformer3DModel`` (Cosmos-Predict2 2B, or a small one);
- the Wan2.1 VAE: ``diffusers.AutoencoderKLWan``, encoding to its normalised latent mean;
- the T5 text encoder: ``transformers.T5EncoderModel`` (google-t5/t5-11b's encoder),
  or instruction embeddings precomputed into a safetensors file.

The VAE and the text encoder are frozen and are not part of a policy checkpoint.
The tiny preset builds all three small and offline, the frozen two from a fixed
seed so that every process builds the same ones.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
from torch import Tensor, nn

# Cosmos-Predict2 2B (the DiT of nvidia/Cosmos-Policy-LIBERO-Predict2-2B): 16 x 128 = 2048 wide, 28 blocks.
PREDICT2_2B_DIT = {
    "in_channels": 17,  # 16 latent channels + the condition mask (the padding mask is added by the model)
    "out_channels": 16,
    "num_attention_heads": 16,
    "attention_head_dim": 128,
    "num_layers": 28,
    "mlp_ratio": 4.0,
    "text_embed_dim": 1024,
    "adaln_lora_dim": 256,
    "max_size": [128, 240, 240],
    "patch_size": [1, 2, 2],
    "rope_scale": [1.0, 3.0, 3.0],
    "concat_padding_mask": True,
    "extra_pos_embed_type": None,
}
# Two blocks of 2 heads x 16 (a head of 16 keeps RoPE's height and width parts non-empty).
TINY_DIT = {
    **PREDICT2_2B_DIT,
    "num_attention_heads": 2,
    "attention_head_dim": 16,
    "num_layers": 2,
    "text_embed_dim": 32,
    "adaln_lora_dim": 16,
}
TINY_SEED = 0
TINY_TEXT_TOKENS = 32
LATENT_CHANNELS = 16


QK_NORM_EPS = 1e-6  # Cosmos' QK-RMSNorm epsilon (diffusers builds them with 1e-5)


def build_transformer(dit_config: dict) -> nn.Module:
    from diffusers import CosmosTransformer3DModel

    config = {k: tuple(v) if isinstance(v, list) else v for k, v in dit_config.items()}
    transformer = CosmosTransformer3DModel(**config)
    for block in transformer.transformer_blocks:
        for attention in (block.attn1, block.attn2):
            attention.norm_q.eps = attention.norm_k.eps = QK_NORM_EPS
    return transformer


class WanLatentEncoder(nn.Module):
    """Pixel video in [-1, 1] -> the Wan2.1 VAE's normalised latent mean
    ``(mu - latents_mean) / latents_std`` (no sampling, as Cosmos encodes)."""

    def __init__(self, vae: nn.Module) -> None:
        super().__init__()
        self.vae = vae.eval().requires_grad_(False)
        if vae.config.z_dim != LATENT_CHANNELS:
            raise ValueError(
                f"Cosmos Policy needs a VAE with {LATENT_CHANNELS} latent channels, got {vae.config.z_dim}"
            )
        self.register_buffer("mean", torch.tensor(vae.config.latents_mean).view(1, -1, 1, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(vae.config.latents_std).view(1, -1, 1, 1, 1), persistent=False)

    @torch.no_grad()
    def forward(self, video: Tensor) -> Tensor:  # [B, 3, 1 + 4k, H, W] -> [B, 16, 1 + k, H/8, W/8]
        weight = next(self.vae.parameters())
        # A CPU's bf16 autocast would run the VAE's conv3d in torch's reference loop wherever the
        # CPU lacks bf16 instructions (measured 25x slower than float32); the frozen VAE's latents
        # leave in float32 anyway. CUDA's autocast is untouched.
        with torch.autocast("cpu", enabled=False):
            mu = self.vae.encode(video.to(weight)).latent_dist.mode().float()
        return (mu - self.mean) / self.std


class T5TextEncoder(nn.Module):
    """Instructions -> [B, max_tokens, D] T5 encoder states, zero after each instruction's
    last token (Cosmos gives the DiT no text mask). Encodings are kept per instruction."""

    def __init__(self, tokenizer, encoder: nn.Module, max_tokens: int) -> None:
        super().__init__()
        self.tokenizer, self.max_tokens = tokenizer, max_tokens
        self.encoder = encoder.eval().requires_grad_(False)
        self._known: dict[str, Tensor] = {}

    @torch.no_grad()
    def forward(self, instructions: Sequence[str]) -> Tensor:
        missing = sorted({text for text in instructions if text not in self._known})
        if missing:
            tokens = self.tokenizer(
                missing, padding="max_length", max_length=self.max_tokens, truncation=True, return_tensors="pt"
            )
            device = next(self.encoder.parameters()).device
            states = self.encoder(
                input_ids=tokens.input_ids.to(device), attention_mask=tokens.attention_mask.to(device)
            ).last_hidden_state.float()
            states = states * tokens.attention_mask.to(device)[..., None]
            self._known.update({text: states[i].cpu() for i, text in enumerate(missing)})
        return torch.stack([self._known[text] for text in instructions])


class PrecomputedTextEmbeddings(nn.Module):
    """Instruction embeddings read from a safetensors file whose tensor names are the
    instructions ([max_tokens, D] each), as Cosmos Policy ships them for LIBERO."""

    def __init__(self, path: str | Path) -> None:
        super().__init__()
        from safetensors.torch import load_file

        self.path = str(path)
        self.embeddings = load_file(self.path)
        if not self.embeddings:
            raise ValueError(f"text embeddings file {self.path} holds no instruction")

    def forward(self, instructions: Sequence[str]) -> Tensor:
        unknown = sorted({text for text in instructions if text not in self.embeddings})
        if unknown:
            raise KeyError(
                f"no precomputed text embedding for {unknown} in {self.path}; it holds {len(self.embeddings)} "
                "instructions (set text_embeddings=None to encode instructions with the T5 encoder)"
            )
        return torch.stack([self.embeddings[text] for text in instructions]).float()


def tiny_vae() -> nn.Module:
    """A Wan2.1 VAE at small size (8 base channels), from the tiny seed."""
    from diffusers import AutoencoderKLWan

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(TINY_SEED)
        return AutoencoderKLWan(
            base_dim=8, z_dim=LATENT_CHANNELS, dim_mult=[1, 2, 4, 4], num_res_blocks=1, attn_scales=[]
        )


def tiny_text_encoder(text_dim: int) -> T5TextEncoder:
    """A one-layer T5 encoder over ByT5's byte tokenizer (which needs no vocabulary file), from the tiny seed."""
    from transformers import ByT5Tokenizer, T5Config, T5EncoderModel

    tokenizer = ByT5Tokenizer()
    config = T5Config(
        vocab_size=len(tokenizer),
        d_model=text_dim,
        d_kv=16,
        d_ff=2 * text_dim,
        num_layers=1,
        num_heads=2,
        feed_forward_proj="gated-gelu",
    )
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(TINY_SEED)
        return T5TextEncoder(tokenizer, T5EncoderModel(config), TINY_TEXT_TOKENS)


def pretrained_vae(repo_id: str) -> nn.Module:
    from diffusers import AutoencoderKLWan

    return AutoencoderKLWan.from_pretrained(repo_id, subfolder="vae")


def pretrained_text_encoder(repo_id: str, max_tokens: int) -> T5TextEncoder:
    from transformers import AutoTokenizer, T5EncoderModel

    return T5TextEncoder(AutoTokenizer.from_pretrained(repo_id), T5EncoderModel.from_pretrained(repo_id), max_tokens)
