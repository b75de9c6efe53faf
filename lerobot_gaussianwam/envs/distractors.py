"""Distractor objects added to a LIBERO scene: the BDDL edit, the free spots and the init states.

LIBERO builds its MuJoCo model from the task's BDDL file, so an added object is an
edit of that file: a new object of a LIBERO category (the HOPE grocery items, whose
assets the LIBERO asset wheels hold), placed by a region of its own, a few millimetres
wide, on a free spot of the surface the scene's things stand on: clear of every
placed object or fixture by its footprint (measured on the clean model) plus the
distractor's own.

LIBERO's init states are flat MuJoCo states of the model without the distractors
(``[time, qpos, qvel]``), so each is carried over to the new model joint by joint,
by name; the distractors keep the placement their region gave them and start at rest.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

# Small graspable LIBERO objects (HOPE groceries), all in the LIBERO asset tree.
DISTRACTOR_CATEGORIES = (
    "alphabet_soup",
    "bbq_sauce",
    "butter",
    "chocolate_pudding",
    "cookies",
    "cream_cheese",
    "ketchup",
    "macaroni_and_cheese",
    "milk",
    "orange_juice",
    "popcorn",
    "salad_dressing",
    "tomato_sauce",
)
DISTRACTOR_RADIUS = 0.045  # m: the footprint radius of the largest of them, with a margin
DEFAULT_RADIUS = 0.08  # m: a placed thing whose footprint is not known
REGION_HALF_WIDTH = 0.002  # m: the distractor's own region pins its spot


@dataclass(frozen=True)
class Distractor:
    name: str  # e.g. "ketchup_91"
    category: str  # a LIBERO object category, e.g. "ketchup"
    target: str  # the fixture it stands on, e.g. "main_table"
    x: float  # m, in the target's frame, as BDDL region ranges are
    y: float


@dataclass(frozen=True)
class Placement:
    name: str  # the object or fixture placed
    target: str
    x: float  # the region's centre, in the target's frame
    y: float


def placements(problem: dict) -> list[Placement]:
    """Where the scene's ``(On thing region)`` init predicates put things, from LIBERO's parsed BDDL."""
    found = []
    for predicate in problem["initial_state"]:
        if predicate[0].lower() != "on" or len(predicate) != 3:
            continue
        region = problem["regions"].get(predicate[2])
        if not region or not region["ranges"]:
            continue
        x0, y0, x1, y1 = np.asarray(region["ranges"], dtype=float).reshape(-1, 4).T
        found.append(
            Placement(predicate[1], region["target"], float(np.mean((x0 + x1) / 2)), float(np.mean((y0 + y1) / 2)))
        )
    return found


def footprint_radii(model, data) -> dict[str, float]:  # mujoco.MjModel, mujoco.MjData after a forward pass
    """For each top-level body ``<name>_main`` (LIBERO's objects and fixtures), the radius of
    the disc about its centre that covers its geoms' bounding spheres, seen from above."""
    import mujoco

    radii: dict[str, float] = {}
    for g in range(model.ngeom):
        root = int(model.body_rootid[model.geom_bodyid[g]])
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, root) or ""
        if not name.endswith("_main"):
            continue
        reach = float(np.linalg.norm(data.geom_xpos[g][:2] - data.xpos[root][:2]) + model.geom_rbound[g])
        radii[name.removesuffix("_main")] = max(radii.get(name.removesuffix("_main"), 0.0), reach)
    return radii


def object_positions(
    placed: list[Placement],
    joints: JointLayout,
    state: np.ndarray,  # [1 + nq + nv]: a flat MuJoCo state of the clean model
) -> dict[str, np.ndarray]:  # name -> [2], in the regions' frame
    """Where the free-jointed placed things really are in ``state`` (LIBERO's init states put
    them some centimetres off their region's centre), in the frame of the region ranges:
    world x, y less the median offset of things from their region centres."""
    world = {}
    for p in placed:
        joint = next(
            (
                name
                for name, (start, end) in joints.qpos.items()
                if name.startswith(f"{p.name}_joint") and end - start == 7
            ),
            None,
        )
        if joint is not None:
            start = joints.qpos[joint][0]
            world[p.name] = np.asarray(state[1 + start : 1 + start + 2], dtype=float)
    if not world:
        return {}
    offset = np.median([world[p.name] - (p.x, p.y) for p in placed if p.name in world], axis=0)
    return {name: xy - offset for name, xy in world.items()}


def free_spots(
    problem: dict,
    count: int,
    rng: np.random.Generator,
    radii: dict[str, float],
    positions: dict[str, np.ndarray] | None = None,
    tries: int = 400,
) -> list[tuple[str, float, float]]:
    """Up to ``count`` spots (target, x, y) on the surface most things stand on, clear of
    everything placed (by its footprint radius plus a distractor's) and of each other,
    drawn from ``rng`` inside the placed things' bounding box grown by 5 cm. Things are
    where ``positions`` says (see object_positions), else at their region's centre.
    Fewer spots when the surface is full."""
    placed = placements(problem)
    if not placed:
        return []
    targets = [p.target for p in placed]
    target = max(set(targets), key=targets.count)
    positions = positions or {}
    centres = {p.name: np.asarray(positions.get(p.name, (p.x, p.y)), dtype=float) for p in placed if p.target == target}
    xy = np.array(list(centres.values()))
    low, high = xy.min(axis=0) - 0.05, xy.max(axis=0) + 0.05
    taken = [(centre, radii.get(name, DEFAULT_RADIUS) + DISTRACTOR_RADIUS) for name, centre in centres.items()]
    spots = []
    for _ in range(tries):
        if len(spots) == count:
            break
        spot = rng.uniform(low, high)
        if all(np.linalg.norm(spot - centre) >= clearance for centre, clearance in taken):
            spots.append((target, float(spot[0]), float(spot[1])))
            taken.append((spot, 2 * DISTRACTOR_RADIUS))
    return spots


