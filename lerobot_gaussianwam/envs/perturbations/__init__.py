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

import gymnasium as gym

from .camera import CameraPerturbation
from .language import LanguagePerturbation
from .layout import LayoutPerturbation
from .noise import SensorNoisePerturbation
from .protocol import MAX_LEVEL, NOISE_KINDS, LiberoPerturbation
from .robot import RobotInitPerturbation
from .scene import BackgroundPerturbation, LightPerturbation

PERTURBATIONS: dict[str, type[LiberoPerturbation]] = {
    cls.name: cls
    for cls in (
        CameraPerturbation,
        RobotInitPerturbation,
        LanguagePerturbation,
        LightPerturbation,
        BackgroundPerturbation,
        SensorNoisePerturbation,
        LayoutPerturbation,
    )
}


def perturb(env: gym.Env, name: str, level: int, seed: int = 0, **kwargs) -> gym.Env:
    if name not in PERTURBATIONS:
        raise ValueError(f"unknown perturbation {name!r}; choose one of {sorted(PERTURBATIONS)}")
    return PERTURBATIONS[name](env, level=level, seed=seed, **kwargs)


__all__ = [
    "MAX_LEVEL",
    "NOISE_KINDS",
    "PERTURBATIONS",
    "BackgroundPerturbation",
    "CameraPerturbation",
    "LanguagePerturbation",
    "LayoutPerturbation",
    "LiberoPerturbation",
    "LightPerturbation",
    "RobotInitPerturbation",
    "SensorNoisePerturbation",
    "perturb",
]
