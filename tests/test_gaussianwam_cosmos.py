"""gaussianwam_cosmos: Cosmos Policy with the Gaussian distillation heads on a DiT block's
current-observation tokens (latent frames 2 and 3)."""

import dataclasses

import pytest
import torch
from lerobot.policies.factory import get_policy_class

from lerobot_gaussianwam.distillation import TARGET_KEYS
from lerobot_gaussianwam.distillation.policy import distillation_card_section
from lerobot_gaussianwam.policies.cosmos_policy import latent_layout
from lerobot_gaussianwam.policies.cosmos_policy.configuration_cosmos_policy import CosmosConfig
from lerobot_gaussianwam.policies.cosmos_policy.images import AUGMENTATION_DRAWS
from lerobot_gaussianwam.policies.cosmos_policy.modeling_cosmos_policy import CosmosPolicy
from lerobot_gaussianwam.policies.gaussianwam_cosmos.configuration_gaussianwam_cosmos import GaussianWamCosmosConfig
from lerobot_gaussianwam.config_errors import ConfigError
from lerobot_gaussianwam.policies.gaussianwam_cosmos.modeling_gaussianwam_cosmos import GaussianWamCosmosPolicy
from test_cosmos_policy import features, training_batch

BATCH = 2


def tiny_config(**kwargs) -> GaussianWamCosmosConfig:
    return GaussianWamCosmosConfig(preset="tiny", device="cpu", **features(), **kwargs)


def batch_with_targets(valid_fraction: float = 0.7, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed + 100)
    return {
        **training_batch(BATCH, seed),
        TARGET_KEYS["semantic"]: torch.randn(BATCH, 2, 14, 14, 64, generator=g),
        TARGET_KEYS["depth"]: torch.rand(BATCH, 2, 14, 14, generator=g) + 0.5,
        TARGET_KEYS["alpha"]: torch.rand(BATCH, 2, 14, 14, generator=g),
        TARGET_KEYS["valid"]: torch.rand(BATCH, 2, 14, 14, generator=g) < valid_fraction,
    }


@pytest.fixture(scope="module")
def policy() -> GaussianWamCosmosPolicy:
    torch.manual_seed(0)
    return GaussianWamCosmosPolicy(tiny_config())


def test_the_layout_is_one_latent_frame_a_view_wrist_first_and_the_paper_defaults_hold():
    config = GaussianWamCosmosConfig(**features())
    assert get_policy_class("gaussianwam_cosmos") is GaussianWamCosmosPolicy
    layout = config.token_layout
    assert (layout.name, layout.frames, layout.view_tokens) == ("cosmos", ((0,), (1,)), (14, 14))
    assert layout.cameras == ("observation.images.image2", "observation.images.image")
    assert layout.token_grid == (2, 14, 14)
    assert config.distill_layer_index == 27 and config.num_distill_layers == 28  # the last of 28 DiT blocks
    assert (config.lambda_sem, config.lambda_depth, config.lambda_alpha) == (0.01, 0.01, 0.005)
    assert config.image_augmentation is True  # Cosmos Policy's recipe, the targets moved with it
    assert tiny_config().token_layout == layout  # the tiny preset shares the full one's layout


def test_cosmos_policy_and_cosmos_g_draw_the_same_augmentation():
    batch = batch_with_targets()
    plain = CosmosPolicy(tiny_config().plain_config()).train()
    ours = GaussianWamCosmosPolicy(tiny_config()).train()
    torch.manual_seed(3)
    expected = plain.with_augmentation_draws(batch)[AUGMENTATION_DRAWS]
    torch.manual_seed(3)
    drawn, warps = ours.training_image_warps(batch)
    assert all(
        torch.equal(getattr(drawn[AUGMENTATION_DRAWS], f.name), getattr(expected, f.name))
        for f in dataclasses.fields(expected)
    )
    assert [stage.shape for stage in warps] == [(BATCH, 2, 2, 3)] * 2  # the crop and the rotation
    assert all(torch.equal(stage[:, 0], stage[:, 1]) for stage in warps)  # both views alike
    unchanged, no_warps = ours.eval().training_image_warps(batch)  # evaluation: no augmentation
    assert unchanged is batch and no_warps is None


