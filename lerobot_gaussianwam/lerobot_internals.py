"""The private parts of lerobot 0.6.1 this package relies on, in one place.

Each function says which internal it reaches and why no public API serves.
When lerobot moves, this is the module to mend.
"""

from __future__ import annotations

import contextlib
import importlib
import inspect
import re
from collections.abc import Callable, Iterator
from typing import Any


def runtime_dataset_meta(policy_config, dataset_meta: Any | None = None) -> Any | None:
    """The dataset metadata a policy's processors are made for: ``dataset_meta`` when
    lerobot passed its factory one, else the metadata ``make_policy`` attached to the
    config, else None (no dataset: lerobot-eval of a fresh policy, say).

    lerobot-train builds the policy (``make_policy(cfg, ds_meta=...)``) before the
    processors, but passes the dataset's metadata to a policy's processor factory
    only for reward models; ``make_policy`` keeps it on the config as
    ``_runtime_dataset_meta`` (lerobot's own groot processor reads it the same way).
    The targets step needs it to find ``<dataset root>/gaussian_cache`` and to
    check that the cache was made from this dataset; Cosmos Policy's value step
    reads the episodes' ends from it. The attribute is absent whenever there is no
    dataset, so a missing one is not an error here; that lerobot still sets it under
    this name is checked against its source (``LEROBOT_PRIVATE_SETTERS``).
    """
    if dataset_meta is not None:
        return dataset_meta
    return getattr(policy_config, "_runtime_dataset_meta", None)


def take_fastwam_auto_base(config) -> str | None:
    """The base checkpoint FastWAM made this config's ``pretrained_path`` by itself, taken
    back out of it (``pretrained_path`` becomes None); None when FastWAM did not.

    FastWAMConfig starts a fresh run from ``base_model_id`` by setting ``pretrained_path``
    to it and marking that with the private ``_auto_pretrained_path``. lerobot-train then
    loads the processors of that checkpoint too, not the policy's own, and a GaussianWAM
    policy's own preprocessor carries the targets step; no public API tells the two
    kinds of ``pretrained_path`` apart.
    """
    if not getattr(config, "_auto_pretrained_path", False):
        return None
    base = str(config.pretrained_path)
    config.pretrained_path = None
    config._auto_pretrained_path = False
    return base


def training_image_transforms() -> Any | None:
    """The ``--dataset.image_transforms`` settings (``ImageTransformsConfig``) of the
    lerobot-train run this call is part of, or None outside lerobot-train.

    lerobot-train applies those transforms inside ``LeRobotDataset.__getitem__``, before
    any processor, and hands a policy only the dataset's metadata; the settings live on
    the ``TrainPipelineConfig`` its ``train`` holds while it builds the policy, found here
    on the call stack. A geometric transform there would move the images away from their
    cached targets, and nothing else tells a policy it is on.
    """
    from lerobot.configs.train import TrainPipelineConfig

    frame = inspect.currentframe()
    while frame is not None:
        config = frame.f_locals.get("cfg")
        if isinstance(config, TrainPipelineConfig):
            return config.dataset.image_transforms
        frame = frame.f_back
    return None


# ----------------------------------------------------------------------------- lerobot's LIBERO env
# lerobot's LiberoEnv (lerobot.envs.libero) is the env every LIBERO path here runs, but it
# exposes no handle on the simulator and no way to rebuild its scene; the perturbation
# wrappers, the recorder and the runner reach these parts of it.


def libero_suite(name: str):
    """LIBERO's benchmark suite ``name`` (``.tasks``, BDDL files, init states).

    ``lerobot.envs.libero._get_suite``: lerobot's public entry, ``create_libero_envs``,
    builds vector envs of every task of a suite; one task's LiberoEnv (the recorder, the
    runner's task list, the gallery) needs the suite object, which only this returns.
    """
    from lerobot.envs.libero import _get_suite

    return _get_suite(name)


