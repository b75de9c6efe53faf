"""Processors of Cosmos Policy: lerobot's default steps (images untouched, proprio and
actions min-max scaled to [-1, 1]), plus

- ``cosmos_value``: the value target of each training frame, from its episode's end
  (-1 throughout a failed rollout), with the frame's kind and loss weight (``rollouts``);
- ``cosmos_libero_proprio``: lerobot's 8-D LIBERO state -> the 9-D proprio the
  released checkpoint was trained on (``proprio_format="libero_released"``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from lerobot.configs import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    ObservationProcessorStep,
    ProcessorStep,
    ProcessorStepRegistry,
    TransitionKey,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)
from lerobot.utils.constants import OBS_STATE
from torch import Tensor

from ...lerobot_internals import runtime_dataset_meta
from .configuration_cosmos_policy import RELEASED_PROPRIO_DIM, CosmosConfig
from .latent_layout import VALUE_KEY
from .rollouts import (
    FAILED,
    KINDS,
    SAMPLE_KIND_KEY,
    SAMPLE_WEIGHT_KEY,
    UNKNOWN,
    episode_kinds,
    kind_frames,
    kind_weights,
)


def value_targets(
    index: Tensor,  # [B] global frame index
    episode_index: Tensor,  # [B]
    episode_ends: Tensor,  # [E] one past each episode's last global frame index
    offset: int,
    gamma: float,
) -> Tensor:  # [B] in [-1, 1]
    """The return at frame min(t + offset, last) of a reward of 1 on the episode's last
    frame, gamma ** (frames left), rescaled from [0, 1] to [-1, 1]."""
    last = episode_ends.to(index.device)[episode_index.long()] - 1
    if bool((index > last).any()):
        raise ValueError(
            "a frame index lies past its episode's end: the cosmos_value step was made for another dataset"
        )
    frames_left = last - torch.minimum(index.long() + offset, last)
    return 2.0 * torch.pow(torch.tensor(gamma, dtype=torch.float64), frames_left.double()).float() - 1.0


@ProcessorStepRegistry.register(name="cosmos_value")
@dataclass
class CosmosValueStep(ProcessorStep):
    """Adds ``value_target``, ``sample_kind`` and ``sample_weight`` to a training transition
    that has ``index`` and ``episode_index`` (an environment observation passes through).
    The episode ends and kinds and the kinds' weights are its state, saved with the
    preprocessor, so a resumed run needs no dataset meta."""

    offset: int = 16
    gamma: float = 0.99
    episode_ends: Tensor = field(default_factory=lambda: torch.zeros(0, dtype=torch.long))
    episode_kinds: Tensor = field(default_factory=lambda: torch.zeros(0, dtype=torch.long))  # [E], one of KINDS
    kind_weights: Tensor = field(default_factory=lambda: torch.ones(len(KINDS)))  # [4], one per kind

    def __call__(self, transition):
        data = transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}
        if "index" not in data or "episode_index" not in data or VALUE_KEY in data:
            return transition
        if len(self.episode_ends) == 0:
            raise ValueError("the cosmos_value step knows no episodes: make the processors with the dataset's metadata")
        index = torch.as_tensor(data["index"]).reshape(-1)
        episode = torch.as_tensor(data["episode_index"]).reshape(-1).long()
        value = value_targets(index, episode, self.episode_ends, self.offset, self.gamma)
        kinds = self.episode_kinds.to(episode.device)[episode] if len(self.episode_kinds) else torch.zeros_like(episode)
        if bool((kinds == UNKNOWN).any()):
            raise ValueError(
                f"episodes {sorted(set(episode[kinds == UNKNOWN].tolist()))} were not in the dataset's data "
                "files when the processors were made: their rollout and success flags are unknown"
            )
        failed = (kinds[:, None] == torch.tensor(FAILED, device=kinds.device)).any(-1)
        value = torch.where(failed, -1.0, value)  # a failure's reward is 0: its return is 0 throughout
        transition = dict(transition)
        transition[TransitionKey.COMPLEMENTARY_DATA] = {
            **data,
            VALUE_KEY: value,
            SAMPLE_KIND_KEY: kinds,
            SAMPLE_WEIGHT_KEY: self.kind_weights.to(value.device)[kinds],
        }
        return transition

    def get_config(self) -> dict[str, Any]:
        return {"offset": self.offset, "gamma": self.gamma}

    def state_dict(self) -> dict[str, Tensor]:
        return {
            "episode_ends": self.episode_ends,
            "episode_kinds": self.episode_kinds,
            "kind_weights": self.kind_weights,
        }

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        self.episode_ends = state["episode_ends"].long()
        # A preprocessor saved before the kinds existed trained on demonstrations only.
        self.episode_kinds = state.get("episode_kinds", torch.zeros(len(self.episode_ends), dtype=torch.long)).long()
        self.kind_weights = state.get("kind_weights", torch.ones(len(KINDS))).float()

    def transform_features(self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]):
        return features


def episode_ends(dataset_meta) -> Tensor:  # [E]: one past the last global frame of each episode
    episodes = dataset_meta.episodes
    order = torch.as_tensor(list(episodes["episode_index"]))
    ends = torch.zeros(int(order.max()) + 1, dtype=torch.long)
    ends[order] = torch.as_tensor(list(episodes["dataset_to_index"]), dtype=torch.long)
    return ends


def axis_angle_to_quaternion(axis_angle: Tensor) -> Tensor:  # [..., 3] -> [..., 4] (x, y, z, w)
    """The inverse of robosuite's ``quat2axisangle`` (which lerobot's LIBERO state uses):
    angle 2 acos(w) in [0, 2 pi], so w = cos(angle / 2) and xyz = axis sin(angle / 2)
    give back the quaternion it started from, sign included."""
    angle = axis_angle.norm(dim=-1, keepdim=True)
    axis = axis_angle / angle.clamp(min=1e-12)
    xyz = torch.where(angle > 1e-12, axis * torch.sin(angle / 2), torch.zeros_like(axis_angle))
    return torch.cat([xyz, torch.cos(angle / 2)], dim=-1)


def libero_released_proprio(state: Tensor) -> Tensor:  # [..., 8] -> [..., 9]
    """lerobot's LIBERO state [eef_pos (3), axis-angle (3), gripper_qpos (2)] ->
    [gripper_qpos (2), eef_pos (3), eef_quat xyzw (4)], the released checkpoint's proprio."""
    if state.shape[-1] != 8:
        raise ValueError(f"lerobot's LIBERO state is 8-D (eef_pos, axis-angle, gripper_qpos), got {state.shape[-1]}-D")
    return torch.cat([state[..., 6:8], state[..., 0:3], axis_angle_to_quaternion(state[..., 3:6])], dim=-1)


