"""LIBERO-Plus perturbation dimensions as gymnasium wrappers around lerobot's LIBERO env.

Every wrapper takes a severity ``level`` (0 = the clean env, exactly; 1-5 grow
in severity) and a ``seed``. The perturbation of an episode is drawn from
``(seed, episode number)``, so a run is reproducible, and it is applied anew
after every reset: LIBERO's hard reset rebuilds the MuJoCo model, and a soft
reset keeps the previous episode's changes, so each wrapper first restores the
clean values it saved, then applies the new ones.

The wrappers run LIBERO's settle steps themselves (the inner env is reset with
none), so that state perturbations (robot joints, object placement) are in
place before the scene settles, as LIBERO-Plus does; at level 0 the sequence
of simulator calls is the clean env's.

Dimensions (the names of ``--env.perturbation``):
  camera      agentview camera orbit, elevation, distance and field of view
  robot       offsets of the arm's initial joint angles
  language    paraphrased instructions (``language_paraphrases.json``)
  light       intensity, direction, colour and shadows of the scene lights
  background  colour of the floor, walls and table materials, textures dropped
  noise       motion blur, gaussian noise, zoom, fog or glass blur on the agentview image
  layout      distractor objects added on free spots, placement shifts of the objects

Added objects need a new model: the layout wrapper builds the env again from an
edited copy of the task's BDDL file (distractors.py) and carries LIBERO's init
states over to it; a later episode without additions is built from the clean file.
"""

from __future__ import annotations

import hashlib
import json
import math
import tempfile
from dataclasses import dataclass
from functools import cached_property
from importlib import resources
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from torchvision.transforms.v2 import functional as TF

from ..files import atomic_write_bytes
from .distractors import (
    Distractor,
    JointLayout,
    carry_init_states,
    choose_distractors,
    footprint_radii,
    object_positions,
    placements,
    with_distractors,
)

MAX_LEVEL = 5
AGENTVIEW = "agentview"
AGENTVIEW_KEY = "image"  # lerobot's name for the agentview image in observation["pixels"]
NOISE_KINDS = ("motion_blur", "gaussian", "zoom", "fog", "glass_blur")


def dummy_action() -> np.ndarray:
    return np.array([0.0] * 6 + [-1.0])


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

        sim = libero._env.env.sim
        return cls(libero._task_bddl_file, libero._init_states, JointLayout.of(sim.model._model),
                   robosuite_parse_problem(libero._task_bddl_file), footprint_radii(sim.model._model, sim.data._data))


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
        return self.libero._env.env.sim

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
            raw, _, _, _ = self.libero._env.step(dummy_action())
        if raw is None:
            raw = self.libero._env.env._get_observations(force_update=True)
        return self.observation(self.libero._format_raw_obs(raw)), info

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

    # The clean values live on the inner env, beside the model they belong to, so that any
    # wrapper around the same env (or a later one) can restore what another one changed.

    def set_model(self, field: str, index: int, value) -> None:
        """model.<field>[index] = value, remembering the clean value for the next reset."""
        array = getattr(self.sim.model, field)
        self.libero._perturbation_clean_values.setdefault((field, index), np.array(array[index], copy=True))
        array[index] = value

    # An added object needs a new model, built from an edited BDDL file; the clean file, its
    # init states and joint layout also live on the inner env, so that the next episode
    # without additions (of any wrapper) is built from the clean file again.

    @property
    def clean_scene(self) -> CleanScene:
        inner = self.libero
        if getattr(inner, "_perturbation_clean_scene", None) is None:
            inner._ensure_env()
            inner._perturbation_clean_scene = CleanScene.of(inner)
        return inner._perturbation_clean_scene

    def _build_scene(self, added: list[Distractor]) -> None:
        inner, clean = self.libero, self.clean_scene
        if not added:
            if inner._task_bddl_file != clean.bddl_file:
                self._rebuild(clean.bddl_file, added)
            return
        text = with_distractors(Path(clean.bddl_file).read_text(), added)
        name = f"{Path(clean.bddl_file).stem}_{hashlib.sha256(text.encode()).hexdigest()[:12]}.bddl"
        if getattr(inner, "_perturbation_scratch", None) is None:  # edited files live as long as the env
            inner._perturbation_scratch = tempfile.TemporaryDirectory(prefix="libero_scene_")
        path = Path(inner._perturbation_scratch.name) / name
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
        inner._task_bddl_file = bddl_file
        inner._ensure_env()
        inner._init_states = clean.init_states
        if added and clean.init_states is not None:
            sim = inner._env.env.sim
            inner._init_states = carry_init_states(clean.init_states, clean.joints, JointLayout.of(sim.model._model),
                                                   sim.get_state().flatten())
        if not inner.hard_reset:
            # LIBERO's first soft reset after a build settles differently from the later ones
            # (which a freshly made env's user sees from its second episode on): spend it here.
            init_state_id = inner.init_state_id
            inner.reset()
            inner.init_state_id = init_state_id

    def _restore_model(self) -> None:
        model, inner = self.sim.model, self.libero
        if getattr(inner, "_perturbation_model", None) is not model:  # a hard reset built a fresh, clean model
            inner._perturbation_model, inner._perturbation_clean_values = model, {}
            return
        for (field, index), value in inner._perturbation_clean_values.items():
            getattr(model, field)[index] = value


