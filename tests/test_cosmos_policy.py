"""cosmos_policy: the latent sequence, the rectified-flow training and sampler, the
processors, and the policy at tiny size."""

import math
import subprocess
import sys

import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature

from lerobot_gaussianwam.policies.cosmos_policy import latent_layout as L
from lerobot_gaussianwam.policies.cosmos_policy.configuration_cosmos_policy import CosmosConfig
from lerobot_gaussianwam.policies.cosmos_policy.modeling_cosmos_policy import CosmosPolicy
from lerobot_gaussianwam.policies.cosmos_policy.processor_cosmos_policy import (
    CosmosValueStep,
    axis_angle_to_quaternion,
    libero_released_proprio,
    value_targets,
)
from lerobot_gaussianwam.config_errors import ConfigError
from lerobot_gaussianwam.policies.cosmos_policy.rectified_flow import (
    SigmaDistribution,
    karras_sigmas,
    multistep_sample,
    preconditioning,
)

IMAGE = 64  # the dataset's images; the policy resizes them to its 224


def features(state_dim: int = 8, image_size: int = IMAGE) -> dict:
    """lerobot's LIBERO features: two cameras of ``image_size`` square, the state, 7-D actions."""
    return {
        "input_features": {
            "observation.images.image": PolicyFeature(FeatureType.VISUAL, (3, image_size, image_size)),
            "observation.images.image2": PolicyFeature(FeatureType.VISUAL, (3, image_size, image_size)),
            "observation.state": PolicyFeature(FeatureType.STATE, (state_dim,)),
        },
        "output_features": {"action": PolicyFeature(FeatureType.ACTION, (7,))},
    }


