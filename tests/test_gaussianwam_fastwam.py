import pytest
import torch

from lerobot.configs import PreTrainedConfig
from lerobot.policies.factory import get_policy_class
from lerobot.policies.fastwam.configuration_fastwam import FastWAMConfig
from lerobot.policies.fastwam.modeling_fastwam import FastWAMPolicy

from lerobot_gaussianwam.distillation import DIRECT_TARGET_KEYS, TARGET_KEYS
from lerobot_gaussianwam.distillation.losses import HEADS_SEED_OFFSET, GaussianDistillationHeads
from lerobot_gaussianwam.distillation.policy import distillation_card_section
from lerobot_gaussianwam.policies.gaussianwam_fastwam.configuration_gaussianwam_fastwam import GaussianWamFastWamConfig
from lerobot_gaussianwam.policies.gaussianwam_fastwam.modeling_gaussianwam_fastwam import GaussianWamFastWamPolicy
from lerobot_gaussianwam.config_errors import ConfigError
from lerobot_gaussianwam.policies.tiny_wan import tiny_wan_components

BATCH = 2


def tiny_config(**kwargs) -> GaussianWamFastWamConfig:
    return GaussianWamFastWamConfig(preset="tiny", device="cpu", **kwargs)


def training_batch(valid_fraction: float = 0.7, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {
        "observation.images.image": torch.rand(BATCH, 9, 3, 224, 448, generator=g),
        "observation.state": torch.randn(BATCH, 8, generator=g),
        "action": torch.randn(BATCH, 32, 7, generator=g),
        "task": ["put the red cube in the bowl"] * BATCH,
        TARGET_KEYS["semantic"]: torch.randn(BATCH, 1, 7, 14, 64, generator=g),
        TARGET_KEYS["depth"]: torch.rand(BATCH, 1, 7, 14, generator=g) + 0.5,
        TARGET_KEYS["alpha"]: torch.rand(BATCH, 1, 7, 14, generator=g),
        TARGET_KEYS["valid"]: torch.rand(BATCH, 1, 7, 14, generator=g) < valid_fraction,
    }


def observation(seed: int = 1) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {
        "observation.images.image": torch.rand(1, 3, 224, 448, generator=g),
        "observation.state": torch.randn(1, 8, generator=g),
        "task": ["put the red cube in the bowl"],
    }


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    return GaussianWamFastWamPolicy(tiny_config())


def test_defaults_are_the_papers_and_the_type_is_registered():
    config = GaussianWamFastWamConfig(base_model_id=None)
    assert (config.lambda_sem, config.lambda_depth, config.lambda_alpha, config.lambda_g) == (0.01, 0.01, 0.005, 1.0)
    assert config.distill_layer is None and config.distill_layer_index == 29  # layer 30 of 30
    assert config.distill_mode == "gaussian"
    assert (config.use_semantic_loss, config.use_depth_loss, config.use_alpha_loss) == (True, True, True)
    assert config.token_layout.token_grid == (1, 7, 14)
    assert PreTrainedConfig.get_choice_class("gaussianwam_fastwam") is GaussianWamFastWamConfig
    assert get_policy_class("gaussianwam_fastwam") is GaussianWamFastWamPolicy
    # The default (paper-size) architecture is FastWAM's own.
    assert config.video_dit_config == FastWAMConfig(base_model_id=None).video_dit_config


def test_the_small_preset_is_six_layers_on_the_tiny_components_and_trains_its_heads():
    config = GaussianWamFastWamConfig(preset="small", device="cpu")
    assert config.num_distill_layers == 6 and config.distill_layer_index == 5
    assert (config.video_dit_config["hidden_dim"], config.action_dit_config["hidden_dim"]) == (256, 128)
    torch.manual_seed(0)
    policy = GaussianWamFastWamPolicy(config)  # offline: the seeded small Wan components
    assert sum(p.numel() for p in policy.model.mot.parameters()) == 9_513_287  # the tiny preset's: 86,279
    loss, metrics = policy.forward(training_batch())
    loss.backward()
    assert torch.isfinite(loss) and metrics["loss_gaussian"] > 0
    assert policy.distill_heads.semantic[0].weight.grad.abs().sum() > 0
    assert "Small preset: build it inside" in config.plain_loading_note()


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"preset": "huge"}, "unknown preset 'huge'"),
        ({"distill_mode": "clip"}, "unknown distill_mode 'clip'"),
        ({"preset": "tiny", "distill_layer": 3}, r"distill_layer must be in 1..2"),
    ],
)
def test_bad_config_values_are_refused(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        GaussianWamFastWamConfig(base_model_id=None, **kwargs)


def test_training_forward_adds_and_logs_the_distillation_losses(policy):
    torch.manual_seed(0)
    loss, metrics = policy.forward(training_batch())
    assert torch.isfinite(loss)
    for name in ("loss_video", "loss_action", "loss_sem", "loss_depth", "loss_alpha", "gaussian_valid_fraction"):
        assert name in metrics, name
    assert 0.5 < metrics["gaussian_valid_fraction"] < 0.9
    expected = 0.01 * metrics["loss_sem"] + 0.01 * metrics["loss_depth"] + 0.005 * metrics["loss_alpha"]
    assert metrics["loss_gaussian"] == pytest.approx(expected, rel=1e-5)
    torch.manual_seed(0)
    wam_loss, _ = FastWAMPolicy.forward(policy, training_batch())
    assert loss.item() == pytest.approx(wam_loss.item() + expected, rel=1e-5)
    assert all(not layer._forward_hooks for layer in policy.model.mot.layers)


def test_the_training_views_are_the_current_frame_fastwam_builds_with_targets_on_its_pixels(policy):
    from test_image_warp import assert_targets_name_the_pixels_seen, coordinate_images, coordinate_targets

    layout = policy.config.token_layout  # one camera, 224 x 448: 7 x 14 tokens
    images = coordinate_images(BATCH * 9, 224, 448).unflatten(0, (BATCH, 9))  # [B, T, 3, H, W]
    images[:, 1:] = 0.0  # only the current frame holds the coordinates
    targets = coordinate_targets(BATCH, layout)
    targets["semantic"] = torch.nn.functional.pad(targets["semantic"], (0, 62))
    batch = {**training_batch(), "observation.images.image": images, **{TARGET_KEYS[n]: v for n, v in targets.items()}}
    seen, moved = policy.training_views(batch)
    assert seen.shape == (BATCH, 1, 3, 224, 448)
    torch.testing.assert_close(seen[:, 0], images[:, 0], rtol=0, atol=1e-6)  # FastWAM moves no pixel
    assert torch.equal(moved["semantic"], targets["semantic"]) and torch.equal(moved["valid"], targets["valid"])
    assert_targets_name_the_pixels_seen(
        {**moved, "semantic": moved["semantic"][..., :2]}, seen[:, 0], layout.view_tokens
    )


def test_a_batch_without_valid_cells_adds_exactly_zero(policy):
    torch.manual_seed(0)
    wam_loss, gaussian_loss, metrics = policy.losses(training_batch(valid_fraction=0.0))
    assert gaussian_loss.item() == 0.0 and metrics["gaussian_valid_fraction"] == 0.0
    assert all(torch.isfinite(torch.tensor(v)) for v in metrics.values())
    gaussian_loss.backward()
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in policy.distill_heads.parameters())
    policy.zero_grad(set_to_none=True)


