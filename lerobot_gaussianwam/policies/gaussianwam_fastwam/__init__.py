from .configuration_gaussianwam_fastwam import GaussianWamFastWamConfig

__all__ = ["GaussianWamFastWamConfig"]
