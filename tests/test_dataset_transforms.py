"""lerobot's dataset image transforms under distillation: photometric ones train, ones that
move pixels are refused before the policy is built, naming the transform."""

import json

import draccus
import pytest
from lerobot.configs.train import TrainPipelineConfig
from lerobot.transforms import ImageTransformsConfig

from lerobot_gaussianwam.config_errors import ConfigError
from lerobot_gaussianwam.distillation.dataset_transforms import check_dataset_image_transforms

COLOUR_ONLY = {
    "brightness": {"type": "ColorJitter", "kwargs": {"brightness": [0.8, 1.2]}},
    "sharpness": {"type": "SharpnessJitter", "kwargs": {"sharpness": [0.5, 1.5]}},
}
REFUSAL = (
    r"^--dataset.image_transforms would move the images inside the dataset, where their Gaussian targets cannot "
    r"follow: affine \(RandomAffine\). Keep only ColorJitter and SharpnessJitter"
)


def test_lerobots_default_transforms_are_refused_for_their_affine_and_colour_alone_passes():
    with pytest.raises(ConfigError, match=REFUSAL):
        check_dataset_image_transforms(ImageTransformsConfig(enable=True))
    parsed = draccus.parse(ImageTransformsConfig, args=["--enable=true", f"--tfs={json.dumps(COLOUR_ONLY)}"])
    check_dataset_image_transforms(parsed)  # the way out the error gives parses and passes
    check_dataset_image_transforms(ImageTransformsConfig(enable=False))
    unweighted = ImageTransformsConfig(enable=True)
    unweighted.tfs["affine"].weight = 0.0
    check_dataset_image_transforms(unweighted)


def test_lerobot_train_with_a_moving_dataset_transform_stops_before_the_policy_is_built(tabletop_root, tmp_path):
    from lerobot.scripts.lerobot_train import train

    config = draccus.parse(
        TrainPipelineConfig,
        args=[
            "--policy.type=gaussianwam_fastwam",
            "--policy.preset=tiny",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            "--dataset.repo_id=local/tabletop",
            f"--dataset.root={tabletop_root}",
            "--dataset.image_transforms.enable=true",
            f"--output_dir={tmp_path / 'run'}",
            "--steps=1",
            "--batch_size=2",
            "--num_workers=0",
            "--wandb.enable=false",
        ],
    )
    with pytest.raises(ConfigError, match=REFUSAL):
        train(config)
    assert not (tmp_path / "run" / "checkpoints").exists()
