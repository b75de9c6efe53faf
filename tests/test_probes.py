"""The study's measurements: token capture, the linear depth probe, the class vote, the
token classes and the open-loop chunk error."""

from types import SimpleNamespace

import pytest
import torch

from lerobot_gaussianwam.study.open_loop import (
    chunk_error,
    donor_frame,
    observation_batch,
    Episode,
    open_loop_errors,
    same_step_errors,
    state_nearest_errors,
    with_images,
)
from lerobot_gaussianwam.study.probes import (
    capture_observation_tokens,
    depth_probe,
    depth_scores,
    balanced_subsample,
    knn_accuracy,
    token_classes,
)
from lerobot_gaussianwam.study.stages.probe import body_class
from lerobot_gaussianwam.study.stages.train import logged_losses
from lerobot_gaussianwam.gaussian_field.layout import TokenLayout


def test_a_linear_depth_is_recovered_exactly_and_scored_on_other_tokens():
    g = torch.Generator().manual_seed(0)
    weight = torch.randn(8, generator=g)
    train, test = torch.randn(500, 8, generator=g), torch.randn(200, 8, generator=g)
    depth = lambda x: 2.0 + 0.1 * (x @ weight)  # noqa: E731
    scores = depth_probe(train, depth(train), test, depth(test), ridge=1e-8)
    assert scores["r2"] == pytest.approx(1.0, abs=1e-6)
    assert scores["abs_rel"] == pytest.approx(0.0, abs=1e-6)


def test_tokens_unrelated_to_depth_score_no_better_than_the_mean():
    g = torch.Generator().manual_seed(1)
    train, test = torch.randn(2000, 4, generator=g), torch.randn(2000, 4, generator=g)
    scores = depth_probe(train, torch.rand(2000, generator=g) + 1, test, torch.rand(2000, generator=g) + 1)
    assert -0.02 < scores["r2"] < 0.005


def test_depth_scores_are_r2_and_the_mean_relative_error():
    depth = torch.tensor([1.0, 2.0, 3.0, 4.0])
    scores = depth_scores(depth * 1.1, depth)
    # residual sum (0.1^2)(1+4+9+16) = 0.3, total sum 5: R^2 = 1 - 0.06
    assert scores["r2"] == pytest.approx(0.94)
    assert scores["abs_rel"] == pytest.approx(0.1)


def test_depth_scores_refuse_depths_that_are_not_positive():
    with pytest.raises(ValueError, match="depth must be positive"):
        depth_scores(torch.ones(3), torch.tensor([1.0, 0.0, 2.0]))


def test_the_probe_refuses_features_and_targets_of_different_lengths():
    with pytest.raises(ValueError, match=r"features must be \[N, D\] and targets \[N\], got \[5, 3\] and \[4\]"):
        depth_probe(torch.ones(5, 3), torch.ones(4), torch.ones(2, 3), torch.ones(2))


def test_the_class_vote_follows_the_nearest_training_tokens():
    train = torch.tensor([[1.0, 0.0], [0.9, 0.1], [0.0, 1.0], [0.1, 0.9]])
    labels = torch.tensor([0, 0, 1, 1])
    test = torch.tensor([[1.0, 0.05], [0.05, 1.0], [0.95, 0.0]])
    assert knn_accuracy(train, labels, test, torch.tensor([0, 1, 0]), k=2) == 1.0
    assert knn_accuracy(train, labels, test, torch.tensor([0, 0, 0]), k=2) == pytest.approx(2 / 3)
    # votes are 0, 1, 0: class 0 gets 1 of its 2 right, class 1 none of its 1 -> (1/2 + 0) / 2
    assert knn_accuracy(train, labels, test, torch.tensor([0, 0, 1]), k=2) == pytest.approx(0.25)


