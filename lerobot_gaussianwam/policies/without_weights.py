"""The G policies at any size built without their weights: every parameter on the meta device,
so that a paper-size model can be counted, and its shapes checked, on a machine that could not
hold it.

    policy = build_without_weights(GaussianWamCosmosPolicy, GaussianWamCosmosConfig(...))

accelerate's ``init_empty_weights`` puts the parameters on the meta device while buffers and
other tensors stay on the CPU (FastWAM's schedulers compute statistics at construction, which a
meta tensor cannot give). The policy's device is ``meta``, so its own ``.to(device)`` calls keep
the parameters there.
"""

from __future__ import annotations

import contextlib
import copy

from torch import nn

from ..distillation.config import DistillationConfig
from .tiny_wan import tiny_wan_components


def build_without_weights(policy_class: type[nn.Module], config: DistillationConfig) -> nn.Module:
    """``policy_class(config)`` with its parameters on the meta device and no weights read:
    not the base's (``base_weights``), nor the frozen components' from the Hub. Cosmos Policy
    builds its VAE and text encoder at first use, so they are not built; FastWAM builds its
    frozen Wan2.2 VAE and UMT5 encoder with the policy, and gets the tiny preset's (the same
    latent shape), so the counts are of the parts a training run trains and saves."""
    from accelerate import init_empty_weights
    from lerobot.policies.fastwam.configuration_fastwam import FastWAMConfig

    config = copy.deepcopy(config)
    config.device, config.base_weights = "meta", None
    frozen_parts = tiny_wan_components() if isinstance(config, FastWAMConfig) else contextlib.nullcontext()
    with init_empty_weights(), frozen_parts:
        return policy_class(config)


# The frozen networks' published configurations (their Hub config.json files), for counting
# what a training process holds beside the policy. Keys are AutoencoderKLWan / T5 config fields.
WAN22_VAE = {  # Wan-AI/Wan2.2-TI2V-5B-Diffusers vae/: FastWAM's
    "base_dim": 160,
    "decoder_base_dim": 256,
    "z_dim": 48,
    "dim_mult": [1, 2, 4, 4],
    "num_res_blocks": 2,
    "attn_scales": [],
    "temperal_downsample": [False, True, True],
    "is_residual": True,
    "in_channels": 12,
    "out_channels": 12,
    "patch_size": 2,
    "scale_factor_temporal": 4,
    "scale_factor_spatial": 16,
}
WAN21_VAE = {"base_dim": 96, "z_dim": 16}  # Wan-AI/Wan2.1-T2V-1.3B-Diffusers vae/ (else the defaults): Cosmos Policy's
UMT5_XXL_ENCODER = {  # the text_encoder/ of Wan2.2-TI2V-5B-Diffusers (google/umt5-xxl): FastWAM's
    "d_model": 4096,
    "d_ff": 10240,
    "d_kv": 64,
    "num_heads": 64,
    "num_layers": 24,
    "vocab_size": 256384,
    "feed_forward_proj": "gated-gelu",
    "relative_attention_num_buckets": 32,
}
T5_11B_ENCODER = {  # google-t5/t5-11b: Cosmos Policy's, unless its instruction embeddings are precomputed
    "d_model": 1024,
    "d_ff": 65536,
    "d_kv": 128,
    "num_heads": 128,
    "num_layers": 24,
    "vocab_size": 32128,
    "feed_forward_proj": "relu",
    "relative_attention_num_buckets": 32,
}


def frozen_networks_without_weights(config: DistillationConfig) -> dict[str, nn.Module]:
    """The VAE and text encoder a training process of ``config``'s policy loads from the Hub,
    at their published size on the meta device, in the dtype the policy loads them in. Cosmos
    Policy with precomputed ``text_embeddings`` loads no text encoder."""
    import torch
    from accelerate import init_empty_weights
    from diffusers import AutoencoderKLWan
    from lerobot.policies.fastwam.configuration_fastwam import FastWAMConfig
    from transformers import T5Config, T5EncoderModel, UMT5Config, UMT5EncoderModel

    def encoder(model_class, config_class, fields: dict) -> nn.Module:
        model = model_class(config_class(**fields))
        # One token embedding, as the released files hold it (transformers ties it on loading, but
        # cannot compare meta weights to tie them here).
        model.encoder.embed_tokens = model.shared
        return model

    with init_empty_weights():
        if isinstance(config, FastWAMConfig):  # both loaded in the policy's torch_dtype
            dtype = getattr(torch, config.torch_dtype)
            return {
                "Wan2.2 VAE": AutoencoderKLWan(**WAN22_VAE).to(dtype),
                "UMT5-XXL encoder": encoder(UMT5EncoderModel, UMT5Config, UMT5_XXL_ENCODER).to(dtype),
            }
        networks = {"Wan2.1 VAE": AutoencoderKLWan(**WAN21_VAE)}  # from_pretrained's default: float32
        if not config.text_embeddings:
            networks["T5-11B encoder"] = encoder(T5EncoderModel, T5Config, T5_11B_ENCODER)
        return networks