def test_missing_or_misshapen_targets_are_refused(policy):
    batch = training_batch()
    del batch[TARGET_KEYS["depth"]]
    with pytest.raises(KeyError, match="observation.gaussian.depth"):
        policy.forward(batch)
    batch = training_batch()
    batch[TARGET_KEYS["valid"]] = batch[TARGET_KEYS["valid"]][..., :7]
    with pytest.raises(ValueError, match=r"on a \[1, 7, 7\] grid, the policy's token grid is \[1, 7, 14\]"):
        policy.forward(batch)


def test_without_any_distillation_loss_the_targets_are_not_needed():
    torch.manual_seed(0)
    plain = GaussianWamFastWamPolicy(tiny_config(use_semantic_loss=False, use_depth_loss=False, use_alpha_loss=False))
    batch = {k: v for k, v in training_batch().items() if not k.startswith("observation.gaussian")}
    loss, metrics = plain.forward(batch)
    assert torch.isfinite(loss) and "loss_sem" not in metrics


def _distillation_gradients(config: GaussianWamFastWamConfig) -> dict[str, bool]:
    torch.manual_seed(0)
    policy = GaussianWamFastWamPolicy(config)
    torch.manual_seed(1)
    _, gaussian_loss, _ = policy.losses(training_batch())
    gaussian_loss.backward()

    def reached(module) -> bool:
        return any(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters())

    layers = policy.model.mot.layers
    return {
        "layer1_video": reached(layers[0].blocks["video"]),
        "layer2_video": reached(layers[1].blocks["video"]),
        "action_expert": any(reached(layer.blocks["action"]) for layer in layers),
        "head_sem": reached(policy.distill_heads.semantic),
        "head_depth": reached(policy.distill_heads.depth),
        "head_alpha": reached(policy.distill_heads.alpha),
    }