@ProcessorStepRegistry.register(name="cosmos_libero_proprio")
@dataclass
class LiberoReleasedProprioStep(ObservationProcessorStep):
    """``observation.state`` 8-D (lerobot's LIBERO) -> 9-D (the released Cosmos Policy's)."""

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        if OBS_STATE not in observation or observation[OBS_STATE].shape[-1] == RELEASED_PROPRIO_DIM:
            return observation
        return {**observation, OBS_STATE: libero_released_proprio(observation[OBS_STATE].float())}

    def transform_features(self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]):
        observation = dict(features.get(PipelineFeatureType.OBSERVATION, {}))
        if OBS_STATE in observation:
            observation[OBS_STATE] = PolicyFeature(type=FeatureType.STATE, shape=(RELEASED_PROPRIO_DIM,))
        return {**features, PipelineFeatureType.OBSERVATION: observation}


def make_cosmos_policy_pre_post_processors(
    config: CosmosConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
    dataset_meta=None,
):
    """``dataset_meta``: lerobot's dataset metadata when its factory passes it, else the
    dataset ``make_policy`` was given; the value step reads its episodes."""
    steps = make_default_policy_processor_steps(config, dict(dataset_stats or {}))
    input_steps = [steps.rename_observations, steps.add_batch_dim]
    if config.proprio_format == "libero_released":
        input_steps.append(LiberoReleasedProprioStep())
    value_step = CosmosValueStep(offset=config.future_offset, gamma=config.value_gamma)
    dataset_meta = runtime_dataset_meta(config, dataset_meta)
    if dataset_meta is not None:
        value_step.episode_ends = episode_ends(dataset_meta)
        value_step.episode_kinds = episode_kinds(dataset_meta)
        value_step.kind_weights = kind_weights(
            kind_frames(dataset_meta, value_step.episode_kinds),
            config.demonstration_sampling_prob,
            config.success_rollout_sampling_prob,
        )
    input_steps += [value_step, steps.to_device, steps.normalize]
    return make_policy_processor_pipelines(input_steps=input_steps, output_steps=[steps.unnormalize, steps.to_cpu])
