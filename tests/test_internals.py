"""The private names of the pinned lerobot, robosuite and hf-libero the package reaches
(through lerobot_internals.py, envs/robosuite_internals.py and envs/libero_internals.py) are
all there: when a new version moves one, this fails naming it."""

import importlib
import types

import pytest

import lerobot_gaussianwam  # noqa: F401  (LIBERO offline set-up)
from lerobot_gaussianwam import lerobot_internals
from lerobot_gaussianwam.lerobot_internals import (
    LEROBOT_PRIVATE_NAMES,
    LIBERO_ENV_PRIVATE_ATTRIBUTES,
    libero_suite,
    missing_private_setters,
)


def test_the_private_names_of_lerobot_this_package_reaches_exist():
    missing = []
    for module_name, owner, attribute in LEROBOT_PRIVATE_NAMES:
        module = importlib.import_module(module_name)
        holder = module if owner is None else getattr(module, owner, None)
        if holder is None or not hasattr(holder, attribute):
            missing.append(f"{module_name}.{owner + '.' if owner else ''}{attribute}")
    assert not missing, f"lerobot no longer has {missing}: mend lerobot_gaussianwam/lerobot_internals.py"


def test_the_private_attributes_lerobot_sets_on_a_config_are_still_set_under_their_names(monkeypatch):
    assert missing_private_setters() == []
    renamed = (("lerobot.policies.factory", "make_policy", "_dataset_meta_at_run_time"),)
    monkeypatch.setattr(lerobot_internals, "LEROBOT_PRIVATE_SETTERS", renamed)
    assert missing_private_setters() == ["lerobot.policies.factory.make_policy sets no _dataset_meta_at_run_time"]


def test_a_libero_env_has_the_attributes_the_wrappers_reach_and_robosuite_its_raw_mujoco():
    import mujoco
    from lerobot.envs.libero import LiberoEnv

    from lerobot_gaussianwam.envs.robosuite_internals import fresh_observations, mujoco_data, mujoco_model
    from lerobot_gaussianwam.lerobot_internals import build_libero_env, libero_task_env

    env = LiberoEnv(
        libero_suite("libero_object"),
        0,
        "libero_object",
        obs_type="pixels_agent_pos",
        observation_width=32,
        observation_height=32,
    )
    try:
        missing = [a for a in LIBERO_ENV_PRIVATE_ATTRIBUTES if not hasattr(env, a)]
        assert not missing, (
            f"lerobot's LiberoEnv no longer has {missing}: mend lerobot_gaussianwam/lerobot_internals.py"
        )
        build_libero_env(env)
        sim = libero_task_env(env).sim
        assert isinstance(mujoco_model(sim), mujoco.MjModel) and isinstance(mujoco_data(sim), mujoco.MjData)
        assert "robot0_eef_pos" in fresh_observations(libero_task_env(env))
    finally:
        env.close()


def test_hf_libero_finds_its_assets_through_the_cache_the_offline_setup_fills():
    import libero.libero as libero_paths

    from lerobot_gaussianwam.envs.libero_internals import ASSETS_CACHE, assets_lookup_reads_the_cache

    assert assets_lookup_reads_the_cache(libero_paths)
    assert libero_paths.get_assets_path() == getattr(libero_paths, ASSETS_CACHE)


def test_an_hf_libero_without_the_asset_cache_is_named_not_skipped(tmp_path):
    from lerobot_gaussianwam.envs.libero_internals import point_assets

    moved = types.ModuleType("libero.libero")
    moved.__file__ = str(tmp_path / "__init__.py")
    with pytest.raises(RuntimeError, match=r"^hf-libero's libero.libero has no _assets_path_cache any more: mend "):
        point_assets(moved, tmp_path)


def test_fastwams_loaders_are_put_back_after_the_tiny_build_and_a_moved_one_is_named(monkeypatch):
    from lerobot.policies.fastwam import modeling_fastwam

    from lerobot_gaussianwam.lerobot_internals import FASTWAM_LOADERS, fastwam_loaders_replaced

    originals = [getattr(modeling_fastwam, name) for name in FASTWAM_LOADERS]
    with fastwam_loaders_replaced({"build_wan_tokenizer": len}):
        assert modeling_fastwam.build_wan_tokenizer is len
    assert [getattr(modeling_fastwam, name) for name in FASTWAM_LOADERS] == originals
    monkeypatch.delattr(modeling_fastwam, "build_wan_tokenizer")
    with pytest.raises(RuntimeError, match=r"^lerobot's modeling_fastwam has no \['build_wan_tokenizer'\] any more"):
        with fastwam_loaders_replaced({"build_wan_tokenizer": len}):
            pass