@pytest.mark.parametrize("flip_images", [False, True])
def test_after_the_augmentation_every_valid_target_names_the_pixel_its_token_sees(flip_images):
    from test_image_warp import (
        assert_targets_name_the_pixels_seen,
        augmentation_without_colour,
        coordinate_images,
        coordinate_targets,
    )

    policy = GaussianWamCosmosPolicy(tiny_config(flip_images=flip_images)).train()
    policy.augmentation = augmentation_without_colour(crop_area=0.7, rotation_degrees=30.0)
    images = coordinate_images(BATCH * 2, 64, 64).unflatten(0, (BATCH, 2))  # [B, T, 3, H, W]: each pixel its place
    targets = coordinate_targets(BATCH, policy.config.token_layout)
    targets["semantic"] = torch.nn.functional.pad(targets["semantic"], (0, 62))  # (x, y), then zeros to 64 channels
    batch = {
        **training_batch(BATCH),
        "observation.images.image": images,
        "observation.images.image2": images.clone(),
        **{TARGET_KEYS[name]: value for name, value in targets.items()},
    }
    torch.manual_seed(0)
    seen, moved = policy.training_views(batch)  # what the DiT receives, in the dataset's frame; the targets moved
    torch.manual_seed(0)
    drawn, _ = policy.training_image_warps(batch)
    as_received = policy.camera_images(drawn, step=None, training=True)[latent_layout.AGENTVIEW]  # in [-1, 1]
    torch.testing.assert_close(seen[:, 1], policy.config.input_flips.apply((as_received + 1) / 2).clamp(0, 1))
    for view in range(2):
        view_targets = {name: value[:, view : view + 1] for name, value in moved.items()}
        view_targets["semantic"] = view_targets["semantic"][..., :2]
        assert_targets_name_the_pixels_seen(view_targets, seen[:, view], (14, 14))


def test_the_heads_read_the_tokens_of_latent_frames_two_and_three(policy):
    tokens = torch.arange(9 * 196, dtype=torch.float32)[None, :, None].expand(1, -1, 3)
    current = policy.current_observation_tokens(tokens)
    assert current.shape == (1, 2, 14, 14, 3)
    assert current[0, 0, 0, 0, 0] == 392 and current[0, 1, 0, 0, 0] == 588 and current[0, 1, 13, 13, 0] == 783


def test_training_adds_and_logs_the_distillation_losses_on_the_chosen_block(policy):
    policy.train()
    torch.manual_seed(0)
    loss, metrics = policy.forward(batch_with_targets())
    for name in ("loss_action", "loss_value", "loss_sem", "loss_depth", "loss_alpha", "loss_gaussian"):
        assert name in metrics, name
    expected = 0.01 * metrics["loss_sem"] + 0.01 * metrics["loss_depth"] + 0.005 * metrics["loss_alpha"]
    assert metrics["loss_gaussian"] == pytest.approx(expected, rel=1e-5)
    torch.manual_seed(0)
    base_loss, _ = CosmosPolicy.forward(policy, batch_with_targets())
    assert loss.item() == pytest.approx(base_loss.item() + expected, rel=1e-5)
    assert all(not block._forward_hooks for block in policy.transformer.transformer_blocks)
    policy.zero_grad(set_to_none=True)
    _, gaussian_loss, _ = policy.losses(batch_with_targets())
    gaussian_loss.backward()
    blocks = policy.transformer.transformer_blocks
    assert blocks[0].attn1.to_q.weight.grad.abs().sum() > 0  # L_G trains the blocks up to the distilled one
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in policy.transformer.proj_out.parameters())
    policy.zero_grad(set_to_none=True)


def test_the_targets_must_be_on_the_cosmos_grid(policy):
    batch = batch_with_targets()
    batch[TARGET_KEYS["valid"]] = batch[TARGET_KEYS["valid"]][:, :1]
    with pytest.raises(ValueError, match=r"on a \[1, 14, 14\] grid, the policy's token grid is \[2, 14, 14\]"):
        policy.forward(batch)