def choose_distractors(
    problem: dict,
    count: int,
    rng: np.random.Generator,
    radii: dict[str, float],
    positions: dict[str, np.ndarray] | None = None,
) -> list[Distractor]:
    """``count`` distractors (fewer if the surface is full) of categories not in the scene."""
    present = set(problem["objects"])
    categories = [c for c in DISTRACTOR_CATEGORIES if c not in present]
    spots = free_spots(problem, min(count, len(categories)), rng, radii, positions)
    chosen = rng.choice(len(categories), size=len(spots), replace=False) if spots else []
    return [
        Distractor(f"{categories[c]}_{91 + i}", categories[c], target, x, y)
        for i, (c, (target, x, y)) in enumerate(zip(chosen, spots))
    ]


def _insert_after(text: str, header: str, addition: str) -> str:
    match = re.search(rf"\({re.escape(header)}\b", text)
    if match is None:
        raise ValueError(f"the BDDL file has no ({header} ...) section")
    return text[: match.end()] + "\n" + addition + text[match.end() :]


def with_distractors(bddl: str, distractors: list[Distractor]) -> str:
    """The BDDL text with each distractor declared, given a region and placed on it."""
    regions, objects, init = [], [], []
    for d in distractors:
        region = f"{d.name}_distractor_region"
        x0, y0, x1, y1 = (
            d.x - REGION_HALF_WIDTH,
            d.y - REGION_HALF_WIDTH,
            d.x + REGION_HALF_WIDTH,
            d.y + REGION_HALF_WIDTH,
        )
        regions.append(
            f"      ({region}\n          (:target {d.target})\n"
            f"          (:ranges (\n              ({x0:.4f} {y0:.4f} {x1:.4f} {y1:.4f})\n            )\n          )\n      )"
        )
        objects.append(f"    {d.name} - {d.category}")
        init.append(f"    (On {d.name} {d.target}_{region})")
    bddl = _insert_after(bddl, ":regions", "\n".join(regions))
    bddl = _insert_after(bddl, ":objects", "\n".join(objects))
    return _insert_after(bddl, ":init", "\n".join(init))


@dataclass(frozen=True)
class JointLayout:
    """Where each joint's values sit in a flat MuJoCo state ``[time, qpos (nq), qvel (nv)]``."""

    nq: int
    nv: int
    qpos: dict[str, tuple[int, int]]  # name -> (start, end) in qpos
    qvel: dict[str, tuple[int, int]]

    @classmethod
    def of(cls, model) -> JointLayout:  # a mujoco.MjModel
        import mujoco

        qpos, qvel = {}, {}
        sizes = {mujoco.mjtJoint.mjJNT_FREE: (7, 6), mujoco.mjtJoint.mjJNT_BALL: (4, 3)}
        for j in range(model.njnt):
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j)
            nq, nv = sizes.get(model.jnt_type[j], (1, 1))
            qpos[name] = (int(model.jnt_qposadr[j]), int(model.jnt_qposadr[j]) + nq)
            qvel[name] = (int(model.jnt_dofadr[j]), int(model.jnt_dofadr[j]) + nv)
        return cls(int(model.nq), int(model.nv), qpos, qvel)


def carry_init_states(
    states: np.ndarray,  # [n, 1 + nq_old + nv_old]
    old: JointLayout,
    new: JointLayout,
    new_state: np.ndarray,  # [1 + nq_new + nv_new]: the new model's state after its reset
) -> np.ndarray:  # [n, 1 + nq_new + nv_new]
    """Each old init state on the new model: every joint the two share takes its old values;
    the others (the distractors) keep ``new_state``'s positions and are at rest."""
    states = np.asarray(states, dtype=float)
    if states.ndim != 2 or states.shape[1] != 1 + old.nq + old.nv:
        raise ValueError(f"init states of shape {states.shape} do not fit a model with nq={old.nq}, nv={old.nv}")
    if new_state.shape != (1 + new.nq + new.nv,):
        raise ValueError(f"new state of shape {new_state.shape} does not fit nq={new.nq}, nv={new.nv}")
    missing = sorted(set(old.qpos) - set(new.qpos))
    if missing:
        raise ValueError(f"the new model lacks joints of the old one: {missing[:5]}")
    carried = np.repeat(new_state[None], len(states), axis=0)
    carried[:, 1 + new.nq :] = 0.0
    carried[:, 0] = states[:, 0]
    for name, (start, end) in old.qpos.items():
        new_start, new_end = new.qpos[name]
        carried[:, 1 + new_start : 1 + new_end] = states[:, 1 + start : 1 + end]
    for name, (start, end) in old.qvel.items():
        new_start, new_end = new.qvel[name]
        carried[:, 1 + new.nq + new_start : 1 + new.nq + new_end] = states[:, 1 + old.nq + start : 1 + old.nq + end]
    return carried
