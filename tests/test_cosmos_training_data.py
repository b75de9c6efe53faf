"""Cosmos Policy's LIBERO training data: the original's HDF5 files converted to a LeRobotDataset
with per-episode rollout and success flags, a failure's value target, the recipe's mix of
sample kinds and their weights."""

import io
import math
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from lerobot_gaussianwam.policies.cosmos_policy import latent_layout as L
from lerobot_gaussianwam.policies.cosmos_policy.configuration_cosmos_policy import CosmosConfig
from lerobot_gaussianwam.policies.cosmos_policy.modeling_cosmos_policy import CosmosPolicy
from lerobot_gaussianwam.policies.cosmos_policy.original_data import (
    CosmosDataConfig,
    CosmosDatasetArgs,
    convert_cosmos_data,
    instruction_from_file_name,
    main,
)
from lerobot_gaussianwam.policies.cosmos_policy.processor_cosmos_policy import CosmosValueStep
from lerobot_gaussianwam.policies.cosmos_policy.rollouts import (
    DEMONSTRATION,
    FAILURE_ROLLOUT,
    SAMPLE_KIND_KEY,
    SAMPLE_WEIGHT_KEY,
    SUCCESS_ROLLOUT,
    UNKNOWN,
    episode_kinds,
    kind_frames,
    kind_weights,
)
from test_cosmos_policy import features, training_batch

SIZE = 16
QUARTER_TURN = (0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4))  # x y z w: 90 degrees about z