def test_distill_layer_and_switches_decide_what_the_distillation_trains():
    last = _distillation_gradients(tiny_config())
    assert last == {
        "layer1_video": True,
        "layer2_video": True,
        "action_expert": False,
        "head_sem": True,
        "head_depth": True,
        "head_alpha": True,
    }
    first = _distillation_gradients(tiny_config(distill_layer=1))
    assert first["layer1_video"] and not first["layer2_video"]
    no_depth = _distillation_gradients(tiny_config(use_depth_loss=False))
    assert not no_depth["head_depth"] and no_depth["head_sem"] and no_depth["head_alpha"]
    no_sem_alpha = _distillation_gradients(tiny_config(use_semantic_loss=False, use_alpha_loss=False))
    assert (no_sem_alpha["head_sem"], no_sem_alpha["head_depth"], no_sem_alpha["head_alpha"]) == (False, True, False)


def test_inference_is_plain_fastwam(policy):
    """A plain FastWAM holding the same weights (without the heads) acts bitwise identically."""
    fastwam_config = FastWAMConfig(
        base_model_id=None,
        device="cpu",
        torch_dtype="float32",
        video_dit_config=policy.config.video_dit_config,
        action_dit_config=policy.config.action_dit_config,
        tokenizer_max_len=policy.config.tokenizer_max_len,
        context_len=policy.config.context_len,
    )
    with tiny_wan_components():
        plain = FastWAMPolicy(fastwam_config)
    state = {k: v for k, v in policy.state_dict().items() if not k.startswith("distill_heads.")}
    plain.load_state_dict(state, strict=True)
    ours = policy.predict_action_chunk(observation())
    theirs = plain.predict_action_chunk(observation())
    assert ours.shape == (1, 32, 7)
    assert torch.equal(ours, theirs)
    head_params = sum(p.numel() for p in policy.distill_heads.parameters())
    assert sum(p.numel() for p in policy.parameters()) - head_params == sum(p.numel() for p in plain.parameters())


def test_a_policy_without_proprio_acts_on_observations_that_carry_a_state():
    """lerobot's FastWAM with proprio_dim=None trains without the state; every LIBERO observation
    still carries one, on which it acts as if there were none."""
    torch.manual_seed(0)
    policy = GaussianWamFastWamPolicy(tiny_config(proprio_dim=None))
    with_state = observation()
    without_state = {key: value for key, value in with_state.items() if key != "observation.state"}
    assert policy.model.proprio_encoder is None
    actions = policy.predict_action_chunk(with_state)
    assert actions.shape == (1, 32, 7)
    assert torch.equal(actions, policy.predict_action_chunk(without_state))


def test_tiny_preset_is_deterministic_and_round_trips_through_save_and_load(policy, tmp_path):
    torch.manual_seed(123)  # the frozen tiny components must not depend on the global seed
    again = GaussianWamFastWamPolicy(tiny_config())
    for mine, theirs in zip(policy.model.vae.parameters(), again.model.vae.parameters()):
        assert torch.equal(mine, theirs)
    for mine, theirs in zip(policy.model.text_encoder.parameters(), again.model.text_encoder.parameters()):
        assert torch.equal(mine, theirs)
    policy.save_pretrained(tmp_path)
    loaded = GaussianWamFastWamPolicy.from_pretrained(tmp_path, strict=True)
    assert isinstance(loaded.config, GaussianWamFastWamConfig) and loaded.config.preset == "tiny"
    assert torch.equal(loaded.predict_action_chunk(observation()), policy.predict_action_chunk(observation()))


def test_direct_2d_baseline_trains_on_the_teacher_maps_without_alpha():
    torch.manual_seed(0)
    direct = GaussianWamFastWamPolicy(tiny_config(distill_mode="direct_2d"))
    batch = training_batch()
    for name in ("semantic", "depth", "valid"):
        batch[DIRECT_TARGET_KEYS[name]] = batch.pop(TARGET_KEYS[name])
    del batch[TARGET_KEYS["alpha"]]
    _, gaussian_loss, metrics = direct.losses(batch)
    assert "loss_alpha" not in metrics and {"loss_sem", "loss_depth"} <= set(metrics)
    gaussian_loss.backward()
    assert all(p.grad is None for p in direct.distill_heads.alpha.parameters())
    assert all(p.grad is not None for p in direct.distill_heads.depth.parameters())
    del batch[DIRECT_TARGET_KEYS["depth"]]
    with pytest.raises(KeyError, match="observation.teacher2d.depth"):
        direct.forward(batch)


