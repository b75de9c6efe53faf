"""The reset protocol every perturbation wrapper shares, and the clean scene it restores.

A wrapper's perturbation of an episode is drawn from ``(seed, episode number)`` and
applied anew after every reset: LIBERO's hard reset rebuilds the MuJoCo model, and a
soft reset keeps the previous episode's changes, so each wrapper first restores the
clean values it saved, then applies the new ones. The wrappers run LIBERO's settle
steps themselves (the inner env is reset with none), so that state perturbations are
in place before the scene settles; at level 0 the simulator calls are the clean env's.
"""

from __future__ import annotations

import hashlib
import tempfile
import weakref
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np

from ...files import atomic_write_bytes
from ...lerobot_internals import (
    build_libero_env,
    format_libero_observation,
    libero_init_state_id,
    libero_init_states,
    libero_render_env,
    libero_scene_file,
    libero_task_env,
    set_libero_init_state_id,
    set_libero_init_states,
    set_libero_scene_file,
)
from ..robosuite_internals import fresh_observations, mujoco_data, mujoco_model
from ..distractors import Distractor, JointLayout, carry_init_states, footprint_radii, with_distractors

MAX_LEVEL = 5
AGENTVIEW = "agentview"
AGENTVIEW_KEY = "image"  # lerobot's name for the agentview image in observation["pixels"]
NOISE_KINDS = ("motion_blur", "gaussian", "zoom", "fog", "glass_blur")


def dummy_action() -> np.ndarray:
    return np.array([0.0] * 6 + [-1.0])


@dataclass
class SharedScene:
    """What the perturbation wrappers around one LIBERO env share, so that any of them (or a
    later one) restores what another changed: the model's clean values and the model they
    are of, the clean scene, and a folder for the edited BDDL files."""

    clean_values: dict = field(default_factory=dict)  # (model field, index) -> clean value
    model: object | None = None
    clean_scene: CleanScene | None = None
    scratch: tempfile.TemporaryDirectory | None = None


# Kept beside lerobot's env objects rather than on them: each env's entry goes with the env.
_SHARED_SCENES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def shared_scene(libero_env) -> SharedScene:
    """The ``SharedScene`` of lerobot's LiberoEnv ``libero_env``."""
    return _SHARED_SCENES.setdefault(libero_env, SharedScene())


@dataclass
class CleanScene:
    """What a LIBERO env was built from, kept to carry states over and to build it again."""

    bddl_file: str
    init_states: np.ndarray | None  # [n, 1 + nq + nv]
    joints: JointLayout
    problem: dict  # the parsed BDDL file
    radii: dict[str, float]  # footprint radius of each object and fixture, m

    @classmethod
    def of(cls, libero) -> CleanScene:
        from libero.libero.envs.bddl_utils import robosuite_parse_problem

        sim, bddl_file = libero_task_env(libero).sim, libero_scene_file(libero)
        return cls(
            bddl_file,
            libero_init_states(libero),
            JointLayout.of(mujoco_model(sim)),
            robosuite_parse_problem(bddl_file),
            footprint_radii(mujoco_model(sim), mujoco_data(sim)),
        )


