"""LeRobot policies of the plugin; importing this registers their config types and the
``gaussianwam_targets`` processor step (which a saved preprocessor names, so it must be
registered before any checkpoint's processors are loaded)."""

from ..distillation import processor as _targets_step  # noqa: F401  (registers gaussianwam_targets)
from .gaussianwam_fastwam import GaussianWamFastWamConfig

__all__ = ["GaussianWamFastWamConfig"]
