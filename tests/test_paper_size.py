"""The G policies at the paper's size, built without their weights (parameters on the meta
device): their parameter counts, the layers the heads read, and a forward at the paper's input."""

import torch
from test_cosmos_policy import features

from lerobot_gaussianwam.policies.gaussianwam_cosmos.configuration_gaussianwam_cosmos import GaussianWamCosmosConfig
from lerobot_gaussianwam.policies.gaussianwam_cosmos.modeling_gaussianwam_cosmos import GaussianWamCosmosPolicy
from lerobot_gaussianwam.policies.gaussianwam_fastwam.configuration_gaussianwam_fastwam import GaussianWamFastWamConfig
from lerobot_gaussianwam.policies.gaussianwam_fastwam.modeling_gaussianwam_fastwam import GaussianWamFastWamPolicy
from lerobot_gaussianwam.policies.without_weights import build_without_weights


def count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def heads_count(token_dim: int, hidden: int = 256, features: int = 64) -> int:
    """phi_sem, phi_depth, phi_alpha: Linear(D, hidden), GELU, Linear(hidden, out) each."""
    return sum(token_dim * hidden + hidden + hidden * out + out for out in (features, 1, 1))


def libero_features() -> dict:
    return features(image_size=224)  # the paper's LIBERO images


def test_cosmos_g_at_2b_reads_the_last_of_28_blocks_on_two_14x14_views():
    policy = build_without_weights(GaussianWamCosmosPolicy, GaussianWamCosmosConfig(device="cpu", **libero_features()))
    assert all(p.is_meta for p in policy.parameters())
    assert (
        count(policy.transformer) == 1_956_413_440 and round(count(policy.transformer) / 1e9, 1) == 2.0
    )  # Predict2 2B
    assert count(policy.distill_heads) == heads_count(2048) == 1_590_594
    assert policy.distill_layer_module(policy.config.distill_layer_index) is policy.transformer.transformer_blocks[27]
    captured = {}
    policy.distill_layer_module(27).register_forward_hook(
        lambda _module, _inputs, output: captured.update(tokens=policy.distill_hidden_tokens(output))
    )
    batch = 2  # the paper's LIBERO input: 9 latent frames of 28 x 28 (224 px), 512 T5 tokens of 1024
    x0 = policy.denoise(
        torch.empty(batch, 16, 9, 28, 28, device="meta"),
        torch.empty(batch, 9, device="meta"),
        torch.empty(batch, 512, 1024, device="meta"),
    )
    assert x0.shape == (batch, 16, 9, 28, 28)
    assert captured["tokens"].shape == (batch, 9 * 14 * 14, 2048)
    current = policy.current_observation_tokens(captured["tokens"])
    assert current.shape == (batch, 2, 14, 14, 2048)  # the wrist and agentview frames, 196 tokens each
    predictions = policy.distill_heads(current)
    assert {name: tuple(value.shape) for name, value in predictions.items()} == {
        "semantic": (batch, 2, 14, 14, 64),
        "depth": (batch, 2, 14, 14),
        "alpha": (batch, 2, 14, 14),
    }


def test_fastwam_g_at_full_size_has_the_5b_video_expert_and_reads_layers_10_20_30():
    config = GaussianWamFastWamConfig(base_model_id=None, device="cpu", **libero_features())
    policy = build_without_weights(GaussianWamFastWamPolicy, config)
    # FastWAM moves each expert's blocks onto the MoT's layers: an expert is its own rest and its blocks there
    video = count(policy.model.video_expert) + sum(count(layer.blocks["video"]) for layer in policy.model.mot.layers)
    assert video == 4_999_787_712 and round(video / 1e9, 1) == 5.0  # Wan2.2-TI2V-5B's DiT
    assert count(policy.model.mot) == video + 1_020_886_023  # and the action expert (hidden 1024, 30 layers)
    assert all(p.is_meta for p in policy.model.mot.parameters())
    assert count(policy.distill_heads) == heads_count(3072) == 2_377_026
    assert len(policy.model.mot.layers) == config.num_distill_layers == 30
    for layer in (10, 20, 30):
        chosen = GaussianWamFastWamConfig(base_model_id=None, device="cpu", distill_layer=layer, **libero_features())
        assert policy.distill_layer_module(chosen.distill_layer_index) is policy.model.mot.layers[layer - 1]
    assert config.token_layout.token_grid == (1, 7, 14)  # two cameras side by side in 224 x 448: 7 x 7 a view


