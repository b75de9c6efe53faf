"""The batch keys under which the distillation targets reach a policy.

They sit under ``observation.`` so that LeRobot's processor pipeline carries
them from the targets step (or from dataset columns) to the policy; each is
on the policy's token grid, [B, frames, h, w(, C)].
"""

from __future__ import annotations

# Rendered from the fitted Gaussian field.
TARGET_KEYS = {
    "semantic": "observation.gaussian.semantic",
    "depth": "observation.gaussian.depth",
    "alpha": "observation.gaussian.alpha",
    "valid": "observation.gaussian.valid",
}
# The "Direct CLIP + VGGT" baseline: the teachers' own maps, no Gaussian field, so no coverage.
DIRECT_TARGET_KEYS = {
    "semantic": "observation.teacher2d.semantic",
    "depth": "observation.teacher2d.depth",
    "valid": "observation.teacher2d.valid",
}
DISTILL_MODES = ("gaussian", "direct_2d")


def check_distill_mode(distill_mode: str) -> None:
    if distill_mode not in DISTILL_MODES:
        raise ValueError(f"unknown distill_mode {distill_mode!r}; expected one of {list(DISTILL_MODES)}")


def target_keys(distill_mode: str) -> dict[str, str]:
    check_distill_mode(distill_mode)
    return TARGET_KEYS if distill_mode == "gaussian" else DIRECT_TARGET_KEYS