def test_with_distillation_off_the_policy_trains_bitwise_like_cosmos_policy():
    config = tiny_config(use_semantic_loss=False, use_depth_loss=False, use_alpha_loss=False)
    torch.manual_seed(0)
    ours = GaussianWamCosmosPolicy(config)
    torch.manual_seed(0)
    base = CosmosPolicy(config.plain_config())
    assert not hasattr(ours, "distill_heads") and list(ours.state_dict()) == list(base.state_dict())
    losses = []
    for model in (ours, base):
        model.train()
        torch.manual_seed(1)
        losses.append(model.forward(training_batch())[0])
    assert torch.equal(losses[0], losses[1])
    assert "Off for this run: the policy is a plain Cosmos Policy" in distillation_card_section(config)


def test_with_distillation_on_the_heads_are_the_only_addition():
    config = tiny_config()
    torch.manual_seed(0)
    ours = GaussianWamCosmosPolicy(config)
    ours_next_draw = torch.rand(4)
    torch.manual_seed(0)
    base = CosmosPolicy(config.plain_config())
    assert torch.equal(ours_next_draw, torch.rand(4))  # the heads draw from their own generator
    heads = [k for k in ours.state_dict() if k.startswith("distill_heads.")]
    assert len(heads) == 12
    assert [k for k in ours.state_dict() if k not in heads] == list(base.state_dict())
    assert all(torch.equal(ours.state_dict()[k], v) for k, v in base.state_dict().items())
    assert len(ours.get_optim_params()) == len(base.get_optim_params()) + 12
    assert isinstance(config.plain_config(), CosmosConfig) and config.plain_config().type == "cosmos_policy"


def test_the_distill_layer_picks_the_hooked_block():
    policy = GaussianWamCosmosPolicy(tiny_config(distill_layer=1))
    assert policy.distill_layer_module(policy.config.distill_layer_index) is policy.transformer.transformer_blocks[0]
    with pytest.raises(ConfigError, match=r"distill_layer must be in 1..2 \(the DiT blocks\), got 3"):
        tiny_config(distill_layer=3)


def test_a_new_policy_starts_from_a_cosmos_policy_checkpoint_and_a_trained_one_never_reads_it(tmp_path):
    torch.manual_seed(7)
    base = CosmosPolicy(tiny_config().plain_config())
    base.save_pretrained(tmp_path / "base")  # e.g. a converted release (lerobot-gaussianwam-cosmos-convert)
    torch.manual_seed(0)
    ours = GaussianWamCosmosPolicy(tiny_config(base_weights=str(tmp_path / "base")))
    for name, value in base.state_dict().items():
        assert torch.equal(ours.state_dict()[name], value), name
    ours.save_pretrained(tmp_path / "trained")
    (tmp_path / "base" / "model.safetensors").unlink()
    loaded = GaussianWamCosmosPolicy.from_pretrained(tmp_path / "trained")
    assert all(torch.equal(a, b) for a, b in zip(loaded.state_dict().values(), ours.state_dict().values()))


def test_with_mirrored_images_the_heads_read_the_token_grid_mirrored_back_onto_the_targets():
    policy = GaussianWamCosmosPolicy(tiny_config(flip_images=True))
    tokens = torch.arange(9 * 196, dtype=torch.float32)[None, :, None]
    current = policy.current_observation_tokens(tokens)
    assert current[0, 0, 0, 0, 0] == 392 + 13 and current[0, 0, 0, 13, 0] == 392  # row 0 of the wrist frame, reversed
    assert current[0, 1, 5, 0, 0] == 588 + 5 * 14 + 13


def test_gradient_checkpointing_gives_the_same_losses_and_gradients():
    def step(checkpointing: bool) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        torch.manual_seed(0)
        policy = GaussianWamCosmosPolicy(tiny_config(gradient_checkpointing=checkpointing)).train()
        assert policy.transformer.gradient_checkpointing is checkpointing
        torch.manual_seed(1)
        loss, _ = policy.forward(batch_with_targets())
        loss.backward()
        return loss.detach(), {name: p.grad for name, p in policy.named_parameters() if p.grad is not None}

    (plain_loss, plain), (loss, grads) = step(False), step(True)
    torch.testing.assert_close(loss, plain_loss, rtol=0, atol=0)
    assert grads.keys() == plain.keys() and any(name.startswith("distill_heads.") for name in grads)
    for name, grad in grads.items():
        torch.testing.assert_close(grad, plain[name], rtol=1e-5, atol=1e-6, msg=name)
