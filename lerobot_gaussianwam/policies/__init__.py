"""LeRobot policies of the plugin; importing this registers their config types and their
processor steps (``gaussianwam_targets``, ``cosmos_value``, ``cosmos_libero_proprio``: a saved
preprocessor names them, so they must be registered before any checkpoint's processors are loaded)."""

from ..distillation import processor as _targets_step  # noqa: F401  (registers gaussianwam_targets)
from .cosmos_policy import CosmosConfig
from .cosmos_policy import processor_cosmos_policy as _cosmos_steps  # noqa: F401  (registers cosmos_value, cosmos_libero_proprio)
from .gaussianwam_cosmos import GaussianWamCosmosConfig
from .gaussianwam_fastwam import GaussianWamFastWamConfig

__all__ = ["CosmosConfig", "GaussianWamCosmosConfig", "GaussianWamFastWamConfig"]
