import gymnasium as gym
import numpy as np

from lerobot_gaussianwam.envs.vector import vector_env


def counting_env():
    """A 2-step episode whose observation is the step count: shows when the vector env resets."""

    class Counting(gym.Env):
        observation_space = gym.spaces.Box(0, 10, (1,), dtype=np.float32)
        action_space = gym.spaces.Discrete(2)

        def reset(self, *, seed=None, options=None):
            self.t = 0
            return np.zeros(1, np.float32), {}

        def step(self, action):
            self.t += 1
            return np.full(1, self.t, np.float32), 0.0, self.t == 2, False, {}

    return Counting()


def test_vector_env_resets_on_the_step_after_an_episode_ends():
    envs = vector_env([counting_env, counting_env])
    assert isinstance(envs, gym.vector.SyncVectorEnv)
    envs.reset(seed=0)
    observations = [envs.step(np.zeros(2, np.int64))[0][:, 0].tolist() for _ in range(4)]
    # step 2 ends the episode; step 3 is the reset (observation 0), step 4 the new episode's first
    assert observations == [[1, 1], [2, 2], [0, 0], [1, 1]]
    envs.close()


def test_one_factory_stays_in_process_even_when_async_is_asked():
    envs = vector_env([counting_env], use_async_envs=True)
    assert isinstance(envs, gym.vector.SyncVectorEnv)
    assert envs.num_envs == 1
    envs.close()