class LiberoPerturbation(gym.Wrapper):
    """Base wrapper: the reset protocol, the per-episode generator and the saved clean values."""

    name = "none"

    def __init__(self, env: gym.Env, level: int = 0, seed: int = 0) -> None:
        super().__init__(env)
        if not 0 <= int(level) <= MAX_LEVEL:
            raise ValueError(f"perturbation level must be in 0..{MAX_LEVEL}, got {level}")
        self.level = int(level)
        self.seed = int(seed)
        self.episode = 0
        self.rng = np.random.default_rng([self.seed, 0])

    @property
    def severity(self) -> float:  # 0 .. 1
        return self.level / MAX_LEVEL

    @property
    def libero(self):
        return self.env.unwrapped  # lerobot's LiberoEnv

    @property
    def sim(self):
        return libero_task_env(self.libero).sim

    # -- the reset protocol

    def reset(self, *, seed=None, options=None):
        self.rng = np.random.default_rng([self.seed, self.episode])
        self.episode += 1
        self._build_scene(self.added_objects() if self.level > 0 else [])
        settle_steps = self.libero.num_steps_wait
        self.libero.num_steps_wait = 0
        try:
            obs, info = self.env.reset(seed=seed, options=options)
        finally:
            self.libero.num_steps_wait = settle_steps
        self._restore_model()
        self.sim.forward()
        if self.level > 0:
            self.apply(self.sim)
            self.sim.forward()
        raw = None
        for _ in range(settle_steps):
            raw, _, _, _ = libero_render_env(self.libero).step(dummy_action())
        if raw is None:
            raw = fresh_observations(libero_task_env(self.libero))
        return self.observation(format_libero_observation(self.libero, raw)), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self.observation(obs), reward, terminated, truncated, info

    # -- what a dimension changes

    def added_objects(self) -> list[Distractor]:
        """Objects to add to the scene's BDDL file for this episode; level > 0 only."""
        return []

    def apply(self, sim) -> None:
        """Change the simulator (model or state) for this episode; level > 0 only."""

    def observation(self, obs: dict) -> dict:
        return obs

    @property
    def shared(self) -> SharedScene:
        """What every wrapper around this one's LIBERO env keeps (``shared_scene``)."""
        return shared_scene(self.libero)

    def set_model(self, field: str, index: int, value) -> None:
        """model.<field>[index] = value, remembering the clean value for the next reset."""
        array = getattr(self.sim.model, field)
        self.shared.clean_values.setdefault((field, index), np.array(array[index], copy=True))
        array[index] = value

    # An added object needs a new model, built from an edited BDDL file; the clean file, its
    # init states and joint layout are shared too, so that the next episode without
    # additions (of any wrapper) is built from the clean file again.

    @property
    def clean_scene(self) -> CleanScene:
        shared = self.shared
        if shared.clean_scene is None:
            build_libero_env(self.libero)
            shared.clean_scene = CleanScene.of(self.libero)
        return shared.clean_scene

    def _build_scene(self, added: list[Distractor]) -> None:
        inner, clean = self.libero, self.clean_scene
        if not added:
            if libero_scene_file(inner) != clean.bddl_file:
                self._rebuild(clean.bddl_file, added)
            return
        text = with_distractors(Path(clean.bddl_file).read_text(), added)
        name = f"{Path(clean.bddl_file).stem}_{hashlib.sha256(text.encode()).hexdigest()[:12]}.bddl"
        shared = self.shared
        if shared.scratch is None:  # edited files live as long as the env
            shared.scratch = tempfile.TemporaryDirectory(prefix="libero_scene_")
        path = Path(shared.scratch.name) / name
        atomic_write_bytes(path, text.encode())
        # LIBERO places every object at build time with numpy's global generator (no API takes
        # one): seeded from this episode's draw, the build repeats; the caller's state comes back.
        outside = np.random.get_state()
        np.random.seed(int(self.rng.integers(2**31)))
        try:
            self._rebuild(str(path), added)
        finally:
            np.random.set_state(outside)

    def _rebuild(self, bddl_file: str, added: list[Distractor]) -> None:
        inner, clean = self.libero, self.clean_scene
        inner.close()
        set_libero_scene_file(inner, bddl_file)
        build_libero_env(inner)
        set_libero_init_states(inner, clean.init_states)
        if added and clean.init_states is not None:
            sim = libero_task_env(inner).sim
            set_libero_init_states(
                inner,
                carry_init_states(
                    clean.init_states, clean.joints, JointLayout.of(mujoco_model(sim)), sim.get_state().flatten()
                ),
            )
        if not inner.hard_reset:
            # LIBERO's first soft reset after a build settles differently from the later ones
            # (which a freshly made env's user sees from its second episode on): spend it here.
            init_state_id = libero_init_state_id(inner)
            inner.reset()
            set_libero_init_state_id(inner, init_state_id)

    def _restore_model(self) -> None:
        model, shared = self.sim.model, self.shared
        if shared.model is not model:  # a hard reset built a fresh, clean model
            shared.model, shared.clean_values = model, {}
            return
        for (name, index), value in shared.clean_values.items():
            getattr(model, name)[index] = value
