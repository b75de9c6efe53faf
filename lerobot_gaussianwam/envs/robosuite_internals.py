"""The private parts of robosuite 1.4 (LIBERO's simulator layer) this package relies on.

robosuite wraps MuJoCo's model and data in its own binding classes; MuJoCo's renderer
and functions want the raw ``mujoco.MjModel`` / ``MjData``, which only the wrappers'
private attributes hold.
"""

from __future__ import annotations


def mujoco_model(sim):
    """The ``mujoco.MjModel`` inside robosuite's ``MjSim`` (``sim.model._model``)."""
    return sim.model._model


def mujoco_data(sim):
    """The ``mujoco.MjData`` inside robosuite's ``MjSim`` (``sim.data._data``)."""
    return sim.data._data


def fresh_observations(task_env) -> dict:
    """A robosuite env's observations of its current state (``_get_observations(force_update=True)``):
    after a reset with no settle steps nothing has stepped, and robosuite's only public source of
    observations is ``step``."""
    return task_env._get_observations(force_update=True)