def frames(length: int, seed: int) -> np.ndarray:  # [T, SIZE, SIZE, 3]: the left half bright
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 60, (length, SIZE, SIZE, 3), dtype=np.uint8)
    images[:, :, : SIZE // 2] += 180
    return images


def proprio(length: int) -> np.ndarray:  # [T, 9]: gripper (2), eef pos (3), eef quat (4)
    t = np.arange(length, dtype=np.float32)[:, None]
    return np.concatenate(
        [np.full((length, 2), 0.04), 0.01 * t + [0.1, 0.2, 0.3], np.tile(QUARTER_TURN, (length, 1))], axis=1
    ).astype(np.float32)


def jpeg_frames(images: np.ndarray) -> list[np.ndarray]:
    out = []
    for image in images:
        buffer = io.BytesIO()
        Image.fromarray(image).save(buffer, format="JPEG", quality=95)
        out.append(np.frombuffer(buffer.getvalue(), dtype=np.uint8))
    return out


def write_images(group, key: str, images: np.ndarray, jpeg: bool) -> None:
    import h5py

    if jpeg:
        data = group.create_dataset(f"{key}_jpeg", (len(images),), dtype=h5py.vlen_dtype(np.dtype("uint8")))
        for t, encoded in enumerate(jpeg_frames(images)):
            data[t] = encoded
    else:
        group.create_dataset(key, data=images)


def write_original_data(root: Path) -> Path:
    """Two demonstrations of one task (raw images; JPEG), a successful and a failed rollout,
    and the instructions' T5 embeddings, laid out as nvidia/LIBERO-Cosmos-Policy lays them."""
    import h5py

    demos = root / "success_only" / "libero_object_no_noops_rerendered"
    demos.mkdir(parents=True)
    with h5py.File(demos / "KITCHEN_SCENE3_pick_up_the_bowl_demo.hdf5", "w") as f:
        for index, (length, jpeg) in {0: (20, False), 2: (18, True)}.items():
            demo = f.create_group(f"data/demo_{index}")
            write_images(demo.create_group("obs"), "agentview_rgb", frames(length, index), jpeg)
            write_images(demo["obs"], "eye_in_hand_rgb", frames(length, 10 + index), jpeg)
            demo.create_dataset("actions", data=np.full((length, 7), 0.1 * index, dtype=np.float32))
            demo.create_dataset("robot_states", data=proprio(length))
    with open(demos / "t5_embeddings.pkl", "wb") as f:
        pickle.dump({"pick up the bowl": torch.arange(32, dtype=torch.bfloat16).reshape(1, 4, 8)}, f)
    episodes = root / "all_episodes"
    episodes.mkdir()
    for number, success in enumerate((True, False)):
        name = f"episode_data--suite=libero_object--2026_01_01-00_00_00--task=0--ep={number}--success={success}--regen_demo.hdf5"
        with h5py.File(episodes / name, "w") as f:
            write_images(f, "primary_images", frames(20, 20 + number), jpeg=True)
            write_images(f, "wrist_images", frames(20, 30 + number), jpeg=False)
            f.create_dataset("actions", data=np.zeros((20, 7), dtype=np.float32))
            f.create_dataset("proprio", data=proprio(20))
            f.attrs["task_description"] = "pick up the bowl"
            f.attrs["success"] = success
    return root


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    source = write_original_data(tmp_path_factory.mktemp("original"))
    output = tmp_path_factory.mktemp("converted") / "libero_cosmos"
    meta = convert_cosmos_data(
        CosmosDataConfig(source=str(source), dataset=CosmosDatasetArgs(root=output), use_videos=False)
    )
    return source, output, meta


def test_the_study_counts_the_episodes_that_complete_their_task(converted):
    from lerobot_gaussianwam.study.stages.data import completed

    _, output, _ = converted
    # two successful demonstrations and a successful rollout; the failed rollout does not count
    assert completed(output) == {"episodes": 4, "completed": 3}
    with pytest.raises(
        ValueError, match=r"^.*/missing holds no recording \(no meta/info.json\): record it again, or fix "
    ):
        completed(output.parent / "missing")


def test_the_instruction_is_the_file_name_after_its_scene_as_the_original_reads_it():
    assert instruction_from_file_name("KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5") == "turn on the stove"
    assert instruction_from_file_name("pick_up_the_bowl_demo.hdf5") == "pick up the bowl"


def test_every_episode_is_converted_with_lerobots_libero_features_and_its_flags(converted):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    _, output, meta = converted
    assert (meta.total_episodes, meta.total_frames) == (4, 20 + 18 + 20 + 20)
    dataset = LeRobotDataset("local/libero_cosmos", root=output)
    starts = [0, 20, 38, 58]
    flags = [(dataset[i]["episode.rollout"].item(), dataset[i]["episode.success"].item()) for i in starts]
    assert flags == [(0.0, 1.0), (0.0, 1.0), (1.0, 1.0), (1.0, 0.0)]  # two demonstrations, a success, a failure
    assert {dataset[i]["task"] for i in starts} == {"pick up the bowl"}
    first = dataset[0]
    # lerobot's images are the mirror of the original's (the cameras' views): the bright half is now on the right
    image = (first["observation.images.image"] * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()
    np.testing.assert_array_equal(image, frames(20, 0)[0][:, ::-1])
    jpeg = (dataset[20]["observation.images.image"] * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()
    decoded = np.asarray(Image.open(io.BytesIO(jpeg_frames(frames(18, 2))[0].tobytes())).convert("RGB"))
    np.testing.assert_array_equal(jpeg, decoded[:, ::-1])  # decoded from JPEG, then mirrored
    # lerobot's 8-D state: eef position, axis-angle, gripper qpos
    torch.testing.assert_close(
        first["observation.state"], torch.tensor([0.1, 0.2, 0.3, 0.0, 0.0, math.pi / 2, 0.04, 0.04]), rtol=0, atol=1e-5
    )
    torch.testing.assert_close(dataset[21]["action"], torch.full((7,), 0.2))


def test_the_instructions_embeddings_come_along_as_safetensors(converted):
    from safetensors.torch import load_file

    embeddings = load_file(converted[1] / "t5_embeddings.safetensors")
    torch.testing.assert_close(embeddings["pick up the bowl"], torch.arange(32.0).reshape(4, 8))


def test_a_failed_rollouts_value_is_minus_one_throughout_and_each_kind_is_weighted_to_the_recipe(converted):
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.processor import TransitionKey

    from lerobot_gaussianwam.policies.cosmos_policy.processor_cosmos_policy import episode_ends

    meta = LeRobotDatasetMetadata("local/libero_cosmos", root=converted[1])
    kinds = episode_kinds(meta)
    assert kinds.tolist() == [DEMONSTRATION, DEMONSTRATION, SUCCESS_ROLLOUT, FAILURE_ROLLOUT]
    counts = kind_frames(meta, kinds)
    assert counts.tolist() == [38, 0, 20, 20]
    weights = kind_weights(counts, demonstration_prob=0.5, success_rollout_prob=0.5)
    torch.testing.assert_close(weights, torch.tensor([0.5 * 78 / 38, 0.5 * 78 / 38, 0.25 * 78 / 20, 0.25 * 78 / 20]))
    step = CosmosValueStep(
        offset=16, gamma=0.99, episode_ends=episode_ends(meta), episode_kinds=kinds, kind_weights=weights
    )
    unread = CosmosValueStep(episode_ends=episode_ends(meta), episode_kinds=torch.tensor([0, 0, 2, UNKNOWN]))
    with pytest.raises(
        ValueError,
        match=r"^episodes \[3\] were not in the dataset's data files when the processors "
        r"were made: their rollout and success flags are unknown$",
    ):
        unread({TransitionKey.COMPLEMENTARY_DATA: {"index": torch.tensor([60]), "episode_index": torch.tensor([3])}})
    index = torch.tensor([0, 19, 38, 58, 77])
    episode = torch.tensor([0, 0, 2, 3, 3])
    out = step({TransitionKey.COMPLEMENTARY_DATA: {"index": index, "episode_index": episode}})[
        TransitionKey.COMPLEMENTARY_DATA
    ]
    torch.testing.assert_close(out[L.VALUE_KEY], torch.tensor([2 * 0.99**3 - 1, 1.0, 2 * 0.99**3 - 1, -1.0, -1.0]))
    assert out[SAMPLE_KIND_KEY].tolist() == [
        DEMONSTRATION,
        DEMONSTRATION,
        SUCCESS_ROLLOUT,
        FAILURE_ROLLOUT,
        FAILURE_ROLLOUT,
    ]
    torch.testing.assert_close(out[SAMPLE_WEIGHT_KEY], weights[out[SAMPLE_KIND_KEY]])
    restored = CosmosValueStep(**step.get_config())
    restored.load_state_dict(step.state_dict())
    assert torch.equal(restored.episode_kinds, kinds) and torch.equal(restored.kind_weights, weights)


def test_failed_demonstrations_train_as_demonstrations_and_a_mix_that_excludes_all_data_is_refused(caplog):
    # a scripted recording that missed its goal: value -1, but weighted and sampled as a demonstration
    torch.testing.assert_close(kind_weights(torch.tensor([9, 1, 0, 0]), 0.5, 0.5), torch.tensor([1.0, 1.0, 0.0, 0.0]))
    with pytest.raises(
        ValueError,
        match=r"^the sampling probabilities give no weight to what this dataset holds "
        r"\(demonstrations\)$",
    ):
        kind_weights(torch.tensor([10, 0, 0, 0]), 0.0, 0.5)
    # no successful rollouts: the recipe's 0.5 and 0.25 renormalised to 2/3 and 1/3, on a few failed rollouts
    weights = kind_weights(torch.tensor([990, 0, 0, 10]), 0.5, 0.5)
    torch.testing.assert_close(weights, torch.tensor([2 / 3 * 1000 / 990, 2 / 3 * 1000 / 990, 0.0, 1 / 3 * 1000 / 10]))
    assert "weights the failed rollouts (10 of 1000 frames) by 33.3: a few frames carry 33% of the loss" in caplog.text


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    # 64 px: the sample kinds do not depend on the image size, and it keeps each forward short
    return CosmosPolicy(
        CosmosConfig(preset="tiny", device="cpu", image_size=64, image_augmentation=False, **features())
    ).train()


def losses(policy, kind: int, weight: float = 1.0) -> tuple[float, dict]:
    batch = {**training_batch(), SAMPLE_KIND_KEY: torch.full((2,), kind), SAMPLE_WEIGHT_KEY: torch.full((2,), weight)}
    torch.manual_seed(1)
    loss, metrics = policy.forward(batch)
    return loss.item(), metrics


def test_rollout_samples_generate_the_future_from_a_clean_action_or_only_the_value(policy):
    policy.config.rollout_world_model_prob = 1.0
    _, world_model = losses(policy, SUCCESS_ROLLOUT)
    assert world_model["loss_action"] == 0.0 and world_model["loss_future_image"] > 0 and world_model["loss_value"] > 0
    policy.config.rollout_world_model_prob = 0.0
    _, value = losses(policy, FAILURE_ROLLOUT)
    assert value["loss_action"] == value["loss_future_image"] == value["loss_future_proprio"] == 0.0
    assert value["loss_value"] > 0
    single, demonstration = losses(policy, DEMONSTRATION)
    assert min(demonstration["loss_action"], demonstration["loss_future_image"], demonstration["loss_value"]) > 0
    policy.config.rollout_world_model_prob = 0.5
    double, _ = losses(policy, DEMONSTRATION, weight=2.0)
    assert double == pytest.approx(2 * single, rel=1e-6)  # a sample's weight scales its loss


def test_a_source_without_demonstrations_is_refused_in_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([f"--source={tmp_path}", f"--dataset.root={tmp_path / 'out'}"])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.strip() == (
        f"lerobot-gaussianwam-cosmos-data: {tmp_path} has no success_only/ directory of demonstrations"
    )
    assert not (tmp_path / "out").exists()
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    with pytest.raises(SystemExit):
        main(["--source=nvidia/not-downloaded", f"--dataset.root={mine}"])  # refused before the Hub is asked
    assert capsys.readouterr().err.startswith(f"lerobot-gaussianwam-cosmos-data: --dataset.root={mine} already exists")
    assert (mine / "notes.txt").read_text() == "keep"