def training_batch(batch_size: int = 2, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {
        "observation.images.image": torch.rand(batch_size, 2, 3, IMAGE, IMAGE, generator=g),
        "observation.images.image2": torch.rand(batch_size, 2, 3, IMAGE, IMAGE, generator=g),
        "observation.state": torch.rand(batch_size, 2, 8, generator=g) * 2 - 1,
        "action": torch.rand(batch_size, 16, 7, generator=g) * 2 - 1,
        "task": ["put the bowl on the plate", "open the drawer"][:batch_size],
        L.VALUE_KEY: torch.linspace(-1, 1, batch_size),
    }


def observation(batch: dict) -> dict:
    return {
        k: (v[:, 0] if k.startswith("observation.") else v)
        for k, v in batch.items()
        if k not in ("action", L.VALUE_KEY)
    }


@pytest.fixture(scope="module")
def policy() -> CosmosPolicy:
    torch.manual_seed(0)
    return CosmosPolicy(CosmosConfig(preset="tiny", device="cpu", **features()))


# The latent sequence.


def test_a_vector_tiles_over_its_frame_and_reads_back_exactly():
    latents = torch.zeros(2, 16, 9, 28, 28)
    proprio = torch.arange(18.0).reshape(2, 9)  # 12544 values = 1393 whole copies + 7 elements
    injected = L.inject_vector(latents, L.PROPRIO, proprio)
    flat = injected[:, :, L.PROPRIO].reshape(2, -1)
    assert torch.equal(flat[:, :9], proprio) and torch.equal(flat[:, -7:], proprio[:, :7])
    assert torch.equal(flat[0, 9 * 1000 : 9 * 1001], proprio[0])
    assert torch.equal(L.read_vector(injected, L.PROPRIO, 9), proprio)
    assert injected[:, :, L.ACTION].abs().sum() == 0  # other frames untouched
    chunk = torch.randn(2, 112)  # 16 x 7: exactly 112 copies
    assert torch.allclose(L.read_vector(L.inject_vector(latents, L.ACTION, chunk), L.ACTION, 112), chunk)


def test_a_vector_larger_than_its_frame_is_refused():
    with pytest.raises(ValueError, match=r"a vector for latent frame 4 must be \[1, <= 64\], got \[1, 65\]"):
        L.inject_vector(torch.zeros(1, 1, 9, 8, 8), L.ACTION, torch.zeros(1, 65))


def test_the_pixel_video_holds_each_item_as_four_frames_after_one_blank():
    wrist, agent = torch.full((1, 3, 8, 8), 0.25), torch.full((1, 3, 8, 8), 0.5)
    video = L.pixel_video({L.WRIST: wrist, L.AGENTVIEW: agent})
    assert video.shape == (1, 3, 33, 8, 8)
    assert (video[:, :, :5] == -1).all()  # blank, then the proprio slot
    assert (video[:, :, 5:9] == 0.25).all() and (video[:, :, 9:13] == 0.5).all()
    assert (video[:, :, 13:] == -1).all()
    assert L.pixel_video({L.WRIST: wrist}, latent_frames=4).shape == (1, 3, 13, 8, 8)


def test_the_frozen_vae_encodes_in_float32_inside_a_cpu_bf16_autocast():
    """torch's CPU bf16 conv3d is a reference loop on CPUs without bf16 instructions; the frozen
    VAE gives its float32 latents instead, bitwise."""
    from lerobot_gaussianwam.policies.cosmos_policy.components import WanLatentEncoder, tiny_vae

    encoder = WanLatentEncoder(tiny_vae())
    video = torch.rand(1, 3, 5, 16, 16, generator=torch.Generator().manual_seed(0)) * 2 - 1
    expected = encoder(video)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        latents = encoder(video)
    assert latents.shape == (1, 16, 2, 2, 2) and latents.dtype == torch.float32
    assert torch.equal(latents, expected)


# Rectified flow.


def test_the_karras_grid_is_the_originals():
    torch.testing.assert_close(
        karras_sigmas(80, 4, 5), torch.tensor([80.0, 42.2911, 20.9724, 9.6183, 4.0]), atol=1e-4, rtol=0
    )


def test_preconditioning_is_rectified_flow_and_the_identity_at_sigma_zero():
    pre = preconditioning(torch.tensor([[0.0, 1.0, 3.0]]))
    torch.testing.assert_close(pre.c_noise, torch.tensor([[0.0, 0.5, 0.75]]))
    torch.testing.assert_close(pre.c_in, 1 - pre.c_noise)
    torch.testing.assert_close(pre.c_skip, 1 - pre.c_noise)
    torch.testing.assert_close(pre.c_out, -pre.c_noise)


def test_training_sigmas_follow_the_lognormal_uniform_mixture_times_three():
    sigma = SigmaDistribution().sample(200_000, generator=torch.Generator().manual_seed(0)) / 3.0
    b = 85.0
    mean_log_uniform = (b * math.log(b) - b + 1.0) / (b - 1.0)  # E[ln U(1, 85)]
    expected = 0.7 * math.log(4.0) + 0.3 * mean_log_uniform
    assert abs(sigma.log().mean().item() - expected) < 0.02
    uniform_share = ((sigma > 1) & (sigma < 85)).float().mean().item()
    lognormal_inside = torch.distributions.Normal(math.log(4), 1.2).cdf(torch.tensor(math.log(85))).item() - 0.5 * (
        1 + math.erf(-math.log(4) / (1.2 * math.sqrt(2)))
    )
    assert abs(uniform_share - (0.3 + 0.7 * lognormal_inside)) < 0.01


def test_the_sampler_solves_the_probability_flow_of_a_gaussian_to_second_order():
    """Data N(0, s^2): the ideal denoiser is s^2 / (s^2 + sigma^2) x and the ODE carries
    x(sigma_max) to x(sigma_max) sqrt(s^2 + sigma^2) / sqrt(s^2 + sigma_max^2)."""
    s2 = 4.0
    noise = torch.randn(1, 1, 1, 4, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    exact = s2 / (s2 + 16) * noise * 80 * math.sqrt(s2 + 16) / math.sqrt(s2 + 6400)
    calls = []

    def denoise(x, sigma):
        calls.append(float(sigma[0, 0]))
        return s2 / (s2 + sigma[:, None, :, None, None] ** 2) * x

    def error(num: int) -> float:
        return ((multistep_sample(denoise, noise, karras_sigmas(80, 4, num)) - exact).abs() / exact.abs()).max().item()

    assert error(5) < 0.02  # the 5-evaluation grid
    assert calls == pytest.approx(karras_sigmas(80, 4, 5).tolist(), rel=1e-6)  # the last evaluation is at sigma_min
    assert error(9) / error(17) > 3.5  # halving the steps quarters the error: second order


# Processors.


def test_value_targets_discount_from_the_episode_end_at_t_plus_16():
    ends = torch.tensor([20, 50])  # episode 0: frames 0..19, episode 1: 20..49
    index, episode = torch.tensor([0, 3, 10, 20, 49]), torch.tensor([0, 0, 0, 1, 1])
    value = value_targets(index, episode, ends, offset=16, gamma=0.99)
    expected = torch.tensor([2 * 0.99**3 - 1, 1.0, 1.0, 2 * 0.99**13 - 1, 1.0])
    torch.testing.assert_close(value, expected)


def test_the_value_step_passes_environment_observations_and_round_trips_its_episodes():
    from lerobot.processor import TransitionKey

    step = CosmosValueStep(offset=16, gamma=0.99, episode_ends=torch.tensor([20]))
    observation_only = {
        TransitionKey.OBSERVATION: {"observation.state": torch.zeros(1, 8)},
        TransitionKey.COMPLEMENTARY_DATA: {},
    }
    assert step(observation_only) is observation_only
    out = step({TransitionKey.COMPLEMENTARY_DATA: {"index": torch.tensor([2]), "episode_index": torch.tensor([0])}})
    torch.testing.assert_close(out[TransitionKey.COMPLEMENTARY_DATA][L.VALUE_KEY], torch.tensor([2 * 0.99**1 - 1]))
    restored = CosmosValueStep(**step.get_config())
    restored.load_state_dict(step.state_dict())
    assert torch.equal(restored.episode_ends, torch.tensor([20]))


def robosuite_quat2axisangle(quat):  # robosuite.utils.transform_utils.quat2axisangle, restated
    w = min(max(quat[3], -1.0), 1.0)
    den = math.sqrt(1.0 - w * w)
    if math.isclose(den, 0.0):
        return [0.0, 0.0, 0.0]
    return [q * 2.0 * math.acos(w) / den for q in quat[:3]]


@pytest.mark.parametrize(
    "quat", [[0.0, 0.0, 0.0, 1.0], [0.999, 0.02, -0.03, 0.02], [0.3, -0.5, 0.1, -0.8], [0.6, 0.0, 0.8, 0.0]]
)
def test_lerobots_axis_angle_turns_back_into_the_released_quaternion(quat):
    quat = (torch.tensor(quat, dtype=torch.float64) / torch.tensor(quat, dtype=torch.float64).norm()).tolist()
    axis_angle = torch.tensor(robosuite_quat2axisangle(quat), dtype=torch.float64)
    torch.testing.assert_close(
        axis_angle_to_quaternion(axis_angle), torch.tensor(quat, dtype=torch.float64), atol=1e-9, rtol=0
    )


def test_the_released_proprio_is_gripper_position_quaternion():
    state = torch.tensor([[0.1, 0.2, 0.3, 0.0, 0.0, math.pi / 2, 0.04, -0.04]])
    proprio = libero_released_proprio(state)
    s = math.sqrt(0.5)
    torch.testing.assert_close(proprio, torch.tensor([[0.04, -0.04, 0.1, 0.2, 0.3, 0.0, 0.0, s, s]]))
    with pytest.raises(ValueError, match="lerobot's LIBERO state is 8-D .* got 9-D"):
        libero_released_proprio(proprio)


# The policy.


def test_the_config_defaults_are_the_originals_and_bad_values_are_refused():
    config = CosmosConfig(**features())
    assert config.type == "cosmos_policy"
    assert (config.chunk_size, config.n_action_steps, config.image_size) == (16, 16, 224)
    assert (
        config.dit_config["num_layers"] == 28
        and config.dit_config["num_attention_heads"] * config.dit_config["attention_head_dim"] == 2048
    )
    assert config.observation_delta_indices == [0, 16] and config.action_delta_indices == list(range(16))
    optimizer = config.get_optimizer_preset()
    assert (optimizer.lr, optimizer.betas, optimizer.weight_decay) == (1e-4, (0.9, 0.99), 0.1)
    with pytest.raises(ConfigError, match="unknown preset 'huge'"):
        CosmosConfig(preset="huge")
    with pytest.raises(ValueError, match=r"\['observation.images.wrist'\] not among the inputs"):
        CosmosConfig(wrist_camera="observation.images.wrist", **features()).validate_features()


def test_the_schedule_is_the_originals_two_cycles():
    config = CosmosConfig(**features())
    parameter = torch.nn.Parameter(torch.zeros(1))
    optimizer = torch.optim.AdamW([parameter], lr=1.0)
    scheduler = config.get_scheduler_preset().build(optimizer, 40_000)
    factors = [scheduler.lr_lambdas[0](step) for step in (0, 500, 1000, 15_500, 30_000, 30_001, 40_000)]
    assert factors == pytest.approx([1e-6, 0.5 + 0.5e-6, 1.0, 0.65, 0.3, 0.06, 0.06])
    one_cycle = CosmosConfig(scheduler_second_cycle_ratio=None, **features()).get_scheduler_preset()
    assert one_cycle.factor(40_000) == pytest.approx(0.3)


def test_every_sample_of_a_batch_starts_from_the_originals_one_environment_noise(policy):
    batch = observation(training_batch(2))
    batch["observation.images.image"][1] = batch["observation.images.image"][0]
    batch["observation.images.image2"][1] = batch["observation.images.image2"][0]
    batch["observation.state"][1] = batch["observation.state"][0]
    batch["task"] = [batch["task"][0]] * 2
    policy.eval()
    both = policy.sample_sequence(batch)
    alone = policy.sample_sequence({k: v[:1] for k, v in batch.items()})
    torch.testing.assert_close(both[1:], alone, rtol=0, atol=1e-5)  # batched arithmetic: float rounding only
    torch.testing.assert_close(both[0], both[1], rtol=0, atol=1e-5)


def test_training_loss_weights_the_x0_error_and_reaches_every_block(policy):
    policy.train()
    torch.manual_seed(1)
    loss, metrics = policy.forward(training_batch())
    assert torch.isfinite(loss) and loss > 0
    assert set(metrics) == {"loss_action", "loss_future_proprio", "loss_future_image", "loss_value"}
    policy.zero_grad()
    loss.backward()
    for name, parameter in policy.transformer.named_parameters():
        assert parameter.grad is not None and parameter.grad.abs().sum() > 0, name


def test_clean_conditioning_frames_come_out_of_the_denoiser_unchanged(policy):
    x = torch.randn(1, 16, 9, 28, 28)
    sigma = torch.full((1, 9), 7.0)
    sigma[:, :4] = 0
    x0_hat = policy.denoise(x, sigma, torch.zeros(1, 32, 32))
    assert torch.equal(x0_hat[:, :, :4], x[:, :, :4])
    assert not torch.allclose(x0_hat[:, :, 4:], x[:, :, 4:])


def test_a_training_batch_without_the_value_is_refused(policy):
    batch = training_batch()
    del batch[L.VALUE_KEY]
    with pytest.raises(KeyError, match="training batch has no 'value_target'.*cosmos_value"):
        policy.forward(batch)


def test_actions_are_sampled_deterministically_and_executed_open_loop(policy):
    obs = observation(training_batch(batch_size=1))
    first = policy.predict_outputs(obs)
    assert first["action"].shape == (1, 16, 7) and first["future_proprio"].shape == (1, 8)
    assert 0 <= float(first["value"]) <= 1
    torch.testing.assert_close(policy.predict_action_chunk(obs), first["action"], rtol=0, atol=0)
    policy.reset()
    executed = [policy.select_action(obs) for _ in range(16)]
    torch.testing.assert_close(torch.stack(executed, dim=1), first["action"], rtol=0, atol=0)


def test_a_saved_tiny_checkpoint_reloads_to_the_same_actions_in_a_new_process(policy, tmp_path):
    policy.save_pretrained(tmp_path)
    obs = observation(training_batch(batch_size=1))
    torch.save(obs, tmp_path / "obs.pt")
    expected = policy.predict_action_chunk(obs)
    script = (
        "import sys, torch, lerobot_gaussianwam\n"
        "from lerobot_gaussianwam.policies.cosmos_policy.modeling_cosmos_policy import CosmosPolicy\n"
        "policy = CosmosPolicy.from_pretrained(sys.argv[1])\n"
        "obs = torch.load(sys.argv[1] + '/obs.pt')\n"
        "torch.save(policy.predict_action_chunk(obs), sys.argv[1] + '/actions.pt')\n"
    )
    run = subprocess.run([sys.executable, "-c", script, str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    torch.testing.assert_close(torch.load(tmp_path / "actions.pt"), expected, rtol=0, atol=0)


# Images.


def test_augmentation_moves_all_images_of_a_sample_alike_and_samples_differently():
    from lerobot_gaussianwam.policies.cosmos_policy.images import ImageAugmentation, augment, draw_augmentation

    image = torch.rand(1, 1, 3, 32, 32, generator=torch.Generator().manual_seed(0))
    images = image.expand(2, 3, 3, 32, 32)  # two samples of three identical images
    draws = draw_augmentation(2, 32, ImageAugmentation(), generator=torch.Generator().manual_seed(1))
    out = augment(images, draws, ImageAugmentation())
    assert out.shape == images.shape and 0 <= out.min() and out.max() <= 1
    assert torch.equal(out[0, 0], out[0, 1]) and torch.equal(out[0, 0], out[0, 2])
    assert not torch.allclose(out[0, 0], out[1, 0])


def test_the_augmentation_draws_the_originals_ranges():
    from lerobot_gaussianwam.policies.cosmos_policy.images import ImageAugmentation, draw_augmentation

    augmentation = ImageAugmentation()
    assert augmentation.crop_side(224) == 213  # torchvision's RandomResizedCrop rounds sqrt(0.9) * 224
    draws = draw_augmentation(4000, 224, augmentation, generator=torch.Generator().manual_seed(0))
    for name, low, high in (
        ("brightness", 0.7, 1.3),
        ("contrast", 0.6, 1.4),
        ("saturation", 0.5, 1.5),
        ("hue", -0.05, 0.05),
        ("degrees", -5.0, 5.0),
    ):
        values = getattr(draws, name)
        assert low <= values.min() < low + 0.01 * (high - low) and high - 0.01 * (high - low) < values.max() <= high, (
            name
        )
    assert set(draws.top.tolist()) == set(range(12)) and set(draws.left.tolist()) == set(range(12))


def test_inference_images_are_mirrored_jpeg_compressed_and_centre_cropped_as_the_release_evaluates():
    from lerobot_gaussianwam.policies.cosmos_policy.images import centre_crop, jpeg_roundtrip

    ramp = torch.linspace(0, 1, 224).expand(1, 3, 224, 224)
    cropped = centre_crop(ramp, 0.9)  # the centre 212 x 212, resized back to 224
    assert cropped.shape == (1, 3, 224, 224)
    assert abs(cropped[0, 0, 0, 0].item() - 6 / 223) < 0.01 and abs(cropped[0, 0, 0, -1].item() - 217 / 223) < 0.01
    flat = torch.full((2, 3, 16, 16), 0.5)
    assert (jpeg_roundtrip(flat, 95) - 0.5).abs().max() < 2 / 255
    config = CosmosConfig(preset="tiny", flip_images=True, jpeg_quality=95, **features())
    policy = CosmosPolicy(config)
    batch = {
        "observation.images.image": ramp[:, :, :64, :64].contiguous(),
        "observation.images.image2": ramp[:, :, :64, :64].contiguous(),
    }
    prepared = policy.camera_images(batch, step=None, training=False)[L.AGENTVIEW]
    assert prepared[0, 0, 100, 0] > prepared[0, 0, 100, -1]  # mirrored: the bright side is now on the left


def test_a_value_step_without_episodes_or_for_another_dataset_says_so():
    from lerobot.processor import TransitionKey

    batch = {TransitionKey.COMPLEMENTARY_DATA: {"index": torch.tensor([25]), "episode_index": torch.tensor([0])}}
    with pytest.raises(
        ValueError, match="the cosmos_value step knows no episodes: make the processors with the dataset's metadata"
    ):
        CosmosValueStep()(batch)
    with pytest.raises(
        ValueError,
        match="a frame index lies past its episode's end: the cosmos_value step was made for another dataset",
    ):
        CosmosValueStep(episode_ends=torch.tensor([20]))(batch)