def libero_task_env(env):
    """The robosuite task env inside lerobot's LiberoEnv (``sim``, ``robots``, ``obj_body_id``,
    ``obj_of_interest``): ``LiberoEnv._env`` is LIBERO's OffScreenRenderEnv, whose ``env``
    it is. The perturbations change its model, the recorder renders it and reads its objects."""
    return env._env.env


def libero_render_env(env):
    """LIBERO's OffScreenRenderEnv inside lerobot's LiberoEnv (``LiberoEnv._env``), None before
    it is built: the perturbation wrappers step it directly for LIBERO's settle steps, which
    lerobot's reset would run before their changes are in place."""
    return env._env


def format_libero_observation(env, raw: dict) -> dict:
    """lerobot's observation from LIBERO's raw one (``LiberoEnv._format_raw_obs``): after
    running the settle steps themselves, the wrappers hand back what lerobot's reset would."""
    return env._format_raw_obs(raw)


def build_libero_env(env) -> None:
    """Build the LIBERO env now (``LiberoEnv._ensure_env``; lerobot builds it at the first
    reset): the wrappers read the clean model before any episode."""
    env._ensure_env()


def libero_scene_file(env) -> str:
    """The BDDL file lerobot's LiberoEnv builds its scene from (``LiberoEnv._task_bddl_file``)."""
    return env._task_bddl_file


def set_libero_scene_file(env, bddl_file: str) -> None:
    """Make the next build use ``bddl_file``: the layout dimension adds objects by building
    from an edited copy; lerobot has no way to choose the file of an existing env."""
    env._task_bddl_file = bddl_file


def set_built_libero_env(env, render_env) -> None:
    """Give lerobot's LiberoEnv the OffScreenRenderEnv it steps: LIBERO-Plus builds its own
    simulator's, and no public constructor of LiberoEnv takes another simulator."""
    env._env = render_env


def set_libero_init_state_id(env, index: int) -> None:
    """Make lerobot's LiberoEnv reset next to its init state ``index``. LiberoEnv ties each
    sub-env to the init state of its index in the vector env and steps it by the number of
    sub-envs at each reset (``init_state_id``, ``_reset_stride``); nothing public chooses one,
    which the benchmark and the recorder need to start episode k from LIBERO's init state k."""
    env.init_state_id = index


def libero_init_state_id(env) -> int:
    """The init state lerobot's LiberoEnv resets to next (see ``set_libero_init_state_id``)."""
    return env.init_state_id


def libero_init_states(env):  # [n, 1 + nq + nv] or None
    """The init states lerobot's LiberoEnv resets to (``LiberoEnv._init_states``)."""
    return env._init_states


def check_init_state_range(env, first: int, count: int, asked: str, task: str) -> None:
    """Refuse init states ``first`` .. ``first + count - 1`` past a task's last one, which LiberoEnv
    would wrap round to its first ones (``init_state_id % len``) without a word. ``asked`` names
    the flags that chose the range and ``task`` the task, for the message."""
    states = libero_init_states(env)
    last = first + count - 1
    if states is not None and last >= len(states):
        raise ValueError(
            f"{asked} need init states {first}..{last}, but {task} has {len(states)} (0..{len(states) - 1})"
        )


def set_libero_init_states(env, init_states) -> None:
    """Replace them: a scene with added objects needs them carried over joint by joint."""
    env._init_states = init_states


# The module functions of lerobot's modeling_fastwam that FastWAMPolicy._build_core_model calls
# to build its Wan VAE, text encoder and tokenizer (downloading the Wan2.2 ones).
FASTWAM_LOADERS = ("load_pretrained_wan_vae", "load_pretrained_wan_text_encoder", "build_wan_tokenizer")


