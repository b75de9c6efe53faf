"""LIBERO offline and its LIBERO-Plus perturbations: what each wrapper changes, level 0 = clean,
determinism per seed, re-application after (hard) resets, and lerobot-eval on every dimension."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import lerobot_gaussianwam  # noqa: F401  (sets LIBERO up offline)
from lerobot_gaussianwam.envs.libero_setup import installed_assets_dir
from lerobot_gaussianwam.envs.perturbations import PERTURBATIONS, SensorNoisePerturbation, perturb
from lerobot_gaussianwam.lerobot_internals import set_libero_init_state_id

BIN = Path(sys.executable).parent
IMAGE_DIMENSIONS = ("camera", "robot", "light", "background", "noise", "layout")


def test_opencv_imports_consistently_beside_two_wheels():
    """lerobot wants opencv-python-headless, hf-libero opencv-python; both write cv2/."""
    from importlib.metadata import version

    out = subprocess.run(
        [
            sys.executable,
            "-c",
            "import cv2, numpy as np; print(cv2.__version__, cv2.resize(np.zeros((4, 4, 3), np.uint8), (2, 2)).shape)",
        ],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    assert out[0] == version("opencv-python-headless").split(".post")[0][: len(out[0])]
    assert out[1:] == ["(2,", "2,", "3)"]


def test_libero_points_at_the_installed_assets():
    import libero.libero as paths

    assets = installed_assets_dir()
    assert assets is not None and (assets / "scenes").is_dir()
    assert Path(paths.get_assets_path()) == assets
    assert Path(paths.get_libero_path("bddl_files")).is_dir()


def test_importing_the_plugin_sets_nothing_up_until_libero_is_imported(tmp_path):
    """No file written and no variable set by the plugin's import (every lerobot-train
    loads it); LIBERO's first import gets the offline config and the installed assets."""
    code = (
        "import os, sys, lerobot_gaussianwam\n"
        "print(os.environ.get('LIBERO_CONFIG_PATH'), 'libero' in sys.modules, os.path.exists(os.environ['XDG_CACHE_HOME']))\n"
        "import libero.libero as paths\n"
        "print(os.environ['LIBERO_CONFIG_PATH'] == os.path.dirname(paths.config_file), paths.get_assets_path())\n"
    )
    env = {**os.environ, "HOME": str(tmp_path), "XDG_CACHE_HOME": str(tmp_path / "cache")}
    env.pop("LIBERO_CONFIG_PATH", None)
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env
    ).stdout.split("\n")
    assert out[0] == "None False False"
    assert out[1] == f"True {installed_assets_dir()}"
    written = list((tmp_path / "cache" / "lerobot_gaussianwam" / "libero").glob("*/config.yaml"))
    assert len(written) == 1 and f"assets: {installed_assets_dir()}" in written[0].read_text()


def make_libero(hard_reset: bool):
    from lerobot.envs.libero import LiberoEnv

    from lerobot_gaussianwam.lerobot_internals import libero_suite

    return LiberoEnv(
        libero_suite("libero_object"),
        0,
        "libero_object",
        obs_type="pixels_agent_pos",
        observation_width=96,
        observation_height=96,
        hard_reset=hard_reset,
    )


@pytest.fixture(scope="module")
def libero_env():
    """Soft resets (the model is kept, so the wrappers must restore what they changed)."""
    env = make_libero(hard_reset=False)
    yield env
    env.close()


def reset_at(env, init_state: int = 0, seed: int = 0):
    set_libero_init_state_id(env.unwrapped, init_state)
    return env.reset(seed=seed)[0]


@pytest.fixture(scope="module")
def clean(libero_env):
    reset_at(libero_env)  # the first soft reset follows the env's building reset and settles differently
    return reset_at(libero_env)


def differs(a: dict, b: dict, camera: str) -> bool:
    return not np.array_equal(a["pixels"][camera], b["pixels"][camera])


@pytest.mark.parametrize("name", sorted(PERTURBATIONS))
def test_level_zero_is_exactly_the_clean_env(libero_env, clean, name):
    obs = reset_at(perturb(libero_env, name, level=0, seed=5))
    for camera in clean["pixels"]:
        assert np.array_equal(obs["pixels"][camera], clean["pixels"][camera]), camera
    assert np.array_equal(obs["robot_state"]["joints"]["pos"], clean["robot_state"]["joints"]["pos"])


@pytest.mark.parametrize("name", IMAGE_DIMENSIONS)
def test_each_perturbation_changes_the_scene_deterministically_and_after_every_reset(libero_env, clean, name):
    wrapper = perturb(libero_env, name, level=3, seed=1)
    first = reset_at(wrapper)
    assert differs(first, clean, "image"), "the agentview image must change"
    if name == "noise":
        assert not differs(first, clean, "image2"), "sensor noise is on the agentview camera only"
    if name == "robot":
        assert not np.allclose(first["robot_state"]["joints"]["pos"], clean["robot_state"]["joints"]["pos"], atol=1e-3)
    # a fresh wrapper with the same seed draws the same perturbation
    assert not differs(reset_at(perturb(libero_env, name, level=3, seed=1)), first, "image")
    # the next episode is perturbed again (a new draw) ...
    second = reset_at(wrapper)
    assert differs(second, clean, "image") and differs(second, first, "image")
    # ... and the clean values come back before it is applied: a level-0 reset is clean again
    wrapper.level = 0
    assert not differs(reset_at(wrapper), clean, "image")


