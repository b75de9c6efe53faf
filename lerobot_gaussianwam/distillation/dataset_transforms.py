"""lerobot's dataset image transforms and the cached targets.

``--dataset.image_transforms`` runs inside the dataset, per frame, before any
processor, with parameters no later step can know; a transform that moves pixels
there would train every target on a pixel its token no longer sees. Colour and
sharpness leave every pixel where it is and stay allowed; anything else is refused
before the policy is built.
"""

from __future__ import annotations

from typing import Any

from ..config_errors import ConfigError

# lerobot's transform types that change pixel values in place (``lerobot.transforms``).
PHOTOMETRIC_TRANSFORMS = ("ColorJitter", "SharpnessJitter")


def check_dataset_image_transforms(image_transforms: Any | None) -> None:
    """Refuse ``image_transforms`` (lerobot's ``ImageTransformsConfig``) when it is on and
    draws any transform that is not photometric."""
    if image_transforms is None or not image_transforms.enable:
        return
    moving = [
        f"{name} ({transform.type})"
        for name, transform in image_transforms.tfs.items()
        if transform.weight > 0 and transform.type not in PHOTOMETRIC_TRANSFORMS
    ]
    if moving:
        raise ConfigError(
            f"--dataset.image_transforms would move the images inside the dataset, where their Gaussian targets "
            f"cannot follow: {', '.join(moving)}. Keep only {' and '.join(PHOTOMETRIC_TRANSFORMS)} (they leave every "
            'pixel in place), e.g. --dataset.image_transforms.tfs=\'{"brightness": {"type": "ColorJitter", '
            '"kwargs": {"brightness": [0.8, 1.2]}}}\', or switch distillation off'
        )