def test_a_balanced_subsample_gives_small_classes_all_they_have():
    labels = torch.tensor([0] * 100 + [1] * 3 + [2] * 50)
    chosen = balanced_subsample(labels, 30)
    counts = torch.bincount(labels[chosen], minlength=3).tolist()
    assert counts == [13, 3, 14] or counts == [14, 3, 13]
    assert len(set(chosen.tolist())) == 30


def test_token_classes_take_each_cells_majority_in_the_layouts_tiling():
    layout = TokenLayout("two", frames=((1, 0),), view_tokens=(2, 2), cameras=("a", "b"))
    class_map = torch.full((1, 2, 4, 4), -1)
    class_map[0, 0, :, :2] = 3  # view 0: class 3 on its left half, nothing on the right
    class_map[0, 1] = 1  # view 1: class 1, with a class-2 pixel in its top-left cell's minority
    class_map[0, 1, 0, 0] = 2
    tokens = token_classes(class_map, layout, num_classes=4)
    # view 1 tiles first (frames=((1, 0),)), then view 0
    assert tokens.tolist() == [[[[1, 1, 3, -1], [1, 1, 3, -1]]]]


def test_token_classes_refuse_a_view_count_the_layout_does_not_have():
    layout = TokenLayout("one", frames=((0,),), view_tokens=(2, 2))
    with pytest.raises(ValueError, match=r"class_map must be \[B, 1, H, W\], got \[1, 2, 4, 4\]"):
        token_classes(torch.zeros(1, 2, 4, 4, dtype=torch.long), layout, 2)


def test_captured_tokens_are_the_layers_current_observation_and_do_not_depend_on_the_noise():
    from test_gaussianwam_fastwam import tiny_config, training_batch

    from lerobot_gaussianwam.policies.gaussianwam_fastwam.modeling_gaussianwam_fastwam import GaussianWamFastWamPolicy

    torch.manual_seed(0)
    policy = GaussianWamFastWamPolicy(tiny_config(lambda_g=0.0))  # probed like the undistilled arm
    batch = training_batch()
    seen = {}

    def keep(_module, _inputs, output):
        seen["video"] = output["video"]

    handle = policy.model.mot.layers[1].register_forward_hook(keep)
    torch.manual_seed(1)
    first = capture_observation_tokens(policy, batch, [0, 1])
    handle.remove()
    torch.manual_seed(2)
    again = capture_observation_tokens(policy, batch, [0, 1])
    assert first[1].shape == (2, 1, 7, 14, 32)
    assert torch.equal(first[1], seen["video"][:, :98].reshape(2, 1, 7, 14, 32))
    assert torch.equal(first[0], again[0]) and torch.equal(first[1], again[1])


def test_chunk_error_compares_the_steps_the_episode_still_has():
    predicted = torch.zeros(4, 2)
    truth = torch.tensor([[1.0, -1.0], [0.5, 0.5]])  # the episode ends two steps later
    assert chunk_error(predicted, truth) == pytest.approx(0.75)


def test_chunk_error_refuses_an_episode_with_no_actions_left():
    with pytest.raises(ValueError, match="no recorded action to compare the chunk with"):
        chunk_error(torch.zeros(4, 2), torch.zeros(0, 2))


def test_each_frames_donor_is_the_same_step_of_the_next_episode():
    bounds = [(0, 10), (10, 16), (16, 30)]  # episodes of 10, 6 and 14 frames
    assert donor_frame(bounds, 0, 3) == 13
    assert donor_frame(bounds, 0, 8) == 15  # the next episode is shorter: its last frame
    assert donor_frame(bounds, 1, 5) == 21
    assert donor_frame(bounds, 2, 12) == 9  # the last episode's donor is the first


def test_one_episode_has_no_other_to_take_images_from():
    with pytest.raises(
        ValueError, match=r"^showing a frame the images of another episode needs a dataset of at least two"
    ):
        donor_frame([(0, 10)], 0, 3)


def _episode(task, states, actions):
    return Episode(task, torch.tensor(states)[:, None], torch.tensor(actions)[:, None])


