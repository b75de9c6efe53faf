"""robot: offsets of the arm's initial joint angles."""

from __future__ import annotations

import numpy as np

from ...lerobot_internals import libero_render_env
from .protocol import LiberoPerturbation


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
        for robot in libero_render_env(self.libero).robots:
            robot.controller.update(force=True)
            robot.controller.reset_goal()