def _plain_tiny_fastwam(config: GaussianWamFastWamConfig) -> FastWAMPolicy:
    with tiny_wan_components():
        return FastWAMPolicy(config.plain_config())


def test_with_distillation_off_the_policy_trains_bitwise_like_fastwam():
    config = tiny_config(use_semantic_loss=False, use_depth_loss=False, use_alpha_loss=False)
    torch.manual_seed(0)
    ours = GaussianWamFastWamPolicy(config)
    ours_next_draw = torch.rand(4)
    torch.manual_seed(0)
    base = _plain_tiny_fastwam(config)
    assert torch.equal(ours_next_draw, torch.rand(4))  # the same random stream after construction
    assert not hasattr(ours, "distill_heads")
    assert list(ours.state_dict()) == list(base.state_dict())
    assert all(torch.equal(a, b) for a, b in zip(ours.state_dict().values(), base.state_dict().values()))
    assert len(ours.get_optim_params()) == len(base.get_optim_params())
    batch = {k: v for k, v in training_batch().items() if not k.startswith("observation.gaussian")}
    for policy in (ours, base):
        optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-3)
        torch.manual_seed(1)
        loss, _ = policy.forward(batch)
        loss.backward()
        optimizer.step()
        policy.step_loss = loss.detach()
    assert torch.equal(ours.step_loss, base.step_loss)
    assert all(torch.equal(a, b) for a, b in zip(ours.state_dict().values(), base.state_dict().values()))
    assert "Off for this run: the policy is a plain FastWAM" in distillation_card_section(config)


def test_with_distillation_on_the_heads_are_the_only_addition():
    config = tiny_config()
    torch.manual_seed(0)
    ours = GaussianWamFastWamPolicy(config)
    torch.manual_seed(0)
    base = _plain_tiny_fastwam(config)
    heads = [k for k in ours.state_dict() if k.startswith("distill_heads.")]
    assert len(heads) == 12  # 3 heads x (2 linear layers x weight, bias)
    assert [k for k in ours.state_dict() if k not in heads] == list(base.state_dict())
    assert len(ours.get_optim_params()) == len(base.get_optim_params()) + 12


def test_with_distillation_nearly_nil_the_base_draws_and_trains_as_fastwam():
    # The heads draw from their own generator: the base's parameters, its noise draws and the
    # data order that follows are the base arm's, so arms differ by their loss alone.
    config = tiny_config(lambda_g=1e-12)
    torch.manual_seed(0)
    ours = GaussianWamFastWamPolicy(config)
    ours_next_draw = torch.rand(4)
    torch.manual_seed(0)
    base = _plain_tiny_fastwam(config)
    assert torch.equal(ours_next_draw, torch.rand(4))
    base_part = {k: v for k, v in ours.state_dict().items() if not k.startswith("distill_heads.")}
    assert all(torch.equal(v, base.state_dict()[k]) for k, v in base_part.items())
    batch = training_batch()
    losses = {"ours": [], "base": []}
    for name, policy in (("ours", ours), ("base", base)):
        optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-3)
        torch.manual_seed(1)
        for _ in range(3):
            loss, _ = policy.forward(batch if name == "ours" else _without_targets(batch))
            loss.backward()
            optimizer.step()
            optimizer.zero_grad()
            losses[name].append(loss.item())
    assert losses["ours"] == pytest.approx(losses["base"], rel=1e-5)
    assert losses["base"][0] != pytest.approx(losses["base"][2], rel=1e-3)  # the steps did train


def test_the_heads_start_from_the_runs_seed_alone():
    torch.manual_seed(3)
    first = GaussianWamFastWamPolicy(tiny_config()).distill_heads.state_dict()
    torch.manual_seed(3)
    torch.rand(100)  # draws before the policy is built do not move its heads
    again = GaussianWamFastWamPolicy(tiny_config()).distill_heads.state_dict()
    assert all(torch.equal(first[k], again[k]) for k in first)
    config = tiny_config()
    token_dim = config.video_dit_config["hidden_dim"]
    expected = GaussianDistillationHeads(token_dim, 64, config.head_hidden_dim, seed=3 + HEADS_SEED_OFFSET)
    assert all(torch.equal(first[k], v) for k, v in expected.state_dict().items())