# ----------------------------------------------------------------------------- camera


def look_rotation(forward: np.ndarray, up_hint: np.ndarray) -> np.ndarray:
    """MuJoCo camera frame (x right, y up, looking along -z) as a world rotation matrix."""
    z = -forward / np.linalg.norm(forward)
    x = np.cross(up_hint, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def rotmat_to_wxyz(rotation: np.ndarray) -> np.ndarray:
    import mujoco

    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, rotation.reshape(-1))
    return quat


class CameraPerturbation(LiberoPerturbation):
    """Orbits the agentview camera about the point it looks at on the table (azimuth up
    to 10 deg x level, elevation up to 4 deg x level), moves it closer or farther (up to
    6% x level) and changes its field of view (up to 3 deg x level)."""

    name = "camera"

    def apply(self, sim) -> None:
        model, data = sim.model, sim.data
        cam = model.camera(AGENTVIEW).id
        if model.cam_bodyid[cam] != 0:
            raise ValueError("the agentview camera is expected in the world body")
        position = data.cam_xpos[cam].copy()
        forward = -data.cam_xmat[cam].reshape(3, 3)[:, 2]
        distance = (position[2] - object_height(model, data)) / max(-forward[2], 1e-3)
        pivot = position + distance * forward
        s, rng = self.level, self.rng
        azimuth = math.radians(10.0 * s) * rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 1.0)
        elevation = math.radians(4.0 * s) * rng.uniform(-1.0, 1.0)
        scale = 1.0 + 0.06 * s * rng.uniform(-1.0, 1.0)
        offset = position - pivot
        radius, heading = np.linalg.norm(offset[:2]), math.atan2(offset[1], offset[0]) + azimuth
        pitch = math.atan2(offset[2], radius) + elevation
        length = np.linalg.norm(offset) * scale
        new_offset = length * np.array([math.cos(pitch) * math.cos(heading), math.cos(pitch) * math.sin(heading), math.sin(pitch)])
        new_position = pivot + new_offset
        rotation = look_rotation(pivot - new_position, np.array([0.0, 0.0, 1.0]))
        self.set_model("cam_pos", cam, new_position)
        self.set_model("cam_quat", cam, rotmat_to_wxyz(rotation))
        self.set_model("cam_fovy", cam, float(model.cam_fovy[cam]) + 3.0 * s * rng.uniform(-1.0, 1.0))