def test_layout_adds_distractor_objects_that_stand_clear_of_the_scene(libero_env, clean):
    import mujoco

    from lerobot_gaussianwam.envs.robosuite_internals import mujoco_model
    from lerobot_gaussianwam.lerobot_internals import libero_render_env, libero_task_env

    scene = libero_task_env(libero_env)
    clean_objects = set(scene.objects_dict)
    wrapper = perturb(libero_env, "layout", level=5, seed=4)
    reset_at(wrapper)
    scene = libero_task_env(libero_env)
    sim = scene.sim
    added = sorted(set(scene.objects_dict) - clean_objects)
    assert len(added) == 3 and set(scene.objects_dict) >= clean_objects  # (5 + 1) // 2 of them
    categories = {name.rsplit("_", 1)[0] for name in added}
    assert not categories & {name.rsplit("_", 1)[0] for name in clean_objects}

    def position(name):
        return sim.data.xpos[mujoco.mj_name2id(mujoco_model(sim), mujoco.mjtObj.mjOBJ_BODY, f"{name}_main")]

    heights = [position(name)[2] for name in clean_objects]
    for name in added:  # settled on the floor, on a spot of its own
        assert abs(position(name)[2] - np.median(heights)) < 0.08, name
        assert min(np.linalg.norm(position(name)[:2] - position(other)[:2]) for other in clean_objects) > 0.06, name
    assert not libero_render_env(libero_env).check_success()
    wrapper.level = 0  # the next episode is built from the clean task file again
    obs = reset_at(wrapper)
    assert set(libero_task_env(libero_env).objects_dict) == clean_objects and not differs(obs, clean, "image")


def test_perturbations_grow_with_the_level(libero_env, clean):
    def distance(level: int) -> float:
        obs = reset_at(perturb(libero_env, "camera", level=level, seed=2))
        return float(np.abs(obs["pixels"]["image"].astype(float) - clean["pixels"]["image"]).mean())

    d1, d5 = distance(1), distance(5)
    assert 0 < d1 < d5, (d1, d5)


def test_language_paraphrases_grow_with_the_level(libero_env):
    clean_text = libero_env.task_description
    texts = []
    for level in range(6):
        wrapper = perturb(libero_env, "language", level=level, seed=0)
        wrapper.episode = 1
        texts.append(wrapper.get_wrapper_attr("task_description"))
    assert texts[0] == clean_text
    assert len(set(texts)) == 6
    assert len(texts[5]) > len(texts[3]) > len(clean_text) * 0.8
    again = perturb(libero_env, "language", level=4, seed=0)
    again.episode = 1
    assert again.get_wrapper_attr("task_description") == texts[4]


def test_bad_perturbation_settings_are_refused(libero_env):
    with pytest.raises(ValueError, match="unknown perturbation 'fog'"):
        perturb(libero_env, "fog", level=1)
    with pytest.raises(ValueError, match=r"level must be in 0..5, got 6"):
        perturb(libero_env, "camera", level=6)
    with pytest.raises(ValueError, match="noise kind must be one of"):
        SensorNoisePerturbation(libero_env, level=1, kind="rain")


@pytest.mark.parametrize("name", ["camera", "layout"])
def test_perturbations_are_reapplied_after_hard_resets(name):
    """A hard reset rebuilds the MuJoCo model from XML, dropping model changes. (It runs after
    the tests on the shared env: building and closing a second LIBERO env disturbs its renderer.)"""
    env = make_libero(hard_reset=True)
    try:
        clean = reset_at(env)
        wrapper = perturb(env, name, level=3, seed=1)
        first, second = reset_at(wrapper), reset_at(wrapper)
        assert differs(first, clean, "image") and differs(second, clean, "image") and differs(first, second, "image")
        assert not differs(reset_at(perturb(env, name, level=3, seed=1)), first, "image")
        # level 0 is the clean env again (for layout: built from the clean task file again)
        assert not differs(reset_at(perturb(env, name, level=0)), clean, "image")
    finally:
        env.close()


def eval_args(name: str, output: Path) -> list[str]:
    return [
        "--policy.type=gaussianwam_fastwam",
        "--policy.preset=tiny",
        "--policy.device=cpu",
        "--env.type=libero_perturbed",
        "--env.task=libero_object",
        "--env.task_ids=[0]",
        f"--env.perturbation={name}",
        "--env.level=2",
        "--env.episode_length=3",
        "--env.observation_height=64",
        "--env.observation_width=64",
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        f"--output_dir={output}",
    ]


def test_lerobot_eval_cli_runs_a_perturbed_episode(tmp_path):
    run = subprocess.run(
        [str(BIN / "lerobot-eval"), *eval_args("camera", tmp_path / "camera")],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    info = json.loads((tmp_path / "camera" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1


def test_lerobot_eval_runs_every_dimension(tmp_path, monkeypatch):
    """lerobot-eval's own entry (in this process, to pay the imports once) on one short
    episode of each of the other dimensions."""
    from lerobot.scripts.lerobot_eval import eval_main

    for name in sorted(set(PERTURBATIONS) - {"camera"}):
        monkeypatch.setattr(sys, "argv", ["lerobot-eval", *eval_args(name, tmp_path / name)])
        eval_main()
        info = json.loads((tmp_path / name / "eval_info.json").read_text())
        assert info["overall"]["n_episodes"] == 1, name


def test_lerobot_eval_names_a_bad_perturbation_flag():
    run = subprocess.run(
        [str(BIN / "lerobot-eval"), "--policy.path=unused", "--env.type=libero_perturbed", "--env.perturbation=wind"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode != 0
    assert (
        "ConfigError: --env.perturbation='wind' is not one of ['background', 'camera', 'language', 'layout', "
        "'light', 'noise', 'robot']"
    ) in run.stdout + run.stderr
