"""Cosmos Policy as a LeRobot policy: training loss and action sampling on the
nine-latent-frame LIBERO sequence of ``latent_layout``."""

from __future__ import annotations

from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor

from . import latent_layout as L
from .components import (
    PrecomputedTextEmbeddings,
    WanLatentEncoder,
    build_transformer,
    pretrained_text_encoder,
    pretrained_vae,
    tiny_text_encoder,
    tiny_vae,
)
from .configuration_cosmos_policy import CosmosConfig
from .images import (
    AUGMENTATION_DRAWS,
    AugmentationDraws,
    ImageAugmentation,
    augment,
    centre_crop,
    draw_augmentation,
    jpeg_roundtrip,
    resize_square,
)
from .rollouts import SAMPLE_KIND_KEY, SAMPLE_WEIGHT_KEY, SUCCESS_ROLLOUT
from .rectified_flow import SigmaDistribution, karras_sigmas, loss_weight, multistep_sample, preconditioning


def embeddings_path(config: CosmosConfig) -> Path:
    """``text_embeddings`` as given, else inside the checkpoint the policy was loaded from
    (a converted release keeps its embeddings beside its weights)."""
    path = Path(config.text_embeddings)
    if path.is_absolute() or path.exists() or config.pretrained_path is None:
        return path
    checkpoint = Path(config.pretrained_path)
    if checkpoint.is_dir():
        return checkpoint / path
    from huggingface_hub import hf_hub_download  # a checkpoint loaded by Hub id

    return Path(hf_hub_download(repo_id=str(config.pretrained_path), filename=str(path)))


class FrozenComponents:
    """The VAE and text encoder: frozen, outside the policy's state dict (a checkpoint
    holds the DiT only), built at first use."""

    def __init__(self, config: CosmosConfig) -> None:
        tiny = config.preset == "tiny"
        self.vae = WanLatentEncoder(tiny_vae() if tiny else pretrained_vae(config.vae_id))
        if config.text_embeddings:
            self.text = PrecomputedTextEmbeddings(embeddings_path(config))
        elif tiny:
            self.text = tiny_text_encoder(config.dit_config["text_embed_dim"])
        else:
            self.text = pretrained_text_encoder(config.text_encoder_id, config.text_max_tokens)
        self.device: torch.device | None = None

    def to(self, device: torch.device) -> FrozenComponents:
        if device != self.device:  # moved once per device, not at every use
            self.vae.to(device)
            self.text.to(device)  # precomputed embeddings hold no parameters: nothing moves
            self.device = device
        return self