def object_height(model, data) -> float:
    """Median height of the free (task) objects: the surface the camera looks at."""
    import mujoco

    heights = [data.qpos[model.jnt_qposadr[j] + 2] for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    return float(np.median(heights)) if heights else 0.0


# ----------------------------------------------------------------------------- robot


class RobotInitPerturbation(LiberoPerturbation):
    """Offsets every arm joint's initial angle by up to 0.05 rad x level before the scene settles."""

    name = "robot"

    def apply(self, sim) -> None:
        model, data = sim.model, sim.data
        for j in range(model.njnt):
            joint = model.joint(j)
            if joint.name.startswith("robot0_joint"):
                address = int(model.jnt_qposadr[j])
                low, high = model.jnt_range[j] if model.jnt_limited[j] else (-np.inf, np.inf)
                value = data.qpos[address] + 0.05 * self.level * self.rng.uniform(-1.0, 1.0)
                data.qpos[address] = np.clip(value, low, high)
                data.qvel[int(model.jnt_dofadr[j])] = 0.0
        sim.forward()
        # The controller must hold the pose it now finds, not pull back to its old goal.
        for robot in self.libero._env.robots:
            robot.controller.update(force=True)
            robot.controller.reset_goal()


# ----------------------------------------------------------------------------- language


class LanguagePerturbation(LiberoPerturbation):
    """Paraphrases the instruction; each level adds one kind of rewrite (synonyms, a
    polite frame, object re-description, a distracting clause, a verbose rewrite)."""

    name = "language"

    @cached_property
    def table(self) -> dict:
        return json.loads(resources.files(__package__).joinpath("language_paraphrases.json").read_text())

    @property
    def task_description(self) -> str:
        return self.paraphrase(self.libero.task_description)

    def paraphrase(self, text: str) -> str:
        if self.level == 0:
            return text
        rng = np.random.default_rng([self.seed, self.episode, 7])
        table = self.table
        words = text.split()
        out = []
        i = 0
        while i < len(words):  # level >= 1: verb phrases and function words by synonyms
            two = " ".join(words[i:i + 2])
            if two in table["phrases"]:
                out.append(rng.choice(table["phrases"][two]))
                i += 2
                continue
            word = words[i]
            if word in table["words"] and (self.level >= 2 or word in table["verbs"]):
                out.append(rng.choice(table["words"][word]))
            else:
                out.append(word)
            i += 1
        sentence = " ".join(out)
        if self.level >= 3:
            for noun, alternatives in table["objects"].items():
                if noun in sentence:
                    sentence = sentence.replace(noun, str(rng.choice(alternatives)))
        if self.level >= 2:
            sentence = str(rng.choice(table["frames"])).format(sentence)
        if self.level >= 4:
            sentence = f"{sentence} {rng.choice(table['distractors'])}"
        if self.level >= 5:
            sentence = str(rng.choice(table["verbose"])).format(sentence)
        return sentence


# ----------------------------------------------------------------------------- light


class LightPerturbation(LiberoPerturbation):
    """Scales each light's intensity (up to 15% x level, brighter or darker), tilts its
    direction (up to 10 deg x level), tints its colour, and from level 3 casts shadows."""

    name = "light"

    def apply(self, sim) -> None:
        model, rng, s = sim.model, self.rng, self.level
        gain = 1.0 + rng.choice([-1.0, 1.0]) * 0.15 * s * rng.uniform(0.5, 1.0)
        for light in range(model.nlight):
            tint = 1.0 + 0.06 * s * rng.uniform(-1.0, 1.0, size=3)
            self.set_model("light_diffuse", light, np.clip(model.light_diffuse[light] * gain * tint, 0.0, 1.0))
            self.set_model("light_specular", light, np.clip(model.light_specular[light] * gain, 0.0, 1.0))
            direction = model.light_dir[light].copy()
            axis = rng.normal(size=3)
            axis -= axis.dot(direction) * direction
            axis /= np.linalg.norm(axis) + 1e-12
            angle = math.radians(10.0 * s) * rng.uniform(0.5, 1.0)
            tilted = direction * math.cos(angle) + np.cross(axis, direction) * math.sin(angle)
            self.set_model("light_dir", light, tilted / np.linalg.norm(tilted))
            if s >= 3:
                self.set_model("light_castshadow", light, 1)


# ----------------------------------------------------------------------------- background


BACKGROUND_MATERIALS = ("floor", "wall", "table", "living_room", "kitchen", "study")


class BackgroundPerturbation(LiberoPerturbation):
    """Recolours the floor, wall and table materials towards a random colour (18% x level
    of the way), and from level 3 drops their textures so the colour is plain."""

    name = "background"

    def apply(self, sim) -> None:
        model, rng, s = sim.model, self.rng, self.level
        colours = {}
        for mat in range(model.nmat):
            name = model.material(mat).name
            if name.startswith("robot") or not any(key in name for key in BACKGROUND_MATERIALS):
                continue
            colour = np.append(rng.uniform(0.1, 0.9, size=3), 1.0)
            colours[mat] = (1 - 0.18 * s) * model.mat_rgba[mat] + 0.18 * s * colour
            self.set_model("mat_rgba", mat, colours[mat])
        if s >= 3:
            # The renderer copies material textures when its context is made, so a texture is
            # dropped by detaching the material from the geom (which then draws its own rgba).
            for geom in range(model.ngeom):
                if int(model.geom_matid[geom]) in colours:
                    self.set_model("geom_rgba", geom, colours[int(model.geom_matid[geom])])
                    self.set_model("geom_matid", geom, -1)


# ----------------------------------------------------------------------------- sensor noise


def motion_blur(image: torch.Tensor, length: int, angle: float) -> torch.Tensor:  # [3, H, W] in [0, 1]
    size = 2 * length + 1
    kernel = torch.zeros(size, size)
    for t in torch.linspace(-length, length, 4 * size):
        x = int(round(length + float(t) * math.cos(angle)))
        y = int(round(length + float(t) * math.sin(angle)))
        kernel[y, x] = 1.0
    kernel = (kernel / kernel.sum()).expand(3, 1, size, size)
    return F.conv2d(F.pad(image[None], [length] * 4, mode="replicate"), kernel, groups=3)[0]


def glass_blur(image: torch.Tensor, sigma: float, radius: int, generator: torch.Generator) -> torch.Tensor:
    """Frosted glass: blur, then move every pixel by a random offset of up to radius pixels."""
    blurred = TF.gaussian_blur(image, kernel_size=2 * math.ceil(3 * sigma) + 1, sigma=sigma)
    height, width = image.shape[1:]
    offsets = torch.randint(-radius, radius + 1, (2, height, width), generator=generator)
    rows = (torch.arange(height)[:, None] + offsets[0]).clamp(0, height - 1)
    cols = (torch.arange(width)[None, :] + offsets[1]).clamp(0, width - 1)
    return blurred[:, rows, cols]


def fog(image: torch.Tensor, density: float, generator: torch.Generator) -> torch.Tensor:
    """Blend towards a light grey haze whose thickness varies smoothly over the image."""
    height, width = image.shape[1:]
    coarse = torch.rand(1, 1, 4, 4, generator=generator)
    haze = F.interpolate(coarse, size=(height, width), mode="bicubic", align_corners=False)[0].clamp(0, 1)
    alpha = density * (0.6 + 0.4 * haze)
    return image * (1 - alpha) + alpha * 0.85


def zoom(image: torch.Tensor, factor: float) -> torch.Tensor:
    """Centre crop of 1 / factor of the image, resized back (a digital zoom)."""
    height, width = image.shape[1:]
    crop_h, crop_w = round(height / factor), round(width / factor)
    return TF.resized_crop(image, (height - crop_h) // 2, (width - crop_w) // 2, crop_h, crop_w, [height, width], antialias=True)


class SensorNoisePerturbation(LiberoPerturbation):
    """Corrupts the agentview image (the wrist camera stays clean, as in LIBERO-Plus) with
    one corruption per episode, drawn from the seed unless ``kind`` fixes it."""

    name = "noise"

    def __init__(self, env: gym.Env, level: int = 0, seed: int = 0, kind: str | None = None) -> None:
        super().__init__(env, level, seed)
        if kind is not None and kind not in NOISE_KINDS:
            raise ValueError(f"noise kind must be one of {list(NOISE_KINDS)}, got {kind!r}")
        self.kind = kind
        self.episode_kind = kind or NOISE_KINDS[0]

    def reset(self, *, seed=None, options=None):
        self.episode_kind = self.kind or str(np.random.default_rng([self.seed, self.episode, 3]).choice(NOISE_KINDS))
        return super().reset(seed=seed, options=options)

    def observation(self, obs: dict) -> dict:
        if self.level == 0:
            return obs
        pixels = dict(obs["pixels"])
        pixels[AGENTVIEW_KEY] = self.corrupt(pixels[AGENTVIEW_KEY])
        return {**obs, "pixels": pixels}

    def corrupt(self, image: np.ndarray) -> np.ndarray:  # [H, W, 3] uint8
        s = self.level
        generator = torch.Generator().manual_seed(int(self.rng.integers(2**31)))
        x = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float() / 255.0
        if self.episode_kind == "gaussian":
            x = x + 0.03 * s * torch.randn(x.shape, generator=generator)
        elif self.episode_kind == "motion_blur":
            x = motion_blur(x, length=s, angle=float(torch.rand(1, generator=generator)) * math.pi)
        elif self.episode_kind == "zoom":
            x = zoom(x, 1.0 + 0.08 * s)
        elif self.episode_kind == "fog":
            x = fog(x, 0.12 * s, generator)
        elif self.episode_kind == "glass_blur":
            x = glass_blur(x, sigma=0.3 + 0.15 * s, radius=max(1, s // 2), generator=generator)
        return (x.clamp(0, 1) * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()


# ----------------------------------------------------------------------------- layout


class LayoutPerturbation(LiberoPerturbation):
    """Adds (level + 1) // 2 distractor objects (LIBERO groceries not in the scene, on free
    spots of the table; see distractors.py), then shifts every other free object by up to
    1 cm x level in x and y and turns it about the vertical by up to 6 deg x level, before
    the scene settles. The additions rebuild the env from an edited BDDL file each episode."""

    name = "layout"
    added: tuple[Distractor, ...] = ()  # this episode's distractors

    def added_objects(self) -> list[Distractor]:
        clean, inner = self.clean_scene, self.libero
        positions = None
        if clean.init_states is not None:  # this episode's init state says where things are
            state = clean.init_states[inner.init_state_id % len(clean.init_states)]
            positions = object_positions(placements(clean.problem), clean.joints, state)
        self.added = tuple(choose_distractors(clean.problem, (self.level + 1) // 2, self.rng, clean.radii, positions))
        return list(self.added)

    def apply(self, sim) -> None:
        import mujoco

        model, data, rng, s = sim.model, sim.data, self.rng, self.level
        added = tuple(f"{d.name}_joint" for d in self.added)
        for j in range(model.njnt):
            if model.jnt_type[j] != mujoco.mjtJoint.mjJNT_FREE or model.joint(j).name.startswith(added):
                continue  # the distractors stand on free spots already
            address = int(model.jnt_qposadr[j])
            data.qpos[address:address + 2] += 0.01 * s * rng.uniform(-1.0, 1.0, size=2)
            angle = math.radians(6.0 * s) * rng.uniform(-1.0, 1.0)
            turn = np.array([math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)])
            quat = np.zeros(4)
            mujoco.mju_mulQuat(quat, turn, data.qpos[address + 3:address + 7].copy())
            data.qpos[address + 3:address + 7] = quat
            data.qvel[int(model.jnt_dofadr[j]):int(model.jnt_dofadr[j]) + 6] = 0.0


PERTURBATIONS: dict[str, type[LiberoPerturbation]] = {
    cls.name: cls
    for cls in (CameraPerturbation, RobotInitPerturbation, LanguagePerturbation, LightPerturbation,
                BackgroundPerturbation, SensorNoisePerturbation, LayoutPerturbation)
}
# The dimensions whose official LIBERO-Plus tasks run on LIBERO's own assets (envs/libero_plus.py);
# the others' need LIBERO-Plus's own assets, which are on the Hub only.
OFFICIAL_DIMENSIONS = ("camera", "robot", "language", "noise", "layout")
NEED_LIBERO_PLUS_ASSETS = ("light", "background")


def check_official_dimension(dimension: str) -> None:
    """Raise a ValueError that says why, unless LIBERO-Plus's official ``dimension`` tasks run here."""
    if dimension in NEED_LIBERO_PLUS_ASSETS:
        raise ValueError(f"LIBERO-Plus's official {dimension} tasks need its own assets, which are not on PyPI; "
                         f"use --env.type=libero_perturbed --env.perturbation={dimension}")
    if dimension not in OFFICIAL_DIMENSIONS:
        raise ValueError(f"--env.perturbation={dimension!r} is not one of {list(OFFICIAL_DIMENSIONS)}")


def perturb(env: gym.Env, name: str, level: int, seed: int = 0, **kwargs) -> gym.Env:
    if name not in PERTURBATIONS:
        raise ValueError(f"unknown perturbation {name!r}; choose one of {sorted(PERTURBATIONS)}")
    return PERTURBATIONS[name](env, level=level, seed=seed, **kwargs)
