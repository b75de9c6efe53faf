"""The one place this package turns env factories into a gymnasium vector env."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import gymnasium as gym


def vector_env(factories: Sequence[Callable[[], gym.Env]], use_async_envs: bool = False) -> gym.vector.VectorEnv:
    """A vector env over ``factories``, with lerobot-eval's conventions: autoreset on the
    step after an episode ends (lerobot's rollout masks that step), and worker processes
    started by forkserver, as lerobot's own async envs are (a forked simulator and GL state
    is not safe to share). A single factory runs in-process: a worker would only add its
    start-up."""
    if use_async_envs and len(factories) > 1:
        return gym.vector.AsyncVectorEnv(
            list(factories), context="forkserver", autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP
        )
    return gym.vector.SyncVectorEnv(list(factories), autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP)
