"""Open-loop action error: a policy's action chunks on recorded frames against the
actions that were recorded after them.

With a dataset recorded by the scripted controller, which acts on the simulator
state, the recorded actions stay the right ones when the scene is perturbed
(``lerobot-gaussianwam-record --perturbation=...``): the error of a chunk on a
perturbed recording against the same policy's error on the clean recording of the
same episodes says how much the perturbation moves the policy's actions, without
the compounding of a closed-loop rollout.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

OBSERVATION_PREFIX = "observation."
IMAGE_PREFIX = "observation.images."
# What the policy sees at each frame: the frame's own images, those of the same step of
# another episode (what it would do with the right state and task but the wrong scene), or
# black images. The error's growth from the first to the others is its reliance on vision.
IMAGE_SOURCES = ("recorded", "other_episode", "blank")


def chunk_error(
    predicted: Tensor,  # [T, A]
    truth: Tensor,  # [T', A], T' <= T: the recorded actions left in the episode
) -> float:
    """Mean absolute error over the steps both have and every action dimension."""
    if predicted.ndim != 2 or truth.ndim != 2 or predicted.shape[1] != truth.shape[1]:
        raise ValueError(
            f"predicted [T, A] and truth [T', A] must share A, got {list(predicted.shape)} and {list(truth.shape)}"
        )
    steps = min(len(predicted), len(truth))
    if steps == 0:
        raise ValueError("no recorded action to compare the chunk with")
    return float((predicted[:steps].float() - truth[:steps].float()).abs().mean())


@dataclass(frozen=True)
class ChunkError:
    episode: int
    frame: int  # frame_index inside the episode
    error: float


def episode_bounds(dataset) -> list[tuple[int, int]]:
    """(first, stop) global frame indices of every episode of a LeRobotDataset."""
    episodes = dataset.meta.episodes
    return list(zip(episodes["dataset_from_index"], episodes["dataset_to_index"], strict=True))


def observation_batch(item: dict) -> dict:
    """One dataset frame as lerobot-eval hands an observation to the policy's preprocessor:
    the observation keys with a batch dimension, and the task."""
    batch = {key: value[None] for key, value in item.items() if key.startswith(OBSERVATION_PREFIX)}
    batch["task"] = [item["task"]]
    return batch


def donor_frame(bounds: list[tuple[int, int]], episode: int, step: int) -> int:
    """The frame whose images stand in for step ``step`` of ``episode``: the same step of the
    next episode (the last one's donor is the first), or that episode's last frame when it is
    shorter. ``bounds`` are ``episode_bounds``."""
    if len(bounds) < 2:
        raise ValueError("showing a frame the images of another episode needs a dataset of at least two episodes")
    first, stop = bounds[(episode + 1) % len(bounds)]
    return first + min(step, stop - first - 1)


@dataclass(frozen=True)
class Episode:
    task: str
    states: Tensor  # [T, S] observation.state
    actions: Tensor  # [T, A] the recorded actions


def episodes_of(dataset) -> list[Episode]:
    """Every episode of a LeRobotDataset: its task, states and actions."""
    states = torch.stack(list(dataset.hf_dataset["observation.state"]))  # [frames, S]
    actions = torch.stack(list(dataset.hf_dataset["action"]))  # [frames, A]
    tasks = [episode_tasks[0] for episode_tasks in dataset.meta.episodes["tasks"]]
    return [
        Episode(task, states[first:stop], actions[first:stop])
        for task, (first, stop) in zip(tasks, episode_bounds(dataset), strict=True)
    ]


def _check_chunks(horizon: int, frame_stride: int) -> None:
    if horizon < 1 or frame_stride < 1:
        raise ValueError(f"horizon and frame_stride must be >= 1, got {horizon} and {frame_stride}")


def same_task(train: list[Episode], episode: Episode) -> list[Episode]:
    """The training episodes of ``episode``'s task, which the baselines below look up."""
    if not (candidates := [other for other in train if other.task == episode.task]):
        raise ValueError(f"no training episode of the held-out task {episode.task!r} to look up")
    return candidates


def state_nearest_errors(
    train: list[Episode], heldout: list[Episode], horizon: int, frame_stride: int = 8
) -> list[ChunkError]:
    """The chunk errors, at the frames ``open_loop_errors`` scores, of a predictor that sees what
    a policy sees but the images: at each held-out frame it finds the training frame of the same
    task whose state is nearest (each state dimension in units of its spread over the training
    frames) and plays the ``horizon`` actions recorded from there (fewer where its episode ends).
    A policy above it has not learnt what the state and task alone tell."""
    _check_chunks(horizon, frame_stride)
    scale = torch.cat([episode.states for episode in train]).float().std(0).clamp_min(1e-6)  # [S]
    errors = []
    for number, episode in enumerate(heldout):
        candidates = same_task(train, episode)
        pool = torch.cat([other.states for other in candidates]).float() / scale  # [N, S]
        where = [(other, frame) for other in candidates for frame in range(len(other.states))]
        for step in range(0, len(episode.actions), frame_stride):
            distances = (pool - episode.states[step].float() / scale).norm(dim=1)  # [N]
            nearest, frame = where[int(distances.argmin())]
            chunk = nearest.actions[frame : frame + horizon]
            errors.append(ChunkError(number, step, chunk_error(chunk, episode.actions[step:])))
    return errors


def same_step_errors(
    train: list[Episode], heldout: list[Episode], horizon: int, frame_stride: int = 8
) -> list[ChunkError]:
    """The chunk errors, at the frames ``open_loop_errors`` scores, of playing the ``horizon``
    actions recorded from the same step of each training episode of the task (its last frame
    where it is shorter), averaged over those episodes: how far apart one task's demonstrations
    lie at one step. A policy that plays its task's motion step by step, blind to what differs
    between scenes, errs about this much, and seeing the scene can take off about this at most."""
    _check_chunks(horizon, frame_stride)
    errors = []
    for number, episode in enumerate(heldout):
        candidates = same_task(train, episode)
        for step in range(0, len(episode.actions), frame_stride):
            truth = episode.actions[step:]
            each = [chunk_error(_chunk_from(other, step, horizon), truth) for other in candidates]
            errors.append(ChunkError(number, step, sum(each) / len(each)))
    return errors


def _chunk_from(episode: Episode, step: int, horizon: int) -> Tensor:  # [<= horizon, A]
    start = min(step, len(episode.actions) - 1)
    return episode.actions[start : start + horizon]


def with_images(item: dict, donor: dict | None) -> dict:
    """``item`` with each of its images (``observation.images.*``) replaced by the donor frame's,
    or by a black image of its shape without a donor; its state, task and actions stay."""
    replaced = {
        key: torch.zeros_like(value) if donor is None else donor[key]
        for key, value in item.items()
        if key.startswith(IMAGE_PREFIX)
    }
    return {**item, **replaced}


@torch.no_grad()
def open_loop_errors(
    policy,
    preprocessor,
    postprocessor,
    dataset,
    frame_stride: int = 8,
    seed: int = 0,
    images: str = "recorded",
    episodes: int | None = None,
) -> list[ChunkError]:
    """The chunk error at every ``frame_stride``-th frame of every episode of ``dataset``, or of
    its first ``episodes`` (frames without their own image features are not read), the policy
    seeing the images ``images`` names (``IMAGE_SOURCES``). The sampling noise is seeded once
    per call, so two recordings of the same episodes, or two image sources, meet the same noise."""
    if frame_stride < 1:
        raise ValueError(f"frame_stride must be >= 1, got {frame_stride}")
    if images not in IMAGE_SOURCES:
        raise ValueError(f"images={images!r} is not one of {list(IMAGE_SOURCES)}")
    actions = torch.stack(list(dataset.hf_dataset["action"]))  # [frames, A]
    bounds = episode_bounds(dataset)
    torch.manual_seed(seed)
    policy.eval()
    errors = []
    for episode, (first, stop) in enumerate(bounds[:episodes]):
        for index in range(first, stop, frame_stride):
            item = dataset[index]
            if images != "recorded":
                donor = dataset[donor_frame(bounds, episode, index - first)] if images == "other_episode" else None
                item = with_images(item, donor)
            batch = preprocessor(observation_batch(item))
            chunk = postprocessor(policy.predict_action_chunk(batch))[0]  # [T, A]
            errors.append(ChunkError(episode, index - first, chunk_error(chunk.cpu(), actions[index:stop])))
    return errors