def test_the_image_blind_predictor_plays_what_followed_the_nearest_state_of_the_same_task():
    train = [
        _episode("pick", [0.0, 1.0, 2.0, 3.0], [10.0, 11.0, 12.0, 13.0]),
        _episode("pick", [10.0, 11.0], [50.0, 51.0]),
        _episode("place", [1.0, 2.0], [-5.0, -5.0]),
    ]
    heldout = [_episode("pick", [1.2, 10.4, 2.9], [11.0, 50.0, 13.0]), _episode("place", [3.0], [-5.0])]
    errors = state_nearest_errors(train, heldout, horizon=2, frame_stride=1)
    assert [(e.episode, e.frame) for e in errors] == [(0, 0), (0, 1), (0, 2), (1, 0)]
    # 1.2 -> pick's frame 1: plays 11, 12 against 11, 50; 10.4 -> the second pick episode's frame 0: 50, 51
    # against 50, 13; 2.9 -> frame 3, whose episode has one action left; 3.0 looks among "place" frames only
    assert [e.error for e in errors] == pytest.approx([19.0, 19.0, 0.0, 0.0])


class _Episodes:
    """A dataset of 3 episodes of 4 frames, as open_loop_errors reads a LeRobotDataset; action = episode index."""

    def __init__(self):
        self.meta = SimpleNamespace(episodes={"dataset_from_index": [0, 4, 8], "dataset_to_index": [4, 8, 12]})
        self.hf_dataset = {"action": [torch.full((2,), float(i // 4)) for i in range(12)]}

    def __getitem__(self, index):
        return {"observation.state": torch.zeros(2), "task": "pick"}


class _StillPolicy:  # plays 0 for 3 steps whatever it sees
    def eval(self):
        return self

    def predict_action_chunk(self, batch):
        return torch.zeros(1, 3, 2)


def test_the_open_loop_scores_only_the_first_episodes_when_told():
    def identity(batch):
        return batch

    every = open_loop_errors(_StillPolicy(), identity, identity, _Episodes(), frame_stride=2)
    first_two = open_loop_errors(_StillPolicy(), identity, identity, _Episodes(), frame_stride=2, episodes=2)
    assert [(e.episode, e.frame, e.error) for e in every] == [
        (0, 0, 0.0),
        (0, 2, 0.0),
        (1, 0, 1.0),
        (1, 2, 1.0),
        (2, 0, 2.0),
        (2, 2, 2.0),
    ]
    assert first_two == every[:4]


def test_the_same_step_replay_averages_what_followed_the_same_step_of_each_training_episode_of_the_task():
    train = [
        _episode("pick", [0.0] * 4, [10.0, 11.0, 12.0, 13.0]),
        _episode("pick", [0.0] * 2, [20.0, 21.0]),
        _episode("place", [0.0] * 2, [-5.0, -5.0]),
    ]
    heldout = [_episode("pick", [9.0] * 3, [11.0, 12.0, 13.0]), _episode("place", [9.0], [-5.0])]
    errors = same_step_errors(train, heldout, horizon=2, frame_stride=1)
    assert [(e.episode, e.frame) for e in errors] == [(0, 0), (0, 1), (0, 2), (1, 0)]
    # step 0: 10, 11 and 20, 21 against 11, 12 -> (1 + 9) / 2; step 1: 11, 12 against 12, 13 and the
    # shorter episode's last action 21 against 12 -> (1 + 9) / 2; step 2: 12, 13 and 21 against 13
    assert [e.error for e in errors] == pytest.approx([5.0, 5.0, 4.5, 0.0])


@pytest.mark.parametrize("predictor", [state_nearest_errors, same_step_errors])
def test_the_baselines_need_training_episodes_of_each_held_out_task(predictor):
    with pytest.raises(ValueError, match=r"^no training episode of the held-out task 'place' to look up$"):
        predictor([_episode("pick", [0.0, 1.0], [0.0, 0.0])], [_episode("place", [0.0], [0.0])], horizon=2)


@pytest.mark.parametrize("predictor", [state_nearest_errors, same_step_errors])
def test_the_baselines_refuse_empty_chunks(predictor):
    with pytest.raises(ValueError, match=r"^horizon and frame_stride must be >= 1, got 0 and 8$"):
        predictor([_episode("pick", [0.0], [0.0])], [_episode("pick", [0.0], [0.0])], horizon=0)


def test_a_frame_shown_other_images_keeps_its_state_task_and_action():
    item = {
        "observation.images.image": torch.full((3, 2, 2), 0.5),
        "observation.images.wrist": torch.full((3, 2, 2), 0.25),
        "observation.state": torch.ones(8),
        "action": torch.ones(7),
        "task": "pick",
    }
    donor = {**item, "observation.images.image": torch.ones(3, 2, 2), "observation.images.wrist": torch.zeros(3, 2, 2)}
    donor["observation.state"] = torch.zeros(8)
    swapped, black = with_images(item, donor), with_images(item, None)
    assert torch.equal(swapped["observation.images.image"], torch.ones(3, 2, 2))
    assert torch.equal(swapped["observation.images.wrist"], torch.zeros(3, 2, 2))
    assert torch.equal(black["observation.images.image"], torch.zeros(3, 2, 2))
    for shown in (swapped, black):
        assert torch.equal(shown["observation.state"], torch.ones(8)) and shown["task"] == "pick"
    assert torch.equal(item["observation.images.image"], torch.full((3, 2, 2), 0.5))  # the frame itself is kept


def test_a_dataset_frame_becomes_an_observation_batch_without_its_action():
    item = {
        "observation.state": torch.ones(8),
        "observation.images.image": torch.zeros(3, 4, 4),
        "action": torch.ones(7),
        "index": torch.tensor(5),
        "task": "pick",
    }
    batch = observation_batch(item)
    assert sorted(batch) == ["observation.images.image", "observation.state", "task"]
    assert batch["observation.state"].shape == (1, 8) and batch["task"] == ["pick"]


@pytest.mark.parametrize(
    ("body", "expected"),
    [
        ("alphabet_soup_1_main", "alphabet_soup"),
        ("basket_1", "basket"),
        ("robot0_link3", "robot"),
        ("gripper0_leftfinger", "robot"),
        ("main_table", "table"),
        ("world", "room"),
        ("floor", "room"),
    ],
)
def test_bodies_group_into_object_classes(body, expected):
    assert body_class(body) == expected


def test_the_training_losses_are_read_from_lerobot_trains_log():
    log = "INFO step:10 smpl:40 ep:1 epch:0.05 loss:2.462 grdn:1.2\nINFO step:20 loss:1.5e-1 grdn:0.9"
    assert logged_losses(log) == [2.462, 0.15]


@pytest.mark.parametrize(
    ("flags", "expected"),
    [
        ({}, {"loss_sem": 0.01, "loss_depth": 0.01, "loss_alpha": 0.005}),
        ({"lambda_g": 2.0, "use_depth_loss": False}, {"loss_sem": 0.02, "loss_depth": 0.0, "loss_alpha": 0.01}),
        ({"distill_mode": "direct_2d"}, {"loss_sem": 0.01, "loss_depth": 0.01, "loss_alpha": 0.0}),
    ],
)
def test_the_report_weighs_each_term_as_the_trained_policy_did(tmp_path, flags, expected):
    from lerobot_gaussianwam.policies.gaussianwam_fastwam.configuration_gaussianwam_fastwam import (
        GaussianWamFastWamConfig,
    )
    from lerobot_gaussianwam.study.report import term_weights

    GaussianWamFastWamConfig(preset="tiny", device="cpu", **flags).save_pretrained(tmp_path)
    assert term_weights(tmp_path / "config.json") == pytest.approx(expected)
