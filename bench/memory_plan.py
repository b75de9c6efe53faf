"""What one training process of each G policy holds at the paper's size, per GPU, and what it
therefore needs: weights (trained and frozen), gradients, AdamW's two states, and activations.

    python bench/memory_plan.py

Everything is built on the meta device (``policies/without_weights.py``): the counts and
dtypes are the policies' own, the frozen networks' are their published configurations.
Activations are the bytes autograd keeps for the backward pass (``saved_tensors_hooks``) of
the trained network's forward at the paper's input, in bf16: Cosmos+G's on meta tensors, with
attention keeping what a fused GPU kernel keeps; FastWAM+G's on the CPU at one and two layers
of the paper's width, taken to its 30. Each storage counts once; the transient peaks of the
forward and backward, and of the frozen VAE and text encoder (run without gradients), are not
in it: read it as a lower estimate.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from unittest import mock

import torch
import yaml
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_gaussianwam.distillation.losses import distillation_losses
from lerobot_gaussianwam.policies.gaussianwam_cosmos.configuration_gaussianwam_cosmos import GaussianWamCosmosConfig
from lerobot_gaussianwam.policies.gaussianwam_cosmos.modeling_gaussianwam_cosmos import GaussianWamCosmosPolicy
from lerobot_gaussianwam.policies.gaussianwam_fastwam.configuration_gaussianwam_fastwam import GaussianWamFastWamConfig
from lerobot_gaussianwam.policies.gaussianwam_fastwam.modeling_gaussianwam_fastwam import GaussianWamFastWamPolicy
from lerobot_gaussianwam.policies.without_weights import build_without_weights, frozen_networks_without_weights

RECIPES = Path(__file__).resolve().parents[1] / "configs" / "train"
GPU_BYTES = 80e9
GPUS = 8
GB = 1e9


def libero_features() -> dict:
    """lerobot's LIBERO features at the paper's 224 px: two cameras, the 8-D state, 7-D actions."""
    image = PolicyFeature(FeatureType.VISUAL, (3, 224, 224))
    return {
        "input_features": {
            "observation.images.image": image,
            "observation.images.image2": image,
            "observation.state": PolicyFeature(FeatureType.STATE, (8,)),
        },
        "output_features": {"action": PolicyFeature(FeatureType.ACTION, (7,))},
    }


def recipe_batch(name: str) -> int:
    """The batch per process of a shipped recipe (lerobot-train's --batch_size)."""
    return int(yaml.safe_load((RECIPES / name).read_text())["batch_size"])


def parameter_bytes(module: torch.nn.Module) -> int:
    return sum(p.numel() * p.element_size() for p in module.parameters())


def optimized_bytes(policy) -> int:
    """Bytes of the parameters lerobot-train hands the optimizer (``get_optim_params``)."""
    params = policy.get_optim_params()
    params = [p for group in params for p in group["params"]] if isinstance(params[0], dict) else list(params)
    return sum(p.numel() * p.element_size() for p in {id(p): p for p in params}.values())


class SavedBytes:
    """Bytes of the activations autograd saves for backward: each storage once, parameters not
    (they are weights); in all, and inside one module's forward."""

    def __init__(self, model: torch.nn.Module, inside: torch.nn.Module) -> None:
        self.total = self.inside = 0
        self._seen = {p.untyped_storage()._cdata for p in model.parameters()}
        self._in_module = False
        inside.register_forward_pre_hook(lambda *_: setattr(self, "_in_module", True))
        inside.register_forward_hook(lambda *_: setattr(self, "_in_module", False))

    def pack(self, tensor: torch.Tensor) -> torch.Tensor:
        storage = tensor.untyped_storage()
        if storage._cdata not in self._seen:
            self._seen.add(storage._cdata)
            self.total += storage.nbytes()
            self.inside += storage.nbytes() if self._in_module else 0
        return tensor

    def hooks(self):
        return torch.autograd.graph.saved_tensors_hooks(self.pack, lambda tensor: tensor)


class _FlashAttentionSaves(torch.autograd.Function):
    """What a fused attention kernel (flash / memory-efficient, as on a GPU) keeps for backward:
    q, k, v, the output and a float32 log-sum-exp per query. On meta tensors torch falls back to
    the explicit path, which would also keep the [B, heads, S, S] probabilities."""

    @staticmethod
    def forward(ctx, query, key, value):  # [B, heads, S, d] each
        output = query.new_empty(*query.shape[:-1], value.shape[-1])
        ctx.save_for_backward(query, key, value, output, query.new_empty(query.shape[:-1], dtype=torch.float32))
        return output

    @staticmethod
    def backward(ctx, grad):  # never called: only the forward is measured
        raise NotImplementedError


@contextlib.contextmanager
def fused_attention():
    def attention(query, key, value, attn_mask=None, dropout_p=0.0, is_causal=False, scale=None, enable_gqa=False):
        return _FlashAttentionSaves.apply(query, key, value)

    with mock.patch.object(torch.nn.functional, "scaled_dot_product_attention", attention):
        yield


def cosmos_activations(policy: GaussianWamCosmosPolicy, batch: int) -> dict[str, float]:
    """The DiT's training forward at LIBERO's input (9 latent frames of 28 x 28 at 224 px, 512 T5
    tokens) with the heads on the last block and L_G, for ``batch`` samples: saved bytes in all,
    in one block, and one block's input (what gradient checkpointing keeps per block)."""
    blocks = policy.transformer.transformer_blocks
    saved = SavedBytes(policy, inside=blocks[0])
    captured = {}
    last = policy.distill_layer_module(policy.config.distill_layer_index)
    last.register_forward_hook(lambda _m, _i, output: captured.update(tokens=policy.distill_hidden_tokens(output)))
    meta = {"device": "meta", "dtype": torch.bfloat16}
    with saved.hooks(), fused_attention():
        x0 = policy.denoise(
            torch.empty(batch, 16, 9, 28, 28, **meta),
            torch.empty(batch, 9, **meta),
            torch.empty(batch, 512, 1024, **meta),
        )
        predictions = policy.distill_heads(policy.current_observation_tokens(captured["tokens"]))
        grid = (batch, 2, 14, 14)
        targets = {
            "semantic": torch.empty(*grid, 64, device="meta"),
            "depth": torch.empty(grid, device="meta"),
            "alpha": torch.empty(grid, device="meta"),
            "valid": torch.empty(grid, dtype=torch.bool, device="meta"),
        }
        ((x0.float() ** 2).mean() + distillation_losses(predictions, targets, policy.config.distillation_weights)[0])
    tokens = captured["tokens"]
    return {
        "all": saved.total,
        "block": saved.inside,
        "block_input": tokens.numel() * tokens.element_size(),
        "blocks": len(blocks),
    }


def fastwam_activations(config: GaussianWamFastWamConfig, layers: int) -> dict[str, float]:
    """FastWAM+G's training forward for one LIBERO sample (the two cameras side by side at
    224 x 448, 9 video frames, a 32-step action chunk, 128 text tokens of 4096) at the paper's
    width with ``layers`` layers per expert, on the CPU in bf16 weights (the video expert's time
    embedding and head in float32, as FastWAM's CUDA-only float32 autocast regions compute
    them): saved bytes in all, in the first MoT layer, and that layer's input tokens."""
    from lerobot_gaussianwam.distillation.targets import TARGET_KEYS
    from lerobot_gaussianwam.policies.tiny_wan import tiny_wan_components

    sized = GaussianWamFastWamConfig(
        base_model_id=None,
        base_weights=None,
        device="cpu",
        video_dit_config={**config.video_dit_config, "num_layers": layers},
        action_dit_config={**config.action_dit_config, "num_layers": layers},
    )
    with tiny_wan_components():  # the frozen VAE runs without gradients: its size saves nothing
        policy = GaussianWamFastWamPolicy(sized).train()
    for module in ("time_embedding", "time_projection", "head"):  # the float32 regions
        getattr(policy.model.video_expert, module).float()
    first = policy.model.mot.layers[0]
    tokens = {}  # its output, {"video": [1, S_video, 3072], "action": [1, S_action, 1024]}: the next layer's input
    first.register_forward_hook(lambda _module, _inputs, output: tokens.update(output))
    grid = (1, 1, 7, 14)
    batch = {
        "observation.images.image": torch.rand(1, 9, 3, 224, 448),
        "observation.state": torch.zeros(1, 8),
        "action": torch.zeros(1, sized.action_horizon, 7),
        "context": torch.zeros(1, sized.context_len, 4096, dtype=torch.bfloat16),
        "context_mask": torch.ones(1, sized.context_len, dtype=torch.bool),
        TARGET_KEYS["semantic"]: torch.zeros(*grid, 64),
        TARGET_KEYS["depth"]: torch.ones(grid),
        TARGET_KEYS["alpha"]: torch.zeros(grid),
        TARGET_KEYS["valid"]: torch.ones(grid, dtype=torch.bool),
    }
    saved = SavedBytes(policy, inside=first)
    with saved.hooks():
        policy.losses(batch)
    return {
        "all": saved.total,
        "block": saved.inside,
        "block_input": sum(t.numel() * t.element_size() for t in tokens.values()),
    }


def plan(name: str, trained: int, frozen: dict[str, int], batch: int, activations: dict) -> None:
    states = 3 * trained  # gradients and AdamW's two moments, each in the parameters' dtype
    held = trained + sum(frozen.values()) + states
    print(f"\n{name}: batch {batch} per process ({GPUS} processes in the recipe)")
    rows = {
        "trained weights": trained,
        **{f"frozen {part}": size for part, size in frozen.items()},
        "gradients": trained,
        "AdamW states": 2 * trained,
        "weights and states": held,
    }
    for label, size in rows.items():
        print(f"  {label:<24s}{size / GB:8.1f} GB")
    per_sample = activations["all"]
    checkpointed = (
        per_sample
        - activations["blocks"] * activations["block"]
        + activations["blocks"] * activations["block_input"]
        + activations["block"]
    )
    full, kept = held + batch * per_sample, held + batch * checkpointed
    print(f"  {'activations':<24s}{batch * per_sample / GB:8.1f} GB ({per_sample / GB:.2f} GB a sample)")
    print(
        f"  {'with checkpointing':<24s}{batch * checkpointed / GB:8.1f} GB (each block's input kept, one block recomputed)"
    )
    print(f"  {'per GPU':<24s}{full / GB:8.1f} GB, {kept / GB:.1f} GB with gradient checkpointing")

    def verdict(samples: int) -> str:
        if held + samples * per_sample <= GPU_BYTES:
            return "fits"
        return "needs checkpointing" if held + samples * checkpointed <= GPU_BYTES else "does not fit"

    fits = "; ".join(f"batch {b}: {verdict(b)}" for b in sorted({1, batch // GPUS or 1, batch}))
    print(f"  {'one 80 GB GPU at':<24s}{fits}")


def main() -> None:
    fastwam_config = GaussianWamFastWamConfig(base_model_id=None, device="cpu")
    fastwam = build_without_weights(GaussianWamFastWamPolicy, fastwam_config)
    frozen = {name: parameter_bytes(net) for name, net in frozen_networks_without_weights(fastwam_config).items()}
    one, two = fastwam_activations(fastwam_config, 1), fastwam_activations(fastwam_config, 2)
    layers = fastwam_config.num_distill_layers
    per_layer = two["all"] - one["all"]
    activations = {
        "all": one["all"] - per_layer + layers * per_layer,
        "block": per_layer,
        "block_input": one["block_input"],
        "blocks": layers,
    }
    plan(
        "FastWAM+G (Wan2.2-TI2V-5B video expert, torch_dtype bfloat16)",
        optimized_bytes(fastwam),
        frozen,
        recipe_batch("fastwam_g_libero.yaml"),
        activations,
    )
    print(
        f"  note: activations measured at 1 and 2 layers of the paper's width ({per_layer / GB:.2f} GB a layer\n"
        f"  and sample) and taken to {layers}: FastWAM's Wan RoPE reads its grid sizes out of a tensor, so its\n"
        "  forward does not run on the meta device."
    )

    cosmos_config = GaussianWamCosmosConfig(device="cpu", **libero_features())
    cosmos = build_without_weights(GaussianWamCosmosPolicy, cosmos_config)
    frozen = {name: parameter_bytes(net) for name, net in frozen_networks_without_weights(cosmos_config).items()}
    trained = optimized_bytes(cosmos)
    activations = cosmos_activations(cosmos.to(torch.bfloat16), batch=1)
    plan(
        "Cosmos+G (Predict2 2B DiT, float32 weights, bf16 autocast)",
        trained,
        frozen,
        recipe_batch("cosmos_g_libero.yaml"),
        activations,
    )
    print("  note: with --policy.text_embeddings (lerobot-gaussianwam-cosmos-embed) no T5-11B is loaded.")


if __name__ == "__main__":
    main()
