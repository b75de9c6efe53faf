"""Configuration of Cosmos Policy (Kim et al. 2026) as a LeRobot policy."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from lerobot.configs import FeatureType, NormalizationMode, PolicyFeature, PreTrainedConfig
from lerobot.optim import AdamWConfig
from lerobot.optim.schedulers import LRSchedulerConfig
from lerobot.utils.constants import ACTION, OBS_STATE
from torch.optim import Optimizer
from torch.optim.lr_scheduler import LambdaLR

from ...config_errors import check_number, reported_config_errors
from ...image_frame import CAMERA, MIRROR, ImageFrame
from .components import PREDICT2_2B_DIT, TINY_DIT, TINY_TEXT_TOKENS
from .latent_layout import NUM_LATENT_FRAMES

PRESETS = ("full", "tiny")
PROPRIO_FORMATS = ("state", "libero_released")
# lerobot-train's mixed precision is read from a policy's ``dtype``: bf16 and fp16 autocast, or none.
TRAINING_DTYPES = ("bfloat16", "float16", "float32")
RELEASED_PROPRIO_DIM = 9  # [gripper_qpos (2), eef_pos (3), eef_quat xyzw (4)]
WARMUP_START = 1e-6  # the original's f_start: the first step trains at 1e-6 of the peak rate


@LRSchedulerConfig.register_subclass("warmup_linear_decay")
@dataclass
class WarmupLinearDecaySchedulerConfig(LRSchedulerConfig):
    """Cosmos Policy's LIBERO schedule (the original's two-cycle ``LambdaLinearScheduler``):
    a first cycle with a linear warm-up from ``WARMUP_START`` of the peak over
    ``num_warmup_steps`` and a linear decay to ``final_lr_ratio`` at ``decay_end_step``; a
    second cycle at ``second_cycle_ratio`` of the peak, flat, from the step after it
    (None: stay at ``final_lr_ratio``)."""

    num_warmup_steps: int = 1000
    decay_end_step: int = 30000
    final_lr_ratio: float = 0.3
    second_cycle_ratio: float | None = 0.06

    def build(self, optimizer: Optimizer, num_training_steps: int) -> LambdaLR:
        return LambdaLR(optimizer, self.factor)

    def factor(self, step: int) -> float:
        """The learning rate at ``step`` over the peak."""
        if step > self.decay_end_step:
            return self.final_lr_ratio if self.second_cycle_ratio is None else self.second_cycle_ratio
        if step < self.num_warmup_steps:
            return WARMUP_START + (1.0 - WARMUP_START) * step / self.num_warmup_steps
        span = max(1, self.decay_end_step - self.num_warmup_steps)
        return self.final_lr_ratio + (1.0 - self.final_lr_ratio) * (self.decay_end_step - step) / span


@PreTrainedConfig.register_subclass("cosmos_policy")
@dataclass
class CosmosConfig(PreTrainedConfig):
    """Cosmos Policy: a Cosmos-Predict2 video DiT that denoises, beside the camera
    latents, latent frames holding the proprio, the action chunk, the future state
    and a value (see ``latent_layout``).

    Args:
        preset: ``full`` (Cosmos-Predict2 2B, Wan2.1 VAE and T5-11B from the Hub) or
            ``tiny`` (the same classes at small size, built offline from a fixed seed;
            224 px like ``full``, so both share one token layout).
        chunk_size: actions predicted per chunk (16), all executed (``n_action_steps``).
        image_size: side of the square images the VAE encodes (224: 14 x 14 tokens a view).
        wrist_camera, agentview_camera: the dataset keys of the two views (latent frames 2 and 3).
        dit_config: ``CosmosTransformer3DModel`` arguments; None takes the preset's.
        vae_id: Hub repository whose ``vae`` folder holds the Wan2.1 VAE (full preset).
        text_encoder_id: Hub repository of the T5 encoder (full preset, when no
            ``text_embeddings`` are given).
        text_embeddings: a safetensors file of precomputed instruction embeddings
            (tensor name = instruction, [text_max_tokens, 1024]); None encodes with T5.
        text_max_tokens: T5 tokens per instruction (512), zero-padded.
        proprio_format: ``state`` (``observation.state`` as the dataset has it) or
            ``libero_released`` (lerobot's 8-D LIBERO state turned into the 9-D
            [gripper_qpos, eef_pos, eef_quat] the released checkpoint was trained on).
        flip_images: mirror every image left-right first (the released checkpoint saw
            LIBERO's images turned 180 degrees from lerobot's, i.e. mirrored).
        jpeg_quality: JPEG-compress images at this quality at inference (the released
            evaluation uses 95); None leaves them.
        image_augmentation: train with the original's augmentation (``images.ImageAugmentation``),
            the same draw for every image of a sample: a random crop of ``crop_area`` of
            the image resized back (213 px of 224), a rotation of up to
            ``rotation_degrees`` and colour jitter; at inference the centre crop of
            ``crop_area`` resized back (212 px, as the original). GaussianWAM moves its
            targets with the crop and the rotation.
        value_gamma: discount of the value target: the return of the frame at t + chunk_size
            (clamped to the episode's last frame) for a reward of 1 at the episode's end,
            rescaled to [-1, 1], for a demonstration or a successful rollout; -1 throughout a
            failed rollout (``rollouts``: a dataset's ``episode.rollout`` and ``episode.success``).
        demonstration_sampling_prob, success_rollout_sampling_prob: the recipe's mix (0.5 and
            0.5: half demonstrations, half rollouts, half of those successes), met in
            expectation by weighting each kind's loss (the frames are sampled uniformly).
        rollout_world_model_prob: a rollout sample is a world-model sample (the action chunk
            clean, the future generated) with this probability, else a value sample
            (everything but the value clean); demonstrations generate action, future and value.
        loss_scale: factor of the weighted x0 loss (10, as the original).
        sigma_max, sigma_min: the sampler's Karras grid; ``num_inference_steps`` network
            evaluations (the last a clean denoise at ``sigma_min``).
        dtype: the precision lerobot-train trains in (it turns this field into accelerate's mixed
            precision): ``bfloat16`` (autocast; the weights, gradients and optimizer stay float32),
            ``float16`` or ``float32``; None takes ``bfloat16`` on CUDA, as the original trains,
            and ``float32`` elsewhere. lerobot-eval autocasts with ``use_amp`` instead.
        gradient_checkpointing: recompute each DiT block's activations in the backward pass
            instead of keeping them (diffusers' own checkpointing): the same gradients, far
            less memory a sample (``bench/memory_plan.py``), about one more forward of time.
        sampling_seed: seed of every chunk's initial noise, drawn as the original draws it
            (numpy's ``RandomState(seed).standard_normal``, anew for every chunk; 195 in its
            LIBERO evaluation), for each sample of a batch alike, as the original's calls of one
            environment at a time give: a deterministic policy. None draws from torch's
            global generator.
        scheduler_*: the learning-rate schedule (``WarmupLinearDecaySchedulerConfig``), the
            original's LIBERO one by default: 1k warm-up steps, linear decay to 0.3 at 30k,
            then 0.06 of ``optimizer_lr``.
    """

    preset: str = "full"
    n_obs_steps: int = 1
    chunk_size: int = 16
    n_action_steps: int = 16
    image_size: int = 224
    wrist_camera: str = "observation.images.image2"
    agentview_camera: str = "observation.images.image"
    dit_config: dict[str, Any] | None = None
    vae_id: str = "Wan-AI/Wan2.1-T2V-1.3B-Diffusers"
    text_encoder_id: str = "google-t5/t5-11b"
    text_embeddings: str | None = None
    text_max_tokens: int = 512
    proprio_format: str = "state"
    flip_images: bool = False
    jpeg_quality: int | None = None
    image_augmentation: bool = True
    crop_area: float = 0.9
    rotation_degrees: float = 5.0
    value_gamma: float = 0.99
    demonstration_sampling_prob: float = 0.5
    success_rollout_sampling_prob: float = 0.5
    rollout_world_model_prob: float = 0.5
    loss_scale: float = 10.0
    sigma_max: float = 80.0
    sigma_min: float = 4.0
    num_inference_steps: int = 5
    sampling_seed: int | None = 195
    dtype: str | None = None
    gradient_checkpointing: bool = False

    optimizer_lr: float = 1e-4
    optimizer_betas: tuple[float, float] = (0.9, 0.99)
    optimizer_weight_decay: float = 0.1
    optimizer_grad_clip_norm: float = 1.0
    scheduler_warmup_steps: int = 1000
    scheduler_decay_end_step: int = 30000
    scheduler_final_lr_ratio: float = 0.3
    scheduler_second_cycle_ratio: float | None = 0.06

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,  # images stay in [0, 1]; the model maps them to [-1, 1]
            "STATE": NormalizationMode.MIN_MAX,  # proprio and actions in [-1, 1], as the original
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )

    def __post_init__(self) -> None:
        with reported_config_errors():
            super().__post_init__()
            if self.preset not in PRESETS:
                raise ValueError(f"unknown preset {self.preset!r}; expected one of {list(PRESETS)}")
            if self.proprio_format not in PROPRIO_FORMATS:
                raise ValueError(
                    f"unknown proprio_format {self.proprio_format!r}; expected one of {list(PROPRIO_FORMATS)}"
                )
            if self.dit_config is None:
                self.dit_config = dict(TINY_DIT if self.preset == "tiny" else PREDICT2_2B_DIT)
            if self.preset == "tiny":
                self.text_max_tokens = TINY_TEXT_TOKENS
            check_number("image_size", self.image_size, low=16, integer=True)
            if self.image_size % 16:
                raise ValueError(f"image_size must be a multiple of 16 (8x VAE, 2x2 patches), got {self.image_size}")
            self._check_numbers()
            if self.n_action_steps > self.chunk_size:
                raise ValueError(f"n_action_steps ({self.n_action_steps}) cannot exceed chunk_size ({self.chunk_size})")
            self.optimizer_betas = tuple(self.optimizer_betas)
            if self.dtype is None:
                self.dtype = default_training_dtype(self.device)
            if self.dtype not in TRAINING_DTYPES:
                raise ValueError(f"unknown dtype {self.dtype!r}; expected one of {list(TRAINING_DTYPES)}")

    def _check_numbers(self) -> None:
        for name in ("n_obs_steps", "chunk_size", "n_action_steps", "text_max_tokens", "num_inference_steps"):
            check_number(name, getattr(self, name), low=1, integer=True)
        check_number("crop_area", self.crop_area, low=0, high=1, low_open=True)
        check_number("rotation_degrees", self.rotation_degrees, low=0, high=180)
        check_number("value_gamma", self.value_gamma, low=0, high=1)
        for name in ("demonstration_sampling_prob", "success_rollout_sampling_prob", "rollout_world_model_prob"):
            check_number(name, getattr(self, name), low=0, high=1)
        check_number("loss_scale", self.loss_scale, low=0, low_open=True)
        check_number("sigma_min", self.sigma_min, low=0, low_open=True)
        check_number("sigma_max", self.sigma_max, low=self.sigma_min, low_open=True)
        if self.jpeg_quality is not None:
            check_number("jpeg_quality", self.jpeg_quality, low=1, high=100, integer=True)
        check_number("optimizer_lr", self.optimizer_lr, low=0, low_open=True)
        for beta in self.optimizer_betas:
            check_number("optimizer_betas", beta, low=0, high=1, high_open=True)
        check_number("optimizer_weight_decay", self.optimizer_weight_decay, low=0)
        check_number("optimizer_grad_clip_norm", self.optimizer_grad_clip_norm, low=0, low_open=True)
        check_number("scheduler_warmup_steps", self.scheduler_warmup_steps, low=0, integer=True)
        check_number("scheduler_decay_end_step", self.scheduler_decay_end_step, low=0, integer=True)
        check_number("scheduler_final_lr_ratio", self.scheduler_final_lr_ratio, low=0)
        if self.scheduler_second_cycle_ratio is not None:
            check_number("scheduler_second_cycle_ratio", self.scheduler_second_cycle_ratio, low=0)

    @property
    def input_flips(self) -> ImageFrame:
        """The flips that take the dataset's images to the images the network sees."""
        return MIRROR if self.flip_images else CAMERA

    @property
    def cameras(self) -> tuple[str, str]:
        """The two views in latent-frame order (wrist, then agentview)."""
        return (self.wrist_camera, self.agentview_camera)

    @property
    def latent_grid(self) -> tuple[int, int, int]:  # (frames, H/8, W/8)
        return NUM_LATENT_FRAMES, self.image_size // 8, self.image_size // 8

    @property
    def token_grid(self) -> tuple[int, int]:  # tokens per latent frame (rows, columns)
        patch = self.dit_config["patch_size"]
        return self.image_size // 8 // patch[1], self.image_size // 8 // patch[2]

    @property
    def action_dim(self) -> int:
        return int(self.output_features[ACTION].shape[0])

    @property
    def proprio_dim(self) -> int:
        return int(self.input_features[OBS_STATE].shape[0])

    @property
    def future_offset(self) -> int:
        """The future proprio and images are those of the frame after the chunk (t + chunk_size)."""
        return self.chunk_size

    @property
    def observation_delta_indices(self) -> list[int]:
        return [0, self.future_offset]

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> WarmupLinearDecaySchedulerConfig:
        return WarmupLinearDecaySchedulerConfig(
            num_warmup_steps=self.scheduler_warmup_steps,
            decay_end_step=self.scheduler_decay_end_step,
            final_lr_ratio=self.scheduler_final_lr_ratio,
            second_cycle_ratio=self.scheduler_second_cycle_ratio,
        )

    def validate_features(self) -> None:
        missing = [key for key in self.cameras if key not in self.input_features]
        if missing:
            raise ValueError(
                f"Cosmos Policy needs the cameras {list(self.cameras)} (wrist_camera, agentview_camera); "
                f"{missing} not among the inputs {sorted(self.input_features)}"
            )
        if OBS_STATE not in self.input_features:
            raise ValueError(f"Cosmos Policy needs {OBS_STATE!r} among its inputs")
        if ACTION not in self.output_features:
            raise ValueError(f"Cosmos Policy needs {ACTION!r} among its outputs")
        _, height, width = self.latent_grid
        frame_values = self.dit_config["out_channels"] * height * width
        if self.chunk_size * self.action_dim > frame_values:
            raise ValueError(
                f"an action chunk of {self.chunk_size} x {self.action_dim} does not fit in one latent frame ({frame_values} values)"
            )
        if self.proprio_format == "libero_released" and self.proprio_dim != RELEASED_PROPRIO_DIM:
            raise ValueError(
                f"proprio_format 'libero_released' gives a {RELEASED_PROPRIO_DIM}-D state; the input feature "
                f"{OBS_STATE!r} is {self.proprio_dim}-D"
            )

    def set_dataset_feature_metadata(self, dataset_features: dict[str, Any]) -> None:
        """With ``libero_released`` proprio, the policy sees the 9-D state the processor makes."""
        if self.proprio_format == "libero_released" and OBS_STATE in self.input_features:
            self.input_features[OBS_STATE] = PolicyFeature(type=FeatureType.STATE, shape=(RELEASED_PROPRIO_DIM,))


def default_training_dtype(device: str) -> str:
    """bfloat16 on CUDA (the original trains in bf16), float32 elsewhere (bf16 autocast runs on a
    CPU, but without the CPU's bf16 instructions it is slower than float32)."""
    return "bfloat16" if str(device).startswith("cuda") else "float32"
