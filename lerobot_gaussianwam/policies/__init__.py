"""LeRobot policies of the plugin; importing this registers their config types."""

from .gaussianwam_fastwam import GaussianWamFastWamConfig

__all__ = ["GaussianWamFastWamConfig"]