@contextlib.contextmanager
def fastwam_loaders_replaced(replacements: dict[str, Callable]) -> Iterator[None]:
    """While active, FastWAM policies are built with ``replacements`` (by the names of
    ``FASTWAM_LOADERS``) for the Wan components. No argument or config field of FastWAM
    chooses them, so the tiny preset puts its seeded small ones in their place here."""
    from lerobot.policies.fastwam import modeling_fastwam

    unknown = sorted(set(replacements) - set(FASTWAM_LOADERS))
    if unknown:
        raise ValueError(f"{unknown} are not FastWAM's loaders; they are {list(FASTWAM_LOADERS)}")
    missing = [name for name in replacements if not hasattr(modeling_fastwam, name)]
    if missing:
        raise RuntimeError(
            f"lerobot's modeling_fastwam has no {missing} any more: mend lerobot_gaussianwam/lerobot_internals.py"
        )
    saved = {name: getattr(modeling_fastwam, name) for name in replacements}
    try:
        for name, replacement in replacements.items():
            setattr(modeling_fastwam, name, replacement)
        yield
    finally:
        for name, original in saved.items():
            setattr(modeling_fastwam, name, original)


def quat_to_axis_angle(quat):  # [B, 4] (x, y, z, w) -> [B, 3]
    """The axis-angle of the 8-D LIBERO state exactly as lerobot's ``LiberoProcessorStep``
    computes it (its ``_quat2axisangle``; lerobot has no public function for it)."""
    from lerobot.processor.env_processor import LiberoProcessorStep

    return LiberoProcessorStep()._quat2axisangle(quat)


def fastwam_training_video(batch: dict, config) -> Any:  # [B, 3, T, H, W]
    """The video FastWAM trains on, built from a batch's camera images exactly as its
    ``forward`` builds it (``_stack_video_from_images``: lerobot has no public function for
    it, and a picture of the training images must show what the model receives)."""
    from lerobot.policies.fastwam import modeling_fastwam

    return modeling_fastwam._stack_video_from_images(batch, config)


# What the functions above reach, for a test that fails with one clear message when a new
# lerobot moves them: (module, object, attribute) of classes and modules, and the
# attributes a built LiberoEnv instance must have.
LEROBOT_PRIVATE_NAMES = (
    ("lerobot.envs.libero", None, "_get_suite"),
    ("lerobot.envs.libero", "LiberoEnv", "_format_raw_obs"),
    ("lerobot.envs.libero", "LiberoEnv", "_ensure_env"),
    ("lerobot.processor.env_processor", "LiberoProcessorStep", "_quat2axisangle"),
    ("lerobot.policies.fastwam.modeling_fastwam", "FastWAMPolicy", "_build_core_model"),
    ("lerobot.policies.fastwam.modeling_fastwam", None, "_stack_video_from_images"),
    *(("lerobot.policies.fastwam.modeling_fastwam", None, name) for name in FASTWAM_LOADERS),
)
LIBERO_ENV_PRIVATE_ATTRIBUTES = ("_env", "_task_bddl_file", "_init_states", "init_state_id", "_reset_stride")
# The private attributes lerobot sets on a config at run time, which this package reads with
# a default (they are absent by design in some runs): (module, the function or class whose
# source sets it, attribute). A rename in lerobot would otherwise go unnoticed.
LEROBOT_PRIVATE_SETTERS = (
    ("lerobot.policies.factory", "make_policy", "_runtime_dataset_meta"),
    ("lerobot.policies.fastwam.configuration_fastwam", "FastWAMConfig", "_auto_pretrained_path"),
)


def missing_private_setters() -> list[str]:
    """The entries of ``LEROBOT_PRIVATE_SETTERS`` whose setter no longer assigns the attribute."""
    missing = []
    for module_name, setter, attribute in LEROBOT_PRIVATE_SETTERS:
        source = inspect.getsource(getattr(importlib.import_module(module_name), setter))
        if not re.search(rf"\.{attribute}\s*=", source):
            missing.append(f"{module_name}.{setter} sets no {attribute}")
    return missing