def test_fastwam_g_at_the_papers_width_sees_7x14_tokens_of_3072_for_the_current_frame():
    """The forward at the paper's input, at full width with one layer an expert (FastWAM's Wan
    RoPE reads grid sizes out of a tensor, so the meta device cannot run it)."""
    from test_gaussianwam_fastwam import training_batch

    from lerobot_gaussianwam.policies.tiny_wan import tiny_wan_components

    full = GaussianWamFastWamConfig(base_model_id=None, device="cpu")
    config = GaussianWamFastWamConfig(
        base_model_id=None,
        base_weights=None,
        device="cpu",
        torch_dtype="float32",
        video_dit_config={**full.video_dit_config, "num_layers": 1},
        action_dit_config={**full.action_dit_config, "num_layers": 1},
    )
    with tiny_wan_components():  # the frozen VAE's latents have the Wan2.2 VAE's shape
        policy = GaussianWamFastWamPolicy(config).train()
    captured = {}
    policy.distill_layer_module(0).register_forward_hook(
        lambda _module, _inputs, output: captured.update(tokens=policy.distill_hidden_tokens(output))
    )
    batch = {key: value[:1] for key, value in training_batch().items()}  # 9 frames of 224 x 448, 32 actions
    batch |= {
        "context": torch.zeros(1, full.context_len, 4096),
        "context_mask": torch.ones(1, full.context_len, dtype=torch.bool),
    }
    _, gaussian_loss, metrics = policy.losses(batch)
    assert captured["tokens"].shape == (1, 3 * 7 * 14, 3072)  # 3 latent frames (1 + 8 / 4) of 7 x 14
    assert policy.current_observation_tokens(captured["tokens"]).shape == (1, 1, 7, 14, 3072)
    assert torch.isfinite(gaussian_loss) and 0 < metrics["gaussian_valid_fraction"] < 1


def test_the_frozen_networks_at_their_published_size_in_the_dtype_the_policies_load_them_in():
    from lerobot_gaussianwam.policies.without_weights import frozen_networks_without_weights

    def counts(config) -> dict[str, tuple[int, set]]:
        return {
            name: (count(net), {p.dtype for p in net.parameters()})
            for name, net in frozen_networks_without_weights(config).items()
        }

    assert counts(GaussianWamFastWamConfig(base_model_id=None, device="cpu")) == {
        "Wan2.2 VAE": (704_688_668, {torch.bfloat16}),
        "UMT5-XXL encoder": (5_680_910_336, {torch.bfloat16}),
    }
    cosmos = GaussianWamCosmosConfig(device="cpu", **libero_features())
    assert counts(cosmos) == {
        "Wan2.1 VAE": (126_892_531, {torch.float32}),
        "T5-11B encoder": (4_864_791_552, {torch.float32}),
    }
    with_embeddings = GaussianWamCosmosConfig(
        device="cpu", text_embeddings="embeddings.safetensors", **libero_features()
    )
    assert list(counts(with_embeddings)) == ["Wan2.1 VAE"]  # precomputed instructions: no T5 in training


def test_the_memory_plan_prints_each_policys_bytes_and_what_its_recipe_needs():
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).parents[1]
    result = subprocess.run(
        [sys.executable, "bench/memory_plan.py"], cwd=root, capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stderr[-2000:]
    fastwam, cosmos = result.stdout.split("\nCosmos+G")
    # FastWAM+G trains its 6.0 B parameters in bf16: weights, gradients and AdamW's two moments, 2 bytes each
    assert "batch 4 per process" in fastwam and "trained weights             12.1 GB" in fastwam
    assert "AdamW states                24.1 GB" in fastwam and "weights and states          61.0 GB" in fastwam
    assert "one 80 GB GPU at        batch 1: fits; batch 4: fits" in fastwam  # the recipe's batch, tightly
    # Cosmos+G's DiT and heads in float32 (1,958,004,034 x 4 bytes), and the recipe's 240 a process does not fit
    assert "batch 240 per process" in cosmos and "trained weights              7.8 GB" in cosmos
    assert "batch 1: fits; batch 30: needs checkpointing; batch 240: does not fit" in cosmos
