"""Distractor objects: the BDDL edit LIBERO parses, free spots, init states carried joint by joint."""

from pathlib import Path

import numpy as np
import pytest

import lerobot_gaussianwam  # noqa: F401  (sets LIBERO up offline)
from lerobot_gaussianwam.files import atomic_write_bytes
from lerobot_gaussianwam.envs.distractors import (
    DISTRACTOR_RADIUS,
    Distractor,
    JointLayout,
    carry_init_states,
    choose_distractors,
    free_spots,
    placements,
    with_distractors,
)

TASK = "libero_spatial/pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate.bddl"


@pytest.fixture(scope="module")
def bddl_file() -> Path:
    from libero.libero import get_libero_path

    return Path(get_libero_path("bddl_files")) / TASK


def parse(path: Path) -> dict:
    from libero.libero.envs.bddl_utils import robosuite_parse_problem

    return robosuite_parse_problem(str(path))


def test_the_edited_bddl_declares_places_and_keeps_everything_else(bddl_file, tmp_path):
    clean = parse(bddl_file)
    added = [
        Distractor("ketchup_91", "ketchup", "main_table", 0.1, -0.2),
        Distractor("milk_92", "milk", "main_table", -0.15, 0.0),
    ]
    atomic_write_bytes(tmp_path / "edited.bddl", with_distractors(bddl_file.read_text(), added).encode())
    problem = parse(tmp_path / "edited.bddl")
    assert problem["objects"]["ketchup"] == ["ketchup_91"] and problem["objects"]["milk"] == ["milk_92"]
    assert ["on", "ketchup_91", "main_table_ketchup_91_distractor_region"] in problem["initial_state"]
    region = problem["regions"]["main_table_milk_92_distractor_region"]
    assert region["target"] == "main_table" and np.allclose(region["ranges"][0], [-0.152, -0.002, -0.148, 0.002])
    for key in ("goal_state", "language_instruction", "obj_of_interest", "fixtures"):
        assert problem[key] == clean[key], key
    assert all(predicate in problem["initial_state"] for predicate in clean["initial_state"])
    with pytest.raises(ValueError, match=r"no \(:init"):
        with_distractors("(define (problem x) (:regions) (:objects))", added)


def test_free_spots_keep_clear_of_what_is_placed_and_of_each_other(bddl_file):
    problem = parse(bddl_file)
    radii = {p.name: 0.05 for p in placements(problem)}
    spots = free_spots(problem, 3, np.random.default_rng(0), radii)
    assert len(spots) == 3 and {target for target, _, _ in spots} == {"main_table"}
    for _, x, y in spots:
        for p in placements(problem):
            if p.target == "main_table":
                assert np.hypot(x - p.x, y - p.y) >= 0.05 + DISTRACTOR_RADIUS
    xy = np.array([(x, y) for _, x, y in spots])
    assert min(np.linalg.norm(a - b) for i, a in enumerate(xy) for b in xy[i + 1 :]) >= 2 * DISTRACTOR_RADIUS
    assert free_spots(problem, 3, np.random.default_rng(0), radii) == spots  # the same draw for the same generator
    crowded = free_spots(problem, 3, np.random.default_rng(0), {p.name: 1.0 for p in placements(problem)})
    assert crowded == []  # a full table gets no distractor rather than an overlapping one
    chosen = choose_distractors(problem, 2, np.random.default_rng(1), radii)
    assert len(chosen) == 2 and not {d.category for d in chosen} & set(problem["objects"])


def test_init_states_carry_over_joint_by_joint():
    old = JointLayout(nq=8, nv=7, qpos={"arm": (0, 1), "box": (1, 8)}, qvel={"arm": (0, 1), "box": (1, 7)})
    new = JointLayout(
        nq=15,
        nv=13,
        qpos={"arm": (0, 1), "added": (1, 8), "box": (8, 15)},
        qvel={"arm": (0, 1), "added": (1, 7), "box": (7, 13)},
    )
    states = np.arange(2 * 16, dtype=float).reshape(2, 16)
    after_reset = np.full(1 + 15 + 13, -1.0)
    carried = carry_init_states(states, old, new, after_reset)
    assert carried.shape == (2, 29)
    assert np.array_equal(carried[:, 0], states[:, 0]) and np.array_equal(carried[:, 1], states[:, 1])
    assert np.array_equal(carried[:, 9:16], states[:, 2:9])  # box qpos moved behind the added joint
    assert np.all(carried[:, 2:9] == -1.0)  # the added object keeps its own placement ...
    assert np.all(carried[:, 1 + 15 + 1 : 1 + 15 + 7] == 0.0)  # ... at rest
    assert np.array_equal(carried[:, 1 + 15 + 7 :], states[:, 1 + 8 + 1 :])
    with pytest.raises(ValueError, match="do not fit a model with nq=8"):
        carry_init_states(states[:, :10], old, new, after_reset)
    with pytest.raises(ValueError, match="lacks joints of the old one"):
        carry_init_states(np.zeros((1, 29)), new, old, np.zeros(16))