class CosmosPolicy(PreTrainedPolicy):
    """Cosmos Policy (Kim et al. 2026): ``self.transformer`` is diffusers'
    ``CosmosTransformer3DModel``; ``select_action`` samples a chunk of actions
    (with the future state and value beside it) and executes it open loop."""

    config_class = CosmosConfig
    name = "cosmos_policy"

    def __init__(self, config: CosmosConfig, dataset_stats: dict[str, dict[str, Tensor]] | None = None, **kwargs: Any):
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.transformer = build_transformer(config.dit_config)
        if config.gradient_checkpointing:
            self.transformer.enable_gradient_checkpointing()
        self._frozen: FrozenComponents | None = None
        self.augmentation = ImageAugmentation(crop_area=config.crop_area, rotation_degrees=config.rotation_degrees)
        self.sigma_distribution = SigmaDistribution()
        self.reset()

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *args: Any, **kwargs: Any):
        policy = super().from_pretrained(pretrained_name_or_path, *args, **kwargs)
        if policy.config.pretrained_path is None:  # lerobot sets it from --policy.path; a direct call does not
            policy.config.pretrained_path = pretrained_name_or_path
        return policy

    # Components.

    @property
    def device(self) -> torch.device:
        return next(self.transformer.parameters()).device

    @property
    def frozen(self) -> FrozenComponents:
        if self._frozen is None:
            self._frozen = FrozenComponents(self.config)
        return self._frozen.to(self.device)

    def get_optim_params(self):
        return [p for p in self.transformer.parameters() if p.requires_grad]

    def reset(self) -> None:
        self._action_queue: deque[Tensor] = deque([], maxlen=self.config.n_action_steps)

    # Inputs.

    def with_augmentation_draws(self, batch: dict[str, Any]) -> dict[str, Any]:
        """The training batch with its augmentation's random draws (``AUGMENTATION_DRAWS``),
        drawn now unless the batch has them; unchanged when the policy does not augment."""
        if not (self.config.image_augmentation and self.training) or AUGMENTATION_DRAWS in batch:
            return batch
        return {
            **batch,
            AUGMENTATION_DRAWS: draw_augmentation(len(batch[ACTION]), self.config.image_size, self.augmentation),
        }

    def camera_images(self, batch: dict[str, Any], step: int | None, training: bool) -> dict[int, Tensor]:
        """Latent frame -> its image [B, 3, S, S] in [-1, 1]: the current views (and, with
        ``step`` = 1 in training, the future ones), prepared as the original prepares them;
        in training, augmented by the batch's ``AUGMENTATION_DRAWS``."""
        frames = {L.WRIST: (self.config.wrist_camera, 0), L.AGENTVIEW: (self.config.agentview_camera, 0)}
        if step is not None:
            frames.update(
                {
                    L.FUTURE_WRIST: (self.config.wrist_camera, step),
                    L.FUTURE_AGENTVIEW: (self.config.agentview_camera, step),
                }
            )
        images = []
        for key, index in frames.values():
            image = batch[key]
            image = image[:, index] if image.ndim == 5 else image  # [B, T, 3, H, W] in training
            images.append(image)
        stacked = torch.stack(images, dim=1).float()  # [B, K, 3, H, W]
        batch_size, count = stacked.shape[:2]
        flat = self.config.input_flips.apply(stacked.flatten(0, 1))  # [BK, 3, H, W]
        if self.config.jpeg_quality is not None and not training:
            flat = jpeg_roundtrip(flat, self.config.jpeg_quality)
        flat = resize_square(flat, self.config.image_size)
        if self.config.image_augmentation and training:
            draws: AugmentationDraws = batch[AUGMENTATION_DRAWS]
            flat = augment(flat.unflatten(0, (batch_size, count)), draws, self.augmentation).flatten(0, 1)
        elif self.config.image_augmentation:
            flat = centre_crop(flat, self.config.crop_area)
        prepared = (flat * 2.0 - 1.0).unflatten(0, (batch_size, count))
        return {frame: prepared[:, i] for i, frame in enumerate(frames)}

    def text_embeddings(self, batch: dict[str, Any], batch_size: int) -> Tensor:  # [B, tokens, D]
        task = batch.get("task")
        if task is None:
            raise KeyError("Cosmos Policy needs the instruction: a 'task' string per sample")
        tasks = [task] * batch_size if isinstance(task, str) else list(task)
        return self.frozen.text(tasks).to(self.device)

    def proprio(self, batch: dict[str, Tensor], index: int) -> Tensor:  # [B, D], normalised
        state = batch[OBS_STATE]
        return (state[:, index] if state.ndim == 3 else state).float()

    # The denoiser.

    def denoise(
        self,
        x_sigma: Tensor,  # [B, 16, T, H, W]
        sigma: Tensor,  # [B, T], 0 on the clean conditioning frames
        text: Tensor,  # [B, tokens, D]
    ) -> Tensor:  # x0_hat [B, 16, T, H, W]
        """The rectified-flow x0 denoiser; frames at sigma 0 come out as they went in."""
        batch, _, frames, height, width = x_sigma.shape
        pre = preconditioning(sigma)
        dtype = next(self.transformer.parameters()).dtype

        def per_frame(c: Tensor) -> Tensor:
            return c[:, None, :, None, None].to(x_sigma)

        condition_mask = (sigma == 0).to(dtype)[:, None, :, None, None].expand(batch, 1, frames, height, width)
        padding_mask = torch.zeros(1, 1, height, width, device=x_sigma.device, dtype=dtype)
        output = self.transformer(
            hidden_states=(per_frame(pre.c_in) * x_sigma).to(dtype),
            timestep=per_frame(pre.c_noise).to(dtype),
            encoder_hidden_states=text.to(device=x_sigma.device, dtype=dtype),
            fps=None,  # any fps turns on RoPE fps scaling, which Cosmos Policy does not use
            condition_mask=condition_mask,
            padding_mask=padding_mask,
            return_dict=False,
        )[0]
        return per_frame(pre.c_skip) * x_sigma + per_frame(pre.c_out) * output.to(x_sigma.dtype)

    def clean_frames(self, batch: dict[str, Any], batch_size: int) -> Tensor:  # [B, T] bool
        """The frames each training sample keeps clean: the conditioning frames for a
        demonstration; for a rollout also the action chunk (a world-model sample) or every
        frame but the value (a value sample), drawn with ``rollout_world_model_prob``."""
        clean = torch.zeros(batch_size, L.NUM_LATENT_FRAMES, dtype=torch.bool)
        clean[:, : L.NUM_CONDITION_FRAMES] = True
        kinds = batch.get(SAMPLE_KIND_KEY)
        if kinds is None or not bool((kinds.cpu() >= SUCCESS_ROLLOUT).any()):
            return clean  # no draw: a demonstration-only run keeps its random stream
        rollout = kinds.cpu() >= SUCCESS_ROLLOUT  # a successful or a failed rollout
        world_model = rollout & (torch.rand(batch_size) < self.config.rollout_world_model_prob)
        clean[world_model, L.ACTION] = True
        clean[rollout & ~world_model, : L.VALUE] = True
        return clean

    def condition_sigma(self, sigma: Tensor, clean: Tensor) -> Tensor:  # [B], [B, T] bool -> [B, T]
        return torch.where(clean.to(sigma.device), 0.0, sigma[:, None].expand(clean.shape))

    # Training.

    def clean_latents(self, batch: dict[str, Any]) -> Tensor:  # [B, 16, 9, H/8, W/8]
        """The training sequence: camera latents of now and of t + chunk_size, with the
        proprio of both, the action chunk and the value written into their frames."""
        if L.VALUE_KEY not in batch:
            raise KeyError(
                f"training batch has no {L.VALUE_KEY!r}: Cosmos Policy's preprocessor adds it with its cosmos_value "
                "step, made from the dataset's episodes (train through lerobot-train or make_pre_post_processors "
                "with the dataset's metadata on the config)"
            )
        images = self.camera_images(self.with_augmentation_draws(batch), step=1, training=self.training)
        latents = self.frozen.vae(L.pixel_video(images))
        actions = batch[ACTION].float()
        batch_size = actions.shape[0]
        latents = L.inject_vector(latents, L.PROPRIO, self.proprio(batch, 0))
        latents = L.inject_vector(latents, L.ACTION, actions.reshape(batch_size, -1))
        latents = L.inject_vector(latents, L.FUTURE_PROPRIO, self.proprio(batch, 1))
        value = batch[L.VALUE_KEY].float().reshape(batch_size, 1)
        return L.inject_vector(latents, L.VALUE, value)

    def forward(self, batch: dict[str, Any]) -> tuple[Tensor, dict[str, float]]:
        x0 = self.clean_latents(batch)
        batch_size = x0.shape[0]
        text = self.text_embeddings(batch, batch_size)
        sigma = self.sigma_distribution.sample(batch_size).to(x0.device)
        per_frame_sigma = self.condition_sigma(sigma, self.clean_frames(batch, batch_size))
        x_sigma = x0 + per_frame_sigma[:, None, :, None, None] * torch.randn_like(x0)
        x0_hat = self.denoise(x_sigma, per_frame_sigma, text)
        frame_error = ((x0_hat - x0) ** 2).mean(dim=(1, 3, 4))  # [B, T], exactly 0 on the conditioning frames
        # The mean over all frames, conditioning ones included, as the original takes it;
        # each sample weighted for the recipe's mix of demonstrations and rollouts.
        weight = batch.get(SAMPLE_WEIGHT_KEY)
        weight = torch.ones(batch_size, device=x0.device) if weight is None else weight.to(x0.device).float()
        loss = self.config.loss_scale * (weight * loss_weight(sigma) * frame_error.mean(dim=1)).mean()
        metrics = {
            "loss_action": float(frame_error[:, L.ACTION].mean().detach()),
            "loss_future_proprio": float(frame_error[:, L.FUTURE_PROPRIO].mean().detach()),
            "loss_future_image": float(frame_error[:, [L.FUTURE_WRIST, L.FUTURE_AGENTVIEW]].mean().detach()),
            "loss_value": float(frame_error[:, L.VALUE].mean().detach()),
        }
        return loss, metrics

    # Inference.

    def condition_latents(self, batch: dict[str, Any]) -> Tensor:  # [B, 16, 4, H/8, W/8]
        """The clean conditioning frames (blank, proprio, wrist, agentview). The VAE is
        causal, so encoding only their 13 pixel frames gives the same latents."""
        images = self.camera_images(batch, step=None, training=False)
        latents = self.frozen.vae(L.pixel_video(images, latent_frames=L.NUM_CONDITION_FRAMES))
        return L.inject_vector(latents, L.PROPRIO, self.proprio(batch, 0))

    @torch.no_grad()
    def sample_sequence(self, batch: dict[str, Any]) -> Tensor:  # x0 [B, 16, 9, H/8, W/8]
        condition = self.condition_latents(batch)
        batch_size, channels, _, height, width = condition.shape
        text = self.text_embeddings(batch, batch_size)
        shape = (batch_size, channels, L.NUM_LATENT_FRAMES, height, width)
        if self.config.sampling_seed is None:
            noise = torch.randn(shape, dtype=torch.float64)
        else:  # the original's draw (one environment a call), for the same noise on any device and in any batch
            one = np.random.RandomState(self.config.sampling_seed).standard_normal(shape[1:])
            noise = torch.from_numpy(one).expand(shape)
        noise = noise.to(device=condition.device, dtype=torch.float64)  # the solver runs in float64, as the original
        condition = condition.double()
        conditioned = L.NUM_CONDITION_FRAMES

        def denoise(x: Tensor, sigma: Tensor) -> Tensor:
            x = torch.cat([condition, x[:, :, conditioned:]], dim=2)
            sigma = sigma.clone()
            sigma[:, :conditioned] = 0.0
            return self.denoise(x, sigma, text)

        sigmas = karras_sigmas(self.config.sigma_max, self.config.sigma_min, self.config.num_inference_steps)
        return multistep_sample(denoise, noise, sigmas)

    @torch.no_grad()
    def predict_outputs(self, batch: dict[str, Any]) -> dict[str, Tensor]:
        """The sampled action chunk [B, chunk, A] and future proprio [B, D] (normalised: the
        postprocessor unnormalises the actions) and the value [B] in [0, 1]."""
        self.eval()
        x0 = self.sample_sequence(batch).float()
        chunk, action_dim = self.config.chunk_size, self.config.action_dim
        return {
            ACTION: L.read_vector(x0, L.ACTION, chunk * action_dim).reshape(-1, chunk, action_dim),
            "future_proprio": L.read_vector(x0, L.FUTURE_PROPRIO, self.config.proprio_dim),
            "value": ((L.read_vector(x0, L.VALUE, 1)[:, 0] + 1.0) / 2.0).clamp(0.0, 1.0),
        }

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Any], **_: Any) -> Tensor:
        return self.predict_outputs(batch)[ACTION]

    @torch.no_grad()
    def select_action(self, batch: dict[str, Any], **kwargs: Any) -> Tensor:
        self.eval()
        if not self._action_queue:
            actions = self.predict_action_chunk(batch, **kwargs)[:, : self.config.n_action_steps]
            self._action_queue.extend(actions.transpose(0, 1))
        return self._action_queue.popleft()
