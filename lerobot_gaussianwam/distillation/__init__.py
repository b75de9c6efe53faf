"""The distillation core shared by every base policy.

- ``targets``: the batch keys of the targets;
- ``losses``: the heads phi_sem, phi_depth, phi_alpha and the masked losses L_G;
- ``config``: the settings every GaussianWAM policy config carries (a mixin);
- ``policy``: the policy mixin (heads, L_G on the captured tokens, metrics, model card);
- ``processor``: the ``gaussianwam_targets`` processor step that joins cached targets to a batch;
- ``image_warp``: geometric image transforms as warps, and the targets moved with them;
- ``dataset_transforms``: which of lerobot's dataset image transforms the targets survive;
- ``export``: a trained checkpoint as the plain base policy.

A base policy supplies only what differs (see ``config.DistillationConfig`` and
``policy.GaussianDistillationPolicy``).
"""

from .losses import DistillationWeights, GaussianDistillationHeads, check_targets, distillation_losses
from .targets import DIRECT_TARGET_KEYS, DISTILL_MODES, TARGET_KEYS, target_keys

__all__ = [
    "DIRECT_TARGET_KEYS",
    "DISTILL_MODES",
    "TARGET_KEYS",
    "DistillationWeights",
    "GaussianDistillationHeads",
    "check_targets",
    "distillation_losses",
    "target_keys",
]
