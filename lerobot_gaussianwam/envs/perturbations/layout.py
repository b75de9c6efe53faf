"""layout: distractor objects on free spots, placement shifts and turns of the objects."""

from __future__ import annotations

import math

import numpy as np

from ...lerobot_internals import libero_init_state_id
from ..distractors import Distractor, choose_distractors, object_positions, placements
from .protocol import LiberoPerturbation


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
            state = clean.init_states[libero_init_state_id(inner) % len(clean.init_states)]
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
            data.qpos[address : address + 2] += 0.01 * s * rng.uniform(-1.0, 1.0, size=2)
            angle = math.radians(6.0 * s) * rng.uniform(-1.0, 1.0)
            turn = np.array([math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)])
            quat = np.zeros(4)
            mujoco.mju_mulQuat(quat, turn, data.qpos[address + 3 : address + 7].copy())
            data.qpos[address + 3 : address + 7] = quat
            data.qvel[int(model.jnt_dofadr[j]) : int(model.jnt_dofadr[j]) + 6] = 0.0