def _without_targets(batch: dict) -> dict:
    return {k: v for k, v in batch.items() if not k.startswith("observation.gaussian")}


def test_an_image_size_that_does_not_split_into_tokens_is_refused_when_the_config_is_built():
    with pytest.raises(ConfigError, match="image size 200x448 does not split into 1 views of 32-px tokens"):
        tiny_config(image_size=(200, 448))
    # without distillation the policy is FastWAM, which takes the size as it is
    assert tiny_config(
        image_size=(200, 448), use_semantic_loss=False, use_depth_loss=False, use_alpha_loss=False
    ).image_size == (200, 448)
    config = tiny_config(image_size=(224, 480))  # one camera of 15 tokens: fine
    two_cameras = {
        f"observation.images.{name}": {"dtype": "image", "shape": (240, 320, 3)} for name in ("front", "side")
    }
    two_cameras["observation.state"] = {"dtype": "float32", "shape": (8,)}
    with pytest.raises(
        ConfigError,
        match="image size 224x480 does not split into 2 views of 32-px tokens: the height "
        "must be a multiple of 32 and the width of 64",
    ):
        config.set_dataset_feature_metadata(two_cameras)  # as make_policy does with the dataset's cameras
    three_cameras = {
        f"observation.images.{name}": {"dtype": "image", "shape": (240, 320, 3)}
        for name in ("head_camera", "left_camera", "right_camera")
    }
    three_cameras["observation.state"] = {"dtype": "float32", "shape": (8,)}
    wide = tiny_config(image_size=(224, 672))
    wide.set_dataset_feature_metadata(three_cameras)
    assert wide.token_layout.token_grid == (1, 7, 21)
    assert wide.token_layout.cameras == tuple(sorted(k for k in three_cameras if "images" in k))


def test_a_new_policy_starts_from_base_weights_and_a_trained_one_never_reads_them(tmp_path):
    torch.manual_seed(7)
    base = _plain_tiny_fastwam(tiny_config())
    base.save_pretrained(tmp_path / "base")
    torch.manual_seed(0)
    ours = GaussianWamFastWamPolicy(tiny_config(base_weights=str(tmp_path / "base")))
    for name, value in base.state_dict().items():
        assert torch.equal(ours.state_dict()[name], value), name
    ours.save_pretrained(tmp_path / "trained")
    (tmp_path / "base" / "model.safetensors").unlink()
    loaded = GaussianWamFastWamPolicy.from_pretrained(tmp_path / "trained")
    assert all(torch.equal(a, b) for a, b in zip(loaded.state_dict().values(), ours.state_dict().values()))


def test_the_paper_size_config_starts_from_fastwam_base_through_its_own_processors():
    from pathlib import Path

    config = GaussianWamFastWamConfig(device="cpu")
    # the targets step lives in this policy's preprocessor: lerobot-train must build it, not load fastwam_base's
    assert config.pretrained_path is None and config.base_weights == "lerobot/fastwam_base"
    plain = GaussianWamFastWamConfig(device="cpu", use_semantic_loss=False, use_depth_loss=False, use_alpha_loss=False)
    assert plain.pretrained_path == Path("lerobot/fastwam_base") and plain.base_weights is None  # FastWAM's own way


def test_the_tiny_vae_standardizes_its_latents_of_libero_frames(libero_object_recording):
    """As Wan2.2's constants do for its VAE: per channel, the tiny VAE's latents of LIBERO frames
    (other episodes than those its constants were measured on) are about zero-mean and of unit
    spread, so the images register against the diffusion's unit noise."""
    from lerobot_gaussianwam.policies.tiny_wan import TINY_LATENTS_MEAN, TINY_LATENTS_STD, raw_latent_statistics
    from lerobot_gaussianwam.policies.tiny_wan import tiny_wan_vae
    from lerobot_gaussianwam.study.loading import load_dataset, side_by_side_frames

    frames = side_by_side_frames(load_dataset(libero_object_recording), stride=5)  # [N, 3, H, W * V]
    raw_mean, raw_std = raw_latent_statistics(tiny_wan_vae(), frames)  # [48], [48]
    mean = (raw_mean - torch.tensor(TINY_LATENTS_MEAN)) / torch.tensor(TINY_LATENTS_STD)  # of the standardized
    std = raw_std / torch.tensor(TINY_LATENTS_STD)
    assert mean.abs().max() < 0.5
    assert 0.5 < std.min() and std.max() < 2.0
